"""``handover bench faults``: the safety layer under faults, each case with the safe state the
robot reaches, how soon after the fault, and whether the trial's record is complete.

Lock-step cases (simulated time, the safety stage in-process, sim_handover/trial/lockstep.py): dropped
frames, frames 200 ms late, NaN hand points, a NaN action. Live cases (wall-clock time, the
node processes of app/runtime/realtime.py under the supervisor, the servo policy in its own node):
the policy node killed with SIGKILL mid-approach and restarted by the supervisor, the
robot's link to the safety node lost (the safety node killed with SIGKILL), and the e-stop
pressed mid-approach. Time to the safe state: from the fault to the first physics step from
which every joint stays below ``AT_REST_RADPS`` (0.01 rad/s) to the end of the trial, or,
where motion resumes (a restarted node), until it moves again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import threading
import time
import uuid

import numpy as np

from app.policies import make_policy
from app.runtime.heartbeat import HeartbeatMonitor
from app.runtime.messages import Codec, EStop, Header, topics
from sim_handover.trial.lockstep import CameraOrTrueHand, HandSighting, LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialResult, TrialRunner

KEY = TrialKey("mug", "middle", 0, 0)
FAULT_AT_S = 1.2  # mid-approach: the expert is moving toward the object by then
LIVE_FAULT_STEP = 6  # policy steps into a live trial (0.9 s): mid-approach
AT_REST_RADPS = 0.01
SHORT = TrialConfig(judge=dataclasses.replace(TrialConfig().judge, timeout_s=4.0))
LOCKSTEP_CASES = ("dropped_frames", "delayed_frames", "nan_points", "nan_action")
LIVE_CASES = ("policy_killed", "safety_killed", "estop", "estop_safety_killed")
KILL_AFTER_ESTOP_STEPS = 3  # estop_safety_killed: the safety node dies this many steps after the press


class FaultyHand:
    """The ideal hand source (sim_handover/trial/lockstep.py), with a perception fault from ``FAULT_AT_S`` on."""

    def __init__(self, fault: str):
        self.fault, self.inner, self.history = fault, CameraOrTrueHand(), []

    def __call__(self, runner) -> HandSighting | None:
        sighting = self.inner(runner)
        self.history.append(sighting)
        if runner.world.time < FAULT_AT_S:
            return sighting
        if self.fault == "dropped_frames":  # nothing arrives any more
            return None
        if self.fault == "delayed_frames":  # every frame 200 ms late
            late = [s for s in self.history if s.capture_time_s <= runner.world.time - 0.2 + 1e-9]
            return late[-1] if late else None
        if self.fault == "nan_points":
            points = sighting.points.copy()
            points[::7] = math.nan
            return HandSighting(points, sighting.velocity_mps, sighting.capture_time_s)
        raise ValueError(f"unknown perception fault {self.fault!r}")


class NaNAction(LockstepSafety):
    """The policy's action turns NaN from ``FAULT_AT_S`` on."""

    _now = 0.0

    def action(self, command, T_world_ee, phase):
        fields = super().action(command, T_world_ee, phase)
        if self._now >= FAULT_AT_S:
            fields["delta_pose"] = np.full(6, math.nan)
        return fields

    def __call__(self, command, runner):
        self._now = runner.world.time
        return super().__call__(command, runner)


class MotionProbe:
    """The arm's peak joint speed after every physics step of a trial (wraps ``physics_step``)."""

    def __init__(self):
        self.samples: list[tuple[float, float]] = []

    def attach(self, runner: TrialRunner) -> None:
        step = runner.physics_step

        def probed() -> bool:
            going = step()
            self.samples.append((runner.world.time, float(np.max(np.abs(runner.world.joint_velocities())))))
            return going

        runner.physics_step = probed

    def speed_at(self, t: float) -> float:
        before = [v for s, v in self.samples if s <= t]
        return before[-1] if before else 0.0

    def rest_and_resume(self, t_fault: float) -> tuple[float, float | None]:
        """Seconds from ``t_fault`` until the arm is first at rest (inf: never), and when it
        moved again after that (None: not within the trial)."""
        rest_at = next((t for t, v in self.samples if t >= t_fault and v < AT_REST_RADPS), None)
        if rest_at is None:
            return math.inf, None
        resumed = next((t for t, v in self.samples if t > rest_at and v >= 10 * AT_REST_RADPS), None)
        return rest_at - t_fault, resumed


def record_complete(result: TrialResult) -> bool:
    """Judged, the Trials JSON fields all filled in, the timeline closed by ``trial_end``."""
    doc = result.to_json()
    # null by meaning: no time to handover without a success, no close distance without a close
    may_be_null = {"time_to_handover_s"} | ({"final_close_grasp_error_m"} if not result.grasp_attempts else set())
    filled = all(doc[k] is not None for k in doc if k not in may_be_null)
    return filled and result.outcome not in ("error", "") and bool(result.events) and result.events[-1]["kind"] == "trial_end"


def _report(case: str, what: str, result: TrialResult, probe: MotionProbe, t_fault: float, safe_state: str,
            **extra) -> dict:
    return {"case": case, "what": what, "safe_state": safe_state, "fault_at_s": t_fault,
            "speed_at_fault_radps": probe.speed_at(t_fault),
            "time_to_safe_state_s": probe.rest_and_resume(t_fault)[0], "outcome": result.outcome,
            "protective_stops": result.protective_stops, "hand_contact": "hand_contact" in result.failures,
            "max_joint_acceleration_ratio": result.max_joint_acceleration_ratio,
            "record_complete": record_complete(result), **extra}


def lockstep_case(fault: str) -> tuple[dict, LockstepSafety]:
    """One lock-step fault case: its report and the safety layer (its decisions, for tests)."""
    safety = NaNAction() if fault == "nan_action" else LockstepSafety(hand_source=FaultyHand(fault))
    runner = TrialRunner(KEY, make_policy("expert"), SHORT, to_joints=safety)
    probe = MotionProbe()
    probe.attach(runner)
    result = runner.run()
    after = [d for t, d in safety.decisions if t >= FAULT_AT_S]
    reasons = sorted({d.reason for d in after if d.reason})
    stopped = [d for d in after if d.halt]
    state = "protective_stop" if stopped and all(d.protective_stop for d in stopped) else "halt" if stopped else "moving"
    what = f"{len(stopped)} of {len(after)} decisions after the fault stopped the arm ({', '.join(reasons) or 'none'})"
    return _report(fault, what, result, probe, FAULT_AT_S, state, reasons=reasons), safety


@contextlib.contextmanager
def live_servo_pipeline():
    """The live pipeline with the servo policy in its own node: (session, namespace, monitor)."""
    from app.runtime.realtime import live_pipeline

    with live_pipeline("servo") as (session, namespace):
        monitor = HeartbeatMonitor(session, namespace)
        try:
            yield session, namespace, monitor
        finally:
            monitor.close()


def _wait_alive(monitor: HeartbeatMonitor, node: str, not_pid: int, timeout_s: float) -> float | None:
    """Seconds until ``node`` is alive again in a process other than ``not_pid`` (None: not in time)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        seen = monitor.seen(node)
        if seen.beat is not None and seen.beat.pid != not_pid and monitor.status(node) == "alive":
            return time.monotonic() - t0
        time.sleep(0.05)
    return None


def live_case(case: str, session, namespace: str, monitor: HeartbeatMonitor) -> dict:
    """One live fault case, on a pipeline from :func:`live_servo_pipeline`."""
    from app.nodes.sim_node import SimNode

    pressed = case in ("estop", "estop_safety_killed")
    config = SHORT if case == "estop" else TrialConfig(judge=dataclasses.replace(TrialConfig().judge, timeout_s=10.0))
    sim = SimNode(session, namespace, config, policy_name="servo", session_uid=uuid.uuid4().hex[:8])
    codec, probe, fault = Codec(), MotionProbe(), {}
    estop = session.declare_publisher(topics.key(namespace, topics.CONTROL_ESTOP))

    def inject(runner: TrialRunner) -> None:
        if runner.step_index == 1:
            probe.attach(runner)
        if runner.step_index == LIVE_FAULT_STEP:
            fault["t"], fault["wall"] = runner.time_s, time.monotonic()
            if pressed:
                estop.put(codec.encode(EStop(header=Header(source="bench", seq=0, capture_time_s=time.time()),
                                             engaged=True, reason="bench")))
        kill_at = LIVE_FAULT_STEP + (KILL_AFTER_ESTOP_STEPS if case == "estop_safety_killed" else 0)
        if case != "estop" and runner.step_index == kill_at:
            node = "policy" if case == "policy_killed" else "safety"
            pid = monitor.seen(node).beat.pid
            os.kill(pid, signal.SIGKILL)
            # timed from the kill, while the trial goes on
            back = threading.Thread(target=lambda: fault.update(back_s=_wait_alive(monitor, node, pid, 30.0)),
                                    daemon=True)
            back.start()
            fault["waiter"] = back

    try:
        result = sim.run_trial(KEY, on_step=inject)
        stats = sim.stats()
    finally:
        if "waiter" in fault:  # a restarted safety node must be up to hear the reset below
            fault["waiter"].join(timeout=30.0)
        if pressed:  # the dashboard's Reset: the latch is released only explicitly
            estop.put(codec.encode(EStop(header=Header(source="bench", seq=1, capture_time_s=time.time()), engaged=False)))
        estop.undeclare()
        sim.close()
    t_fault = fault.get("t", math.inf)
    if case == "estop":
        return _report(case, "e-stop pressed: latched protective stop until the trial ended", result, probe, t_fault,
                       "protective_stop")
    node = "policy" if case == "policy_killed" else "safety"
    fault["waiter"].join(timeout=30.0)
    back_s = fault.get("back_s")
    _, resumed = probe.rest_and_resume(t_fault)
    if case == "estop_safety_killed":
        what = (f"e-stop pressed, then the safety node SIGKILLed {KILL_AFTER_ESTOP_STEPS} steps later; restarted "
                f"{'%.1f s after the kill' % back_s if back_s is not None else 'not within 30 s'} with the latch "
                f"from its file; motion {'resumed at t=%.2f s: the latch was lost' % resumed if resumed else 'never resumed'}")
        return _report(case, what, result, probe, t_fault, "protective_stop", node_back_after_s=back_s,
                       resumed_at_s=resumed)
    halt_by = "the safety node's policy watchdog (liveliness lost)" if node == "policy" else \
        "the robot's command watchdog (no command for 100 ms)"
    what = (f"{node} node SIGKILLed; halted by {halt_by}; supervisor restarted it "
            f"{'%.1f s after the kill' % back_s if back_s is not None else 'not within 30 s'}; "
            f"motion {'resumed at t=%.2f s' % resumed if resumed else 'did not resume within the trial'}")
    return _report(case, what, result, probe, t_fault, "halt", node_back_after_s=back_s, resumed_at_s=resumed, robot_watchdog_halts=stats["watchdog_halts"])


def bench_faults(cases: tuple[str, ...] = LOCKSTEP_CASES + LIVE_CASES) -> dict:
    results = {}
    for case in (c for c in cases if c in LOCKSTEP_CASES):
        results[f"fault_{case}"], _ = lockstep_case(case)
    live = [c for c in cases if c in LIVE_CASES]
    if live:
        with live_servo_pipeline() as (session, namespace, monitor):
            for case in live:
                results[f"fault_{case}"] = live_case(case, session, namespace, monitor)
    for name, r in results.items():
        print(f"{name:24s} safe state {r['safe_state']:15s} in {r['time_to_safe_state_s']:.2f} s  "
              f"outcome {r['outcome']:8s} stops {r['protective_stops']}  record complete {r['record_complete']}\n"
              f"{'':24s} {r['what']}")
    return results
