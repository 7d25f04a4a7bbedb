"""Per-stage latency of the whole live pipeline: camera capture to a command at the robot.

The perception, policy (``servo``) and safety nodes run as supervised processes over Zenoh
on loopback (app/runtime/realtime.py). This process plays camera and robot: it publishes synthetic
1024-point clouds at a fixed rate and, as soon as a frame's track arrives, a robot state,
so the policy answers every frame (live, the policy runs on the robot's 0.15 s tick and uses
the newest track: the tick's wait comes on top, by design, and is not latency). Every message
carries its frame's capture time, so each arrival here is timed against it on one clock.

Figures: ``stage_perception_ms`` (capture -> track here), ``stage_policy_ms`` (track here ->
action here: robot-state transport, policy step, action transport), ``stage_safety_ms``
(action -> command here: validation, IK, transport), ``pipeline_capture_to_command_ms`` (end
to end) and ``pipeline_frames_lost`` (frames with no command within ``lost_after_s``, by
where the chain broke).

``watchers``, if given, is entered once the nodes are alive and left after the last frame:
whatever it starts watches the same namespace while every frame is timed (app/bench/browsers.py:
a dashboard node and browsers).
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Callable, ContextManager

import numpy as np

from app.bench.pipeline import _stats, synthetic_cloud
from app.runtime.messages import (
    Array,
    Codec,
    Decoder,
    Header,
    PerceptionTrack,
    PolicyAction,
    RobotState,
    SafetyCommand,
    topics,
)
from app.runtime.realtime import live_pipeline
from core.panda import HOME_JOINTS
from core.panda_kinematics import PandaModel


def home_pose() -> np.ndarray:
    """The hand pose of the home posture: a robot state must agree with its own joints."""
    return PandaModel(HOME_JOINTS).forward(np.array(HOME_JOINTS))

TRIAL_UID = "bench-0"


def bench_pipeline_stages(frames: int = 1000, fps: float = 30.0, points: int = 1024, *, warmup: int = 30,
                          lost_after_s: float = 1.0, policy: str = "servo",
                          watchers: Callable[[object, str], ContextManager] | None = None) -> dict:
    if frames < 1 or fps <= 0:
        raise ValueError("frames must be >= 1 and fps > 0")
    period = 1.0 / fps
    T_world_ee = home_pose()
    arrivals: dict[str, dict[float, float]] = {"track": {}, "action": {}, "command": {}}
    lock = threading.Lock()
    with contextlib.ExitStack() as stack:
        session, namespace = stack.enter_context(live_pipeline(policy))
        if watchers is not None:
            stack.enter_context(watchers(session, namespace))
        key = lambda name: topics.key(namespace, name)  # noqa: E731
        codec = Codec()
        state_pub = session.declare_publisher(key(topics.ROBOT_STATE))
        cloud_pub = session.declare_publisher(key(topics.CAMERA_CLOUD))
        state_seq = [0]
        decoders = {"track": Decoder(PerceptionTrack), "action": Decoder(PolicyAction), "command": Decoder(SafetyCommand)}

        def arrived(stage: str):
            def on_sample(sample) -> None:
                t = time.time()
                msg = decoders[stage].decode(sample.payload)
                if msg is None:
                    return
                with lock:
                    arrivals[stage].setdefault(msg.header.capture_time_s, t)
                if stage == "track":  # the robot's tick for this frame
                    state = RobotState(header=Header(source="bench", seq=state_seq[0], capture_time_s=time.time()),
                                       joint_positions_rad=HOME_JOINTS, finger_width_m=0.08,
                                       T_world_ee=Array.from_numpy(T_world_ee), trial_uid=TRIAL_UID,
                                       trial_time_s=msg.header.capture_time_s - t0)
                    state_seq[0] += 1
                    state_pub.put(codec_state.encode(state))
            return on_sample

        codec_state = Codec()  # the callback thread's own encoder
        t0 = time.time()
        subscribers = [session.declare_subscriber(key(name), arrived(stage)) for stage, name in
                       (("track", topics.PERCEPTION_TRACK), ("action", topics.POLICY_ACTION),
                        ("command", topics.SAFETY_COMMAND))]
        rng = np.random.default_rng(0)
        captures = []
        try:
            next_t = time.perf_counter()
            for seq in range(warmup + frames):
                delay = next_t - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                capture = time.time()
                cloud_pub.put(codec.encode(synthetic_cloud(capture - t0, rng, seq=seq, capture_time_s=capture,
                                                           n_object=points, trial_uid=TRIAL_UID)))
                if seq >= warmup:
                    captures.append(capture)
                next_t += period
            time.sleep(lost_after_s)
        finally:
            for s in subscribers:
                s.undeclare()
    with lock:
        track, action, command = (dict(arrivals[k]) for k in ("track", "action", "command"))
    done = [c for c in captures if c in command and command[c] - c <= lost_after_s]
    chained = [c for c in done if c in track and c in action]
    ms = lambda a, b: [(b[c] - a.get(c, c)) * 1e3 for c in chained]  # noqa: E731
    common = {"frames": frames, "fps": fps, "object_points": points, "policy": policy,
              "nodes": "perception, policy, safety: supervised processes, Zenoh peers on 127.0.0.1"}
    lost = frames - len(done)
    missing = [c for c in captures if c not in done]
    # where each lost frame's chain broke: no track, or no action answered that track, or no command
    broke = {"no_track": sum(c not in track for c in missing),
             "no_action": sum(c in track and c not in action for c in missing),
             "no_command": sum(c in action for c in missing)}
    return {
        "stage_perception_ms": _stats([(track[c] - c) * 1e3 for c in chained], "ms", **common),
        "stage_policy_ms": _stats(ms(track, action), "ms", **common),
        "stage_safety_ms": _stats(ms(action, command), "ms", **common),
        "pipeline_capture_to_command_ms": _stats([(command[c] - c) * 1e3 for c in done], "ms", **common),
        "pipeline_frames_lost": {"median": lost, "p95": lost, "p99": lost, "unit": "frames", "n": frames,
                                 "lost_after_s": lost_after_s, **broke,
                                 "note": "no_action: the robot-state tick sent on a track's arrival here reached "
                                         "the policy node before that track did, so it acted on the previous "
                                         "frame (live, ticks are independent of frames)"},
    }


if __name__ == "__main__":  # pragma: no cover - manual run
    import json
    import sys

    print(json.dumps(bench_pipeline_stages(frames=int(sys.argv[1]) if len(sys.argv) > 1 else 300), indent=1))
