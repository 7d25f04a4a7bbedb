"""The dashboard's viser page: the 3D scene and the panels, drawn from a snapshot.

:class:`DashboardView` builds the page once and then, on every :meth:`DashboardView.render`,
pushes only what changed since the last call (by the snapshot's per-topic message counts
and by comparing panel texts), so an idle session sends next to nothing. Buttons call
the :class:`Controls` it is given; the view never publishes itself.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from app.dashboard.controls import questionnaire_params, session_params
from app.dashboard.draw import (
    POINT_COLORS,
    box_edge_segments,
    covariance_ellipsoid,
    frustum_fov_aspect,
    gripper_outline_segments,
    has_estimate,
    point_colors,
    pose_to_viser,
    view_points,
)
from app.dashboard.state import Snapshot
from app.dashboard.text import grasp_markdown, handover_markdown, latency_markdown, safety_markdown, trials_markdown
from app.runtime.messages import topics
from core.camera import CameraConfig, Label
from core.suite import HOUSEHOLD_OBJECTS, SETTINGS
from safety.workspace import DEFAULT_WORKSPACE, WorkspaceBox
from study.questionnaire import Questionnaire, load_questionnaire

TRACK_COLOR = (250, 40, 160)
GOAL_COLOR = (40, 200, 70)
WORKSPACE_COLOR = (120, 120, 200)
ANSWER_NONE = "(no answer)"
# a grasp-plot value below the plot's fixed 0..1 range, so not drawn: the threshold of a policy
# without a gate, and the one sample the plot holds before any score (viser 1.1.1's uPlot never
# draws data sent to a plot that was created or last updated empty)
OFF_RANGE = -1.0


def no_grasp_scores() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.zeros(1), np.full(1, OFF_RANGE), np.full(1, OFF_RANGE)


def grasp_plot_data(snap: Snapshot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grasp plot's series (t, score, threshold), never empty (see ``OFF_RANGE``)."""
    if not len(snap.grasp_t_s):
        return no_grasp_scores()
    threshold = OFF_RANGE if snap.grasp_threshold is None else snap.grasp_threshold
    return snap.grasp_t_s, snap.grasp_score, np.full_like(snap.grasp_score, threshold)


def panda_urdf_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def load_panda_urdf(path: Path | None = None):
    """pybullet_data's Panda as a yourdfpy URDF. Its mesh paths read ``package://meshes/...``
    relative to the URDF's folder, which yourdfpy's default handler would resolve as a ROS
    package named ``meshes``; so the directive is stripped and the path joined to the folder."""
    import yourdfpy

    path = path or panda_urdf_path()
    return yourdfpy.URDF.load(
        path, filename_handler=lambda fname: str(path.parent / yourdfpy.filename_handler_ignore_directive(fname)))


def panda_configuration(joint_positions_rad: Sequence[float], finger_width_m: float) -> np.ndarray:
    """The URDF's actuated joints: seven arm joints and one finger joint (the other finger
    mimics it), each finger opening half the width."""
    return np.array([*joint_positions_rad, finger_width_m / 2], dtype=np.float64)


class Controls(Protocol):
    def session(self, command: str, params: dict) -> None: ...

    def estop(self, engaged: bool, reason: str) -> None: ...


@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """What the page draws besides the messages: the safety workspace box, the camera model
    the frustum is drawn with, the questionnaire file (None: the study's default set), the
    objects and settings the session form offers (the session's own)."""

    workspace: WorkspaceBox = DEFAULT_WORKSPACE
    camera: CameraConfig = CameraConfig()
    questionnaire: Path | None = None
    point_size_m: float = 0.005
    covariance_sigma: float = 2.0
    max_trial_rows: int = 10
    objects: tuple[str, ...] = HOUSEHOLD_OBJECTS
    settings: tuple[str, ...] = SETTINGS


class DashboardView:
    def __init__(self, server, controls: Controls, config: ViewConfig = ViewConfig()):
        self.server = server
        self.controls = controls
        self.config = config
        self.questionnaire: Questionnaire = load_questionnaire(config.questionnaire)
        self._drawn: dict[str, int] = {}  # topic -> message count drawn
        self._texts: dict[str, str] = {}
        self._grasp_samples = 0  # in the plot now (0: only the off-range placeholder)
        self._build_scene()
        self._build_panels()

    # --- building -------------------------------------------------------------------------

    def _build_scene(self) -> None:
        from viser.extras import ViserUrdf

        scene = self.server.scene
        scene.set_up_direction("+z")
        scene.add_frame("/world", axes_length=0.15, axes_radius=0.005)
        box = self.config.workspace
        scene.add_line_segments("/workspace", box_edge_segments(box.lower, box.upper), WORKSPACE_COLOR,
                                thickness=0.004)
        self.robot = ViserUrdf(self.server, load_panda_urdf(), root_node_name="/robot")
        self._robot_q: np.ndarray | None = None
        self.cloud = None
        self.frustum = None
        self.object_points = None
        self.hand_points = None
        self.track_point = scene.add_icosphere("/track/position", radius=0.015, color=TRACK_COLOR, visible=False)
        self.track_ellipsoid = scene.add_icosphere("/track/covariance", radius=1.0, color=TRACK_COLOR, opacity=0.35,
                                                   cast_shadow=False, visible=False)
        self.track_velocity = scene.add_arrows("/track/velocity", np.zeros((1, 2, 3), np.float32), TRACK_COLOR,
                                               shaft_radius=0.004, head_radius=0.01, head_length=0.02, visible=False)
        self.goal = scene.add_line_segments("/goal_gripper", gripper_outline_segments(), GOAL_COLOR, thickness=0.008,
                                            visible=False)
        self.server.initial_camera.position = (1.9, -1.3, 1.3)
        self.server.initial_camera.look_at = (0.45, 0.0, 0.25)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _build_panels(self) -> None:
        gui = self.server.gui
        gui.add_markdown("## Handover dashboard")
        self.estop_button = gui.add_button("E-STOP", color="red", icon="alert-octagon",
                                           hint="Stop the robot now (latched until Reset)")
        self.reset_button = gui.add_button("Reset E-stop", color="gray", hint="Release the e-stop latch")
        self.estop_button.on_click(lambda _: self.controls.estop(True, "dashboard e-stop button"))
        self.reset_button.on_click(lambda _: self.controls.estop(False, "dashboard reset button"))

        with gui.add_folder("Session"):
            self.participant = gui.add_text("Participant", "")
            self.condition = gui.add_text("Condition", "")
            self.object = gui.add_dropdown("Object", self.config.objects)
            self.setting = gui.add_dropdown("Setting", self.config.settings)
            for command in ("start", "next", "abort"):
                button = gui.add_button(command.capitalize(), color="red" if command == "abort" else None)
                button.on_click(lambda _, c=command: self.controls.session(c, self.session_form()))

        with gui.add_folder("Handover"):
            self.handover_text = gui.add_markdown("")
        with gui.add_folder("Grasp score"):
            self.grasp_plot = gui.add_uplot(
                no_grasp_scores(),
                ({"label": "t (s)"}, {"label": "grasp score", "stroke": "#1c7ed6", "width": 2},
                 {"label": "threshold", "stroke": "#e03131", "dash": [6, 4], "points": {"show": False}}),
                scales={"x": {"time": False}, "y": {"range": [0.0, 1.0]}}, aspect=2.0)
            self.grasp_text = gui.add_markdown("")
        with gui.add_folder("Safety"):
            self.safety_text = gui.add_markdown("")
        with gui.add_folder("Latency"):
            self.latency_text = gui.add_markdown("")
        with gui.add_folder("Trials"):
            self.trials_text = gui.add_markdown("")
        self._build_questionnaire()

    def _build_questionnaire(self) -> None:
        gui, q = self.server.gui, self.questionnaire
        options = [ANSWER_NONE] + [f"{i} {label}" for i, label in enumerate(q.labels, start=1)]
        with gui.add_folder("Questionnaire", expand_by_default=False):
            gui.add_markdown("After the session, the participant rates each statement.")
            self.answers = {}
            for s in q.statements:
                gui.add_markdown(s.text)
                self.answers[s.id] = gui.add_dropdown(s.id, options, initial_value=ANSWER_NONE)
            submit = gui.add_button("Submit questionnaire")
            self.questionnaire_text = gui.add_markdown("")
        submit.on_click(lambda _: self._submit_questionnaire())

    def session_form(self) -> dict:
        return session_params(participant=self.participant.value, condition=self.condition.value,
                              object=self.object.value, setting=self.setting.value)

    def questionnaire_answers(self) -> dict[str, int]:
        """The answered statements: id -> scale point (1-based)."""
        return {sid: int(d.value.split(" ", 1)[0]) for sid, d in self.answers.items() if d.value != ANSWER_NONE}

    def _submit_questionnaire(self) -> None:
        answers, participant = self.questionnaire_answers(), self.participant.value
        try:
            params = questionnaire_params(participant, self.questionnaire.points, answers)
        except ValueError as e:
            self.questionnaire_text.content = f"Not sent: {e} (the participant code is in Session)."
            return
        self.controls.session("questionnaire", params)
        self.questionnaire_text.content = f"Sent {len(answers)} of {len(self.answers)} answers for {params['participant']}."

    # --- rendering ------------------------------------------------------------------------

    def _changed(self, snap: Snapshot, topic: str) -> bool:
        version = snap.versions.get(topic, 0)
        if self._drawn.get(topic, 0) == version:
            return False
        self._drawn[topic] = version
        return True

    def _set_text(self, name: str, handle, text: str) -> None:
        if self._texts.get(name) != text:
            self._texts[name] = text
            handle.content = text

    def render(self, snap: Snapshot) -> None:
        """Push what changed in ``snap`` to every connected browser, as one atomic update."""
        with self.server.atomic():
            if snap.robot is not None and self._changed(snap, topics.ROBOT_STATE):
                self._draw_robot(snap)
            if snap.cloud is not None and self._changed(snap, topics.CAMERA_CLOUD):
                self._draw_cloud(snap)
            if snap.track is not None and self._changed(snap, topics.PERCEPTION_TRACK):
                self._draw_track(snap)
            if self._changed(snap, topics.POLICY_ACTION):
                self._draw_goal(snap)
                if len(snap.grasp_t_s) or self._grasp_samples:
                    self.grasp_plot.data = grasp_plot_data(snap)
                    self._grasp_samples = len(snap.grasp_t_s)
                self._set_text("grasp", self.grasp_text, grasp_markdown(snap))
            self._set_text("handover", self.handover_text, handover_markdown(snap))
            self._set_text("safety", self.safety_text, safety_markdown(snap.safety))
            self._set_text("latency", self.latency_text, latency_markdown(snap.latency))
            self._set_text("trials", self.trials_text, trials_markdown(snap, self.config.max_trial_rows))

    def _draw_robot(self, snap: Snapshot) -> None:
        # The URDF's forward kinematics is most of a render's cost: skip it for a robot at rest.
        q = panda_configuration(snap.robot.joint_positions_rad, snap.robot.finger_width_m)
        if self._robot_q is None or not np.allclose(q, self._robot_q, rtol=0.0, atol=1e-5):
            self.robot.update_cfg(q)
            self._robot_q = q

    def _draw_cloud(self, snap: Snapshot) -> None:
        points, labels = view_points(snap.cloud.points_m.to_numpy(), snap.cloud.labels.to_numpy())
        colors = point_colors(labels)
        if self.cloud is None:
            self.cloud = self.server.scene.add_point_cloud("/camera_points", points, colors,
                                                           point_size=self.config.point_size_m, point_shape="circle")
        else:
            self.cloud.points, self.cloud.colors = points, colors
        wxyz, position = pose_to_viser(snap.cloud.T_world_camera.to_numpy())
        if self.frustum is None:
            fov, aspect = frustum_fov_aspect(self.config.camera)
            self.frustum = self.server.scene.add_camera_frustum("/camera_frustum", fov=fov, aspect=aspect, scale=0.12,
                                                                thickness=0.004, color=(40, 40, 40))
        self.frustum.wxyz, self.frustum.position = wxyz, position

    def _segment_points(self, handle, name: str, points: np.ndarray, label: Label):
        if handle is None:
            return self.server.scene.add_point_cloud(name, points, POINT_COLORS[label],
                                                     point_size=1.6 * self.config.point_size_m, point_shape="square")
        handle.points = points
        return handle

    def _draw_track(self, snap: Snapshot) -> None:
        track = snap.track
        self.object_points = self._segment_points(self.object_points, "/track/object_points",
                                                  track.object_points_m.to_numpy(), Label.OBJECT)
        self.hand_points = self._segment_points(self.hand_points, "/track/hand_points",
                                                track.hand_points_m.to_numpy(), Label.HAND)
        position, covariance = np.asarray(track.position_m), track.covariance.to_numpy()
        visible = has_estimate(track.status, position, covariance)
        for handle in (self.track_point, self.track_ellipsoid, self.track_velocity):
            handle.visible = visible
        if not visible:
            return
        wxyz, semi_axes = covariance_ellipsoid(covariance, self.config.covariance_sigma)
        self.track_point.position = position
        self.track_ellipsoid.position, self.track_ellipsoid.wxyz = position, wxyz
        self.track_ellipsoid.scale = tuple(float(a) for a in np.maximum(semi_axes, 1e-4))
        # The arrow shows where the object will be in 0.5 s at its tracked velocity.
        self.track_velocity.points = np.array([[position, position + 0.5 * np.asarray(track.velocity_mps)]], np.float32)

    def _draw_goal(self, snap: Snapshot) -> None:
        if snap.T_world_goal is None:
            self.goal.visible = False
            return
        self.goal.wxyz, self.goal.position = pose_to_viser(snap.T_world_goal)
        self.goal.visible = True
