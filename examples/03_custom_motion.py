"""A user motion of the person: timed waypoints, a hold and a tremor, as a TOML trial spec.

The example writes the spec (docs/specs.md) into a temporary folder: the object's
centre in the robot base frame (metres) at each waypoint time, held at the first one for
`hold_s` after the robot starts, with a small hand tremor on top; `load_trial_spec` checks
it (times increasing, points inside the handover workspace) and the trial follows it in
place of a setting. The same file runs in a batch with `handover trials --trial-spec FILE`.

    .venv/bin/python examples/03_custom_motion.py
    .venv/bin/python examples/03_custom_motion.py --object pen --hold-s 1.0 --move-s 3.0 --tremor-m 0.005
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import tyro

from app.policies import make_policy
from core.config import SpecError
from sim_handover.motions import load_trial_spec
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

SPEC = """\
name = "wave_in"
hold_s = {hold_s}
tremor_m = {tremor_m}
[[waypoints]]
t = 0.0
position = [0.62, 0.25, 0.30]
[[waypoints]]
t = {move_s}
position = [0.55, -0.10, 0.35]
"""


def main(object: str = "mug", policy: str = "expert", hold_s: float = 0.5, move_s: float = 2.0,
         tremor_m: float = 0.003, seed: int = 0) -> None:
    """Write the motion's spec, load it, and run one trial with it.

    Args:
        object: a library object, pool_NNN or an object spec (.toml).
        policy: the policy, as for `handover trials --policy`.
        hold_s: how long the person holds still at the first waypoint after the robot starts.
        move_s: the time of the second waypoint: the move across, from the left, takes this long.
        tremor_m: amplitude of the hand's tremor (m).
        seed: the batch seed.
    """
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "wave_in.toml"
        path.write_text(SPEC.format(hold_s=hold_s, move_s=move_s, tremor_m=tremor_m))
        try:
            spec = load_trial_spec(path)
        except SpecError as e:  # a malformed spec: the file, the field and what was expected
            raise SystemExit(f"error: {e}") from None
    for t, position in zip(spec.waypoints_t, spec.waypoints):
        print(f"{spec.name}: at {t + spec.hold_s:.2f} s after the robot starts, the object at {list(position)}")
    config = TrialConfig()
    result = TrialRunner(TrialKey(object, spec.name, 0, seed), make_policy(policy, expert=config.expert), config,
                         trial_spec=spec, to_joints=LockstepSafety()).run()
    handover = f"{result.time_to_handover_s:.2f} s" if result.time_to_handover_s is not None else "none"
    print(f"{policy}: {result.outcome}, time to handover {handover}, grasp attempts {result.grasp_attempts}")


if __name__ == "__main__":
    tyro.cli(main)
