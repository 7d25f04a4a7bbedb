"""A synthetic live session for the dashboard, and the bench of its render loop.

:class:`SyntheticSession` makes the messages a live session would put on the watched
topics (an object carried across in front of the robot, a hand beside it, a rising grasp
score, a trial's events), so tests and the bench exercise the dashboard without the
simulator. :func:`bench_dashboard_render` times the render step (snapshot and push to
viser) on that stream with 0 and with N websocket clients connected; the clients run in
another process, like browsers would, so their reading costs this process nothing.
"""

from __future__ import annotations

import math
import multiprocessing
import threading
import time

import numpy as np

from app.recording.trial_events import trial_start_detail
from app.runtime.messages import (
    Array,
    CameraCloud,
    Header,
    Message,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyStatus,
    TrialEvent,
    topics,
)
from core.camera import CameraConfig, Label

HOME_JOINTS = (0.0, -0.4, 0.0, -2.6, 0.0, 3.1, 0.785)
#: Made-up age of each stage's message on arrival (capture to dashboard), seconds.
STAGE_AGES_S = {"camera": 0.004, "perception": 0.016, "policy": 0.034, "safety": 0.038, "robot": 0.041}


def _header(source: str, seq: int, capture_s: float) -> Header:
    return Header(source=source, seq=seq, capture_time_s=capture_s)


def _pose(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


class SyntheticSession:
    """Messages of a made-up handover: the object moves from the robot's left to its right
    at 0.3 m height while the arm swings toward it. ``frame(seq, t_s)`` gives one message
    per watched sensor/stage topic for trial time ``t_s``; :meth:`trial_events` a whole trial."""

    def __init__(self, seed: int = 0, n_background: int = 3000, n_object: int = 300, n_hand: int = 200):
        from app.dashboard.view import load_panda_urdf, panda_configuration

        rng = np.random.default_rng(seed)
        self._configuration = panda_configuration
        self._urdf = load_panda_urdf()
        self._object_local = rng.uniform([-0.05, -0.03, -0.015], [0.05, 0.03, 0.015], (n_object, 3))
        self._hand_local = rng.normal([0.09, 0.0, -0.01], [0.025, 0.02, 0.02], (n_hand, 3))
        self._background = np.column_stack([rng.uniform(0.0, 1.2, n_background), rng.uniform(-0.8, 0.8, n_background),
                                            np.zeros(n_background)])
        self._noise = rng
        self.T_world_camera = CameraConfig().T_world_camera()

    def object_position(self, t_s: float) -> np.ndarray:
        return np.array([0.6, 0.25 - 0.35 * min(t_s / 3.0, 1.0), 0.3])

    def joints(self, t_s: float) -> tuple[float, ...]:
        swing = 0.5 * math.sin(min(t_s / 3.0, 1.0) * math.pi / 2)
        q = list(HOME_JOINTS)
        q[0] -= swing
        q[1] += 0.6 * swing
        q[3] += 0.5 * swing
        return tuple(q)

    def T_world_ee(self, joints) -> np.ndarray:
        self._urdf.update_cfg(self._configuration(joints, 0.08))
        return self._urdf.get_transform("panda_hand", "panda_link0")

    def frame(self, seq: int, t_s: float, now_s: float | None = None) -> list[tuple[str, Message]]:
        """Messages for trial time ``t_s``, each stamped as captured its stage's made-up age
        (:data:`STAGE_AGES_S`) before ``now_s`` (default ``time.time()``)."""
        now_s = time.time() if now_s is None else now_s
        capture = {stage: now_s - age for stage, age in STAGE_AGES_S.items()}
        centre = self.object_position(t_s)
        velocity = np.array([0.0, -0.35 / 3.0 if t_s < 3.0 else 0.0, 0.0])
        obj = (centre + self._object_local).astype(np.float32)
        hand = (centre + self._hand_local).astype(np.float32)
        points = np.concatenate([self._background.astype(np.float32), obj, hand])
        labels = np.concatenate([np.full(len(self._background), Label.BACKGROUND), np.full(len(obj), Label.OBJECT),
                                 np.full(len(hand), Label.HAND)]).astype(np.uint8)
        joints = self.joints(t_s)
        T_world_ee = self.T_world_ee(joints)
        # Grasp from the robot's side: approach (hand z) along +x, fingers (y) across the box.
        T_world_grasp = _pose(np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
                              centre - np.array([0.09, 0.0, 0.0]))
        covariance = np.diag([4e-4, 9e-4, 2.5e-4, 1e-3, 1e-3, 1e-3])
        score = float(np.clip(t_s / 4.0, 0.0, 0.95))
        hand_distance = float(np.linalg.norm(T_world_ee[:3, 3] - (centre + self._hand_local.mean(0))))
        action_fields = dict(delta_pose=(0.01, 0.0, 0.0, 0.0, 0.0, 0.0), close=score > 0.8,
                             T_ee_goal=Array.from_numpy(np.linalg.inv(T_world_ee) @ T_world_grasp),
                             grasp_score=score, grasp_threshold=0.8)
        return [
            (topics.CAMERA_CLOUD, CameraCloud(header=_header("camera", seq, capture["camera"]),
                                              points_m=Array.from_numpy(points), labels=Array.from_numpy(labels),
                                              T_world_camera=Array.from_numpy(self.T_world_camera))),
            (topics.PERCEPTION_TRACK, PerceptionTrack(
                header=_header("perception", seq, capture["perception"]), object_points_m=Array.from_numpy(obj),
                hand_points_m=Array.from_numpy(hand), position_m=tuple(map(float, centre)),
                velocity_mps=tuple(map(float, velocity)), covariance=Array.from_numpy(covariance), status="tracking")),
            (topics.ROBOT_STATE, RobotState(header=_header("robot", seq, capture["robot"]), joint_positions_rad=joints,
                                            finger_width_m=0.08, T_world_ee=Array.from_numpy(T_world_ee))),
            (topics.POLICY_ACTION, PolicyAction(header=_header("policy", seq, capture["policy"]), **action_fields)),
            (topics.SAFETY_STATUS, SafetyStatus(header=_header("safety", seq, capture["safety"]), protective_stop=False,
                                                estop_latched=False, hand_distance_m=hand_distance,
                                                reasons=("speed_scaled",) if hand_distance < 0.3 else ())),
        ]

    @staticmethod
    def trial_events(trial_uid: str, object: str, setting: str, outcome: str, *, repeat: int = 0,
                     time_to_handover_s: float | None = None, participant: str = "P01",
                     now_s: float | None = None) -> list[tuple[str, TrialEvent]]:
        """A whole trial's stream (app/recording/trial_events.py): start, motion, grasp, release, end."""
        now_s = time.time() if now_s is None else now_s
        start = trial_start_detail(trial_uid=trial_uid, session_uid="synthetic", object=object, setting=setting,
                                   repeat=repeat, seed=0, trial_seed=repeat, policy="synthetic", participant=participant)
        end_t = time_to_handover_s if time_to_handover_s is not None else 13.0
        timeline = [("robot_motion_start", 0.0), ("grasp_close", 0.6 * end_t), ("release", 0.7 * end_t)]
        end = {"trial_uid": trial_uid, "t_s": end_t, "outcome": outcome, "failures": "" if outcome == "success" else outcome,
               "grasp_attempts": 1, "min_hand_distance_m": 0.05, "max_ee_speed_mps": 0.4, "protective_stops": 0}
        if time_to_handover_s is not None:
            end["time_to_handover_s"] = time_to_handover_s
        events = [("trial_start", start), *((k, {"trial_uid": trial_uid, "t_s": t}) for k, t in timeline),
                  ("trial_end", end)]
        return [(topics.TRIAL_EVENT, TrialEvent(header=_header("simulator", i, now_s), kind=kind, detail=detail))
                for i, (kind, detail) in enumerate(events)]


# --- bench ----------------------------------------------------------------------------------


def _drain_clients(url: str, n: int, ready, stop) -> None:
    """Process body: ``n`` websocket clients that read (and drop) everything viser sends."""
    import asyncio

    import viser
    import websockets

    async def client(connected: asyncio.Event):
        async with websockets.connect(url.replace("http", "ws", 1), subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:
            connected.set()
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), timeout=0.2)
                except asyncio.TimeoutError:
                    pass

    async def main():
        events = [asyncio.Event() for _ in range(n)]
        tasks = [asyncio.create_task(client(e)) for e in events]
        await asyncio.gather(*(e.wait() for e in events))
        ready.set()
        await asyncio.gather(*tasks)

    asyncio.run(main())


def _time_renders(node, session: SyntheticSession, frames: int, feed_hz: float) -> dict:
    """Feed one synthetic frame at ``feed_hz`` for ``frames`` frames, as Zenoh callbacks
    would, and read the node's own render loop timings over that window; also the process
    CPU time per frame, which includes viser's sending threads."""
    period = 1.0 / feed_hz
    stream = [session.frame(seq, seq * period) for seq in range(frames)]  # made before timing
    first = len(node.render_times_s)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for messages in stream:
        for topic, msg in messages:
            node.receive(topic, msg, time.time())
        time.sleep(period)
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - wall0
    d = np.array(list(node.render_times_s)[first:])
    return {"median": float(np.median(d)), "p95": float(np.percentile(d, 95)), "p99": float(np.percentile(d, 99)),
            "unit": "s", "cpu_per_frame_s": cpu / frames, "cpu_fraction": cpu / wall, "renders": len(d),
            "frames": frames}


def bench_dashboard_render(clients: tuple[int, ...] = (0, 2), frames: int = 150, render_hz: float = 15.0) -> dict:
    """Render-step time of the dashboard's render loop (snapshot and push to viser) on a
    synthetic session fed at ``render_hz``, per number of connected websocket clients:
    ``{"dashboard_render_<n>_clients": {median, p95, p99, unit, cpu_per_frame_s,
    cpu_fraction, renders, frames}}`` (Bench JSON result entries). ``cpu_fraction`` is this
    process's CPU time over wall time: the share of a core the dashboard takes."""
    from app.nodes.dashboard_node import DashboardNode, DashboardNodeConfig
    from app.runtime.transport import TransportConfig, open_session

    results = {}
    session = SyntheticSession()
    zenoh_session = open_session(TransportConfig())
    try:
        for n in clients:
            node = DashboardNode(zenoh_session, "bench_dashboard", DashboardNodeConfig(port=0, render_hz=render_hz))
            ctx = multiprocessing.get_context("spawn")
            ready, stop = ctx.Event(), ctx.Event()
            proc = ctx.Process(target=_drain_clients, args=(node.url, n, ready, stop), daemon=True) if n else None
            try:
                if proc is not None:
                    proc.start()
                    if not ready.wait(60.0):
                        raise RuntimeError(f"{n} bench clients did not connect to {node.url}")
                    threading.Event().wait(1.0)  # let the initial scene reach them before timing
                results[f"dashboard_render_{n}_clients"] = _time_renders(node, session, frames, render_hz)
            finally:
                stop.set()
                if proc is not None:
                    proc.join(timeout=10.0)
                    if proc.is_alive():
                        proc.terminate()
                node.close()
    finally:
        zenoh_session.close()
    return results
