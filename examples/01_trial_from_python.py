"""One lock-step handover trial from Python, with each policy in turn.

A trial is named by a `TrialKey` (object, setting, repeat, batch seed): the key alone fixes
how the person holds the object and moves it, so every policy meets the very same trial.
`TrialRunner` runs it in simulated time, the policy every 0.15 s; `LockstepSafety` puts the
live pipeline's safety stage between the policy and the arm, as `handover trials` does.

    .venv/bin/python examples/01_trial_from_python.py
    .venv/bin/python examples/01_trial_from_python.py --object pen --setting left_to_right --policies expert
"""

from __future__ import annotations

import tyro

from app.policies import make_policy
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner


def main(object: str = "mug", setting: str = "middle", policies: tuple[str, ...] = ("expert", "servo"),
         seed: int = 0, repeat: int = 0) -> None:
    """Run one trial per policy and print its outcome.

    Args:
        object: a library object (mug, pen, plate, ...), pool_NNN or an object spec (.toml).
        setting: left, middle, right, left_to_right or right_to_left.
        policies: policy names, as for `handover trials --policy`.
        seed: the batch seed the trial's own seed derives from.
        repeat: the repeat index (another seed, another way of holding the object).
    """
    config = TrialConfig()
    key = TrialKey(object, setting, repeat, seed)
    for name in policies:
        policy = make_policy(name, expert=config.expert)
        result = TrialRunner(key, policy, config, to_joints=LockstepSafety()).run()
        handover = f"{result.time_to_handover_s:.2f} s" if result.time_to_handover_s is not None else "none"
        print(f"{name}: {result.outcome}, time to handover {handover}, grasp attempts {result.grasp_attempts}, "
              f"closest to the hand {result.min_hand_distance_m * 100:.1f} cm")


if __name__ == "__main__":
    tyro.cli(main)
