"""A user object from a mesh, run through a handover trial.

An object spec is a small TOML file beside a mesh (OBJ or STL) or a single-link URDF: name,
file, scale to metres, mass and friction (docs/specs.md). By default this runs the
shipped flashlight (examples/objects/flashlight.toml); with `--box` it writes a box mesh of
that size and a spec for it into a temporary folder and runs that instead. The grasps of a
new shape are sampled once and cached (~/.cache/handover/grasps).

    .venv/bin/python examples/02_custom_object.py
    .venv/bin/python examples/02_custom_object.py --box 4 6 15 --setting middle
    .venv/bin/handover trials --policy expert --object-spec examples/objects/flashlight.toml
"""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import tyro

from app.policies import make_policy
from core.config import SpecError
from sim_handover.objects import load_object_spec
from sim_handover.trial.lockstep import LockstepSafety
from sim_handover.trial.runner import TrialConfig, TrialKey, TrialRunner

FLASHLIGHT = Path(__file__).resolve().parent / "objects" / "flashlight.toml"


def write_box_spec(folder: Path, size_cm: tuple[float, float, float]) -> Path:
    """A box mesh in centimetres (box.obj) and the spec that scales it to metres (box.toml)."""
    corners = list(itertools.product(*[(-s / 2, s / 2) for s in size_cm]))  # vertex i: bits (x, y, z)
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    lines = [f"v {x} {y} {z}" for x, y, z in corners] + [f"f {a} {b} {c}\nf {a} {c} {d}" for a, b, c, d in quads]
    (folder / "box.obj").write_text("\n".join(lines) + "\n")
    spec = folder / "box.toml"
    spec.write_text('name = "box"\nmesh = "box.obj"\nscale = 0.01\nmass_kg = 0.15\nfriction = 0.8\n')
    return spec


def main(object_spec: Path = FLASHLIGHT, box: tuple[float, float, float] | None = None, setting: str = "left",
         policy: str = "expert", seed: int = 0) -> None:
    """Load the object spec, then run one trial with it.

    Args:
        object_spec: the object's TOML spec.
        box: instead, write a box mesh of this size (cm: x y z) and its spec, and run that.
        setting: left, middle, right, left_to_right or right_to_left.
        policy: the policy, as for `handover trials --policy`.
        seed: the batch seed.
    """
    with tempfile.TemporaryDirectory() as folder:
        spec = write_box_spec(Path(folder), box) if box is not None else object_spec
        try:
            model = load_object_spec(spec)
        except SpecError as e:  # a malformed spec: the file, the field and what was expected
            raise SystemExit(f"error: {e}") from None
        size = " x ".join(f"{e * 100:.1f}" for e in model.extents)
        print(f"object {model.name}: {size} cm, {model.mass_kg} kg, friction {model.friction}, from {spec.name}")
        config = TrialConfig()
        result = TrialRunner(TrialKey(model.name, setting, 0, seed), make_policy(policy, expert=config.expert),
                             config, model=model, to_joints=LockstepSafety()).run()
    handover = f"{result.time_to_handover_s:.2f} s" if result.time_to_handover_s is not None else "none"
    print(f"{policy}: {result.outcome}, time to handover {handover}, grasp attempts {result.grasp_attempts}, "
          f"held by {result.grip}")


if __name__ == "__main__":
    tyro.cli(main)
