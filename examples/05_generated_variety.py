"""Generated objects and motions, and a motion-capture CSV, through handover trials.

A generated object (`proc-<family>-<seed>`) and a generated motion (`gen-<family>-<seed>`)
are fixed by their names; each trial's seed picks how the person holds the object, among the
grips that leave the robot grasps. The same trial loop then runs a recorded motion: a CSV of
timestamped object poses (examples/motions/mocap_wave.csv; the columns in docs/specs.md).

    .venv/bin/python examples/05_generated_variety.py
    .venv/bin/python examples/05_generated_variety.py --object proc-tool-3 --motion gen-wander-7
    .venv/bin/handover trials --policy expert --objects procedural:10 --settings random:6 --workers 2
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tyro

from app.policies import make_policy
from sim_handover.mocap import load_mocap_csv
from sim_handover.motion_families import resolve_motion
from sim_handover.motions import MotionConfig, motion_peaks
from sim_handover.procedural import procedural_object
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import NotOfferable, TrialConfig, TrialKey, TrialRunner, offerable_grips

MOCAP = Path(__file__).resolve().parent / "motions" / "mocap_wave.csv"


def report(policy: str, result) -> None:
    handover = f"{result.time_to_handover_s:.2f} s" if result.time_to_handover_s is not None else "none"
    print(f"{policy}: {result.outcome}, time to handover {handover}, grasp attempts {result.grasp_attempts}, "
          f"held by {result.grip}")


def main(object: str = "proc-cup-12", motion: str = "gen-sweep-4", policy: str = "expert", seed: int = 0) -> None:
    """Describe the generated object and motion, run one trial with them, then one with the CSV.

    Args:
        object: a generated object, proc-<family>-<seed>.
        motion: a generated motion, gen-<family>-<seed> (or a paper setting).
        policy: the policy, as for `handover trials --policy`.
        seed: the batch seed.
    """
    model = procedural_object(object)
    size = " x ".join(f"{e * 100:.1f}" for e in model.extents)
    print(f"object {model.name}: {size} cm, {model.mass_kg:.3f} kg, friction {model.friction:.2f}, "
          f"{len(model.parts)} parts")
    path = resolve_motion(motion, MotionConfig(), np.random.default_rng(0))
    speed, acceleration, turn = motion_peaks(path)
    print(f"motion {motion}: moves {path.times[0]:.1f}-{path.times[-1]:.1f} s, peak {speed:.2f} m/s, "
          f"{acceleration:.1f} m/s^2, turning at up to {np.degrees(turn):.0f} deg/s")
    config = TrialConfig()
    try:
        offerable_grips(model, config)
    except NotOfferable as refusal:  # too small for the gripper to take from a person's fingers
        print(f"refused: {refusal}")
        return
    make = lambda: make_policy(policy, expert=config.expert)  # noqa: E731
    report(policy, TrialRunner(TrialKey(object, motion, 0, seed), make(), config, to_joints=LockstepSafety()).run())

    recording = load_mocap_csv(MOCAP, config.motion)
    print(f"motion {recording.name}: recorded, {MOCAP.name}")
    report(policy, TrialRunner(TrialKey(object, recording.name, 0, seed), make(), config, trial_spec=recording,
                               to_joints=LockstepSafety()).run())


if __name__ == "__main__":
    tyro.cli(main)
