"""Live view of ``handover run``: real trials, stepped in real time, shown in the browser.

A thin shell around ``TrialRunner``: trials cycle through objects x settings (the repeat
goes up after every full cycle), each is stepped one policy step at a time, and after every
step the viser scene gets the new body poses (the meshes are sent once per trial) and the
latest camera point cloud. The point cloud is the camera frame the runner rendered during
the step, peeked at in ``runner.frames`` without taking it from the policy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import socket
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from app.policies import make_policy
from app.version import software_version
from sim_handover.camera import Frame, Label, frame_to_points
from sim_handover.outcomes import OUTCOMES
from sim_handover.motions import SETTINGS
from sim_handover.objects import HOUSEHOLD_OBJECTS
from sim_handover.transforms import quat_from_rotation
from sim_handover.trial import TrialConfig, TrialKey, TrialResult, TrialRunner

# Mesh colours by label: robot grey, object blue (the PyBullet object colour), hand skin,
# table (background) brown.
MESH_COLORS: dict[Label, tuple[int, int, int]] = {
    Label.ROBOT: (170, 170, 175),
    Label.OBJECT: (51, 128, 230),
    Label.HAND: (230, 190, 155),
    Label.BACKGROUND: (140, 100, 60),
}
# Point colours by label: saturated, so the camera's points stand out on the meshes.
POINT_COLORS: dict[Label, tuple[int, int, int]] = {
    Label.ROBOT: (110, 110, 120),
    Label.OBJECT: (0, 230, 255),
    Label.HAND: (255, 110, 30),
    Label.BACKGROUND: (95, 75, 55),
}
TALLY_OUTCOMES = ("success", "hand_contact", "drop", "timeout")
MAX_BACKGROUND_POINTS = 8000  # table points are thinned to this; object/hand/robot points all kept


# --- pure helpers ---------------------------------------------------------------------------


def mesh_color(label: int) -> tuple[int, int, int]:
    """RGB of a body's mesh by its label."""
    return MESH_COLORS[Label(label)]


def point_colors(labels: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB of camera points by their (N,) labels."""
    lut = np.zeros((max(Label) + 1, 3), np.uint8)
    for label, rgb in POINT_COLORS.items():
        lut[label] = rgb
    return lut[np.asarray(labels, dtype=np.intp)]


def view_points(points: np.ndarray, labels: np.ndarray,
                max_background: int = MAX_BACKGROUND_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """The points worth sending: every non-background point, background thinned by stride."""
    labels = np.asarray(labels)
    background = labels == Label.BACKGROUND
    keep = ~background
    n_background = int(background.sum())
    if n_background > max_background:
        stride = math.ceil(n_background / max(max_background, 1))
        thinned = np.zeros(n_background, bool)
        thinned[::stride] = True
        keep[np.flatnonzero(background)] = thinned
    else:
        keep |= background
    return points[keep], labels[keep]


def pose_to_viser(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a 4x4 pose; quat_from_rotation is already (w, x, y, z)."""
    return quat_from_rotation(T[:3, :3]), np.asarray(T[:3, 3], dtype=float)


def trial_keys(objects: Sequence[str], settings: Sequence[str], seed: int) -> Iterator[TrialKey]:
    """Endless trial keys: every object x setting, then the same with the next repeat."""
    for repeat in itertools.count():
        for obj in objects:
            for setting in settings:
                yield TrialKey(obj, setting, repeat, seed)


@dataclasses.dataclass
class Tally:
    """Running count of trial outcomes."""

    counts: Counter = dataclasses.field(default_factory=Counter)

    def add(self, outcome: str) -> None:
        self.counts[outcome] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def success_rate(self) -> float:
        return self.counts["success"] / self.total if self.total else 0.0

    def markdown(self) -> str:
        """A one-row table: the four outcomes always, others (aborted, error) once seen."""
        names = list(TALLY_OUTCOMES) + [o for o in OUTCOMES if o not in TALLY_OUTCOMES and self.counts[o]]
        names += sorted(o for o in self.counts if o not in names)
        head = "| " + " | ".join(names) + " |"
        rule = "|" + "---|" * len(names)
        row = "| " + " | ".join(str(self.counts[o]) for o in names) + " |"
        return f"{head}\n{rule}\n{row}"


def describe_result(result: TrialResult) -> str:
    k = result.key
    text = f"{k.object} / {k.setting} / r{k.repeat}: **{result.outcome}**"
    if result.time_to_handover_s is not None:
        text += f" in {result.time_to_handover_s:.2f} s"
    text += f" ({result.grasp_attempts} grasp attempt{'s' if result.grasp_attempts != 1 else ''}"
    text += f", min hand distance {result.min_hand_distance_m * 100:.1f} cm)"
    if result.failures and result.failures != [result.outcome]:
        text += f"; failures: {', '.join(result.failures)}"
    return text


def status_markdown(policy: str, trial_number: int, key: TrialKey | None, sim_time_s: float, phase: str,
                    tally: Tally, last: TrialResult | None, realtime_factor: float | None = None) -> str:
    lines = [f"**Policy** `{policy}`  ", f"**Trial** {trial_number}"]
    if key is not None:
        lines[-1] += f" (repeat {key.repeat}, seed {key.seed})  "
        lines += [f"**Object** {key.object}  ", f"**Setting** {key.setting}  "]
    lines += [f"**Sim time** {sim_time_s:.2f} s  ", f"**Phase** {phase}"]
    if realtime_factor is not None:
        lines[-1] += "  "
        lines.append(f"**Sim speed** {realtime_factor:.2f}x real time")
    lines += ["", f"**Outcomes** ({tally.total} trials, {tally.success_rate():.0%} success)", "", tally.markdown(),
              "", "**Last trial**  ", describe_result(last) if last is not None else "none yet"]
    return "\n".join(lines)


def error_result(key: TrialKey, message: str) -> TrialResult:
    """A trial that raised: outcome ``error`` (as in batch runs), the message as its failure."""
    return TrialResult(key=key, trial_seed=key.trial_seed, outcome="error", failures=[message],
                       time_to_handover_s=None, grasp_attempts=0, min_hand_distance_m=1.0, max_ee_speed_mps=0.0,
                       protective_stops=0, sim_time_s=0.0, grip="")


# --- the view -------------------------------------------------------------------------------


class _TrialScene:
    """One trial's scene nodes: meshes added once, then only their poses change."""

    def __init__(self, server, bodies):
        self.server = server
        self.meshes = []
        for name, mesh, T, label in bodies:
            wxyz, position = pose_to_viser(T)
            self.meshes.append(server.scene.add_mesh_simple(
                f"/trial/{name}", np.asarray(mesh.vertices, np.float32), np.asarray(mesh.triangles, np.uint32),
                color=mesh_color(label), flat_shading=True, side="double", wxyz=wxyz, position=position))
        self.cloud = None
        self.last_frame: Frame | None = None

    def update(self, bodies, frame: Frame | None) -> None:
        with self.server.atomic():
            for handle, (_, _, T, _) in zip(self.meshes, bodies):
                handle.wxyz, handle.position = pose_to_viser(T)
            if frame is not None and frame is not self.last_frame:
                self.last_frame = frame
                points, labels = view_points(*frame_to_points(frame))
                colors = point_colors(labels)
                if self.cloud is None:
                    self.cloud = self.server.scene.add_point_cloud(
                        "/trial/camera_points", points.astype(np.float32), colors, point_size=0.005,
                        point_shape="circle")
                else:
                    self.cloud.points, self.cloud.colors = points.astype(np.float32), colors

    def remove(self) -> None:
        self.server.scene.remove_by_name("/trial")


def _add_static_scene(server, config: TrialConfig) -> None:
    cam = config.camera
    server.scene.set_up_direction("+z")
    server.scene.add_frame("/world", axes_length=0.15, axes_radius=0.005)
    wxyz, position = pose_to_viser(cam.T_world_camera())
    server.scene.add_camera_frustum("/camera", fov=2 * math.atan(cam.height / 2 / cam.fy), aspect=cam.width / cam.height,
                                    scale=0.12, thickness=0.004, color=(40, 40, 40), wxyz=wxyz, position=position)
    server.scene.add_mesh_simple("/goal", *_sphere(config.judge.goal_radius_m), color=(60, 200, 90), opacity=0.15,
                                 position=config.judge.goal_position_m, cast_shadow=False)
    server.initial_camera.position = (1.9, -1.3, 1.3)
    server.initial_camera.look_at = (0.45, 0.0, 0.25)
    server.initial_camera.up = (0.0, 0.0, 1.0)


def _sphere(radius: float, n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n + 1), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    v = radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1).reshape(-1, 3)
    m = 2 * n
    faces = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = i * m + j, i * m + (j + 1) % m, (i + 1) * m + j, (i + 1) * m + (j + 1) % m
            faces += [[a, c, b], [b, c, d]]
    return v.astype(np.float32), np.array(faces, np.uint32)


def _check_bindable(host: str) -> None:
    """Fail fast on an address this machine cannot listen on (viser would retry forever)."""
    try:
        family = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
    except OSError as e:
        raise SystemExit(f"cannot serve on host {host!r}: {e}") from None


def _url(host: str, port: int) -> str:
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def _study_recorder(stack: contextlib.ExitStack, db: Path, policy: str, seed: int,
                    config: TrialConfig) -> Callable[[TrialResult], None]:
    """Open a live session in the study store (closed with ``stack``); returns the recorder."""
    from study.store import StudyStore

    db.parent.mkdir(parents=True, exist_ok=True)
    store = stack.enter_context(StudyStore(db))
    session_id = store.start_session(policy, software_version(), seed=seed, mode="live",
                                     config=dataclasses.asdict(config))
    stack.callback(store.end_session, session_id)
    print(f"recording trials into {db} (session {session_id})", flush=True)

    def record(result: TrialResult) -> None:
        trial = result.to_json()
        if result.outcome == "error":  # the message travels in 'error', as in batch runs
            trial.update(failures=[], error="; ".join(result.failures))
        store.record_trial(session_id, trial, result.events)

    return record


def serve_live_trials(host: str, port: int, policy: str, seed: int, gui: bool, config: TrialConfig,
                      max_trials: int | None = None, realtime: bool = True,
                      objects: Sequence[str] = HOUSEHOLD_OBJECTS, settings: Sequence[str] = SETTINGS,
                      pause_between_trials_s: float = 1.0,
                      on_start: Callable[[str], None] | None = None,
                      db: Path | None = None) -> list[TrialResult]:
    """Serve the live view on host:port and run trials until ``max_trials`` (None: until Ctrl-C).

    Trials cycle through ``objects`` x ``settings``; the repeat goes up after each full cycle
    and every trial uses the batch ``seed`` (its own seed derives from it and the key). Each
    policy step is paced to ``config.policy_dt_s`` of wall-clock time when ``realtime``;
    otherwise trials run as fast as they step. ``on_start`` gets the URL once the server
    listens, before the first trial. With ``db``, every finished trial and its events go into
    that study store, in a session of its own. Returns the results of the finished trials
    (also after Ctrl-C, which stops the server cleanly).
    """
    import viser

    objects, settings = list(objects), list(settings)
    if not objects or not settings:
        raise ValueError("need at least one object and one setting")
    trial_config = dataclasses.replace(config, camera_on=True, world=dataclasses.replace(config.world, gui=gui))
    dt = trial_config.policy_dt_s

    make_policy(policy)  # an unknown policy fails here, before the server starts
    _check_bindable(host)
    server = viser.ViserServer(host=host, port=port, label="handover live", verbose=False)
    bound = server.get_port()
    if port and bound != port:
        print(f"port {port} is taken; serving on {bound} instead")
    print(f"live view: {_url(host, bound)}  (Ctrl-C to stop)", flush=True)
    _add_static_scene(server, trial_config)
    server.gui.add_markdown("## Handover: live trials")
    status = server.gui.add_markdown("starting the first trial...")
    paused = server.gui.add_checkbox("Pause", False, hint="Hold the simulation (the trial resumes where it was)")

    tally, results = Tally(), []
    last: TrialResult | None = None
    runner: TrialRunner | None = None
    scene: _TrialScene | None = None
    recorder = contextlib.ExitStack()
    record = _study_recorder(recorder, db, policy, seed, trial_config) if db is not None else None
    try:
        if on_start is not None:
            on_start(_url(host, bound))
        for number, key in enumerate(trial_keys(objects, settings, seed), start=1):
            if max_trials is not None and number > max_trials:
                break
            status.content = status_markdown(policy, number, key, 0.0, "setting up", tally, last)
            try:
                runner = TrialRunner(key, make_policy(policy), trial_config)
                scene = _TrialScene(server, runner.world.scene_bodies())
                deadline = time.perf_counter()
                started_wall, started_sim = deadline, runner.world.time
                going = True
                while going:
                    while paused.value:
                        time.sleep(0.05)
                        deadline = started_wall = time.perf_counter()
                        started_sim = runner.world.time
                    going = runner.step()
                    # Peek, don't take: runner.frames is what the policy reads at its next step.
                    scene.update(runner.world.scene_bodies(), runner.frames[-1] if runner.frames else None)
                    now = time.perf_counter()
                    speed = (runner.world.time - started_sim) / (now - started_wall) if now > started_wall else None
                    status.content = status_markdown(policy, number, key, runner.world.time, runner.phase, tally,
                                                     last, speed)
                    if realtime:
                        deadline += dt
                        if deadline > now:
                            time.sleep(deadline - now)
                        elif now - deadline > 0.5:  # far behind (slow machine): don't rush to catch up
                            deadline = now
                result = runner.result()
            except Exception as e:  # a broken trial is an error outcome, as in batch runs
                traceback.print_exc()
                result = error_result(key, f"{type(e).__name__}: {e}")
            finally:
                if runner is not None:
                    runner.world.close()
                    runner = None
            results.append(result)
            if record is not None:
                record(result)
            tally.add(result.outcome)
            last = result
            print(f"trial {number}: {describe_result(result).replace('**', '')}", flush=True)
            status.content = status_markdown(policy, number, key, result.sim_time_s, "done", tally, last)
            if realtime and pause_between_trials_s > 0:
                time.sleep(pause_between_trials_s)  # let the viewer see how it ended
            if scene is not None:
                scene.remove()
                scene = None
    except KeyboardInterrupt:
        print("\nstopping the live view")
    finally:
        if runner is not None:
            runner.world.close()
        server.stop()
        recorder.close()
    return results
