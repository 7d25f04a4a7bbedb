"""Named evaluation suites with fixed seeds: what ``handover trials --suite NAME`` runs.

- ``paper``: the paper's ten objects x HandoverSim's five settings x 3, seed 0;
- ``generalization``: the held-out generated objects (sim_handover/procedural.py) x one held-out
  generated motion of each family (sim_handover/motion_families.py): shapes and motions no
  training run draws;
- ``faults``: the paper suite with a fifth of the camera's frames lost and the rest 100 ms late;
- ``validation``: generated objects and motions from the validation seeds, for choosing
  checkpoints and thresholds; no reported suite uses them.
"""

from __future__ import annotations

import dataclasses

from core.suite import HOUSEHOLD_OBJECTS, SETTINGS
from sim_handover.motion_families import HELD_OUT_MOTIONS, MOTION_FAMILIES, generated_motion_names
from sim_handover.procedural import HELD_OUT_OBJECTS, procedural_names


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    objects: tuple[str, ...]
    settings: tuple[str, ...]
    repeats: int
    seed: int
    camera: tuple[tuple[str, float], ...] = ()  # CameraConfig fields the suite runs under

    @property
    def size(self) -> int:
        return len(self.objects) * len(self.settings) * self.repeats

    def under_camera(self, trial_config):
        """``trial_config`` (a TrialConfig) with the suite's camera fields."""
        camera = dataclasses.replace(trial_config.camera, **dict(self.camera))
        return dataclasses.replace(trial_config, camera=camera)


FAULTY_CAMERA = (("drop_fraction", 0.2), ("latency_s", 0.1))

SUITES: dict[str, Suite] = {s.name: s for s in (
    Suite("paper", HOUSEHOLD_OBJECTS, SETTINGS, repeats=3, seed=0),
    Suite("generalization", HELD_OUT_OBJECTS, HELD_OUT_MOTIONS[:len(MOTION_FAMILIES)], repeats=1, seed=0),
    Suite("faults", HOUSEHOLD_OBJECTS, SETTINGS, repeats=3, seed=0, camera=FAULTY_CAMERA),
    Suite("validation", tuple(procedural_names(len(HELD_OUT_OBJECTS), "validation")),
          tuple(generated_motion_names(len(MOTION_FAMILIES), "validation")), repeats=1, seed=1),
)}


def suite(name: str, repeats: int | None = None) -> Suite:
    """The named suite; with ``repeats``, that many repeats of its trials instead of its own
    (the first ones are the suite's: more paired trials for a comparison that needs them)."""
    if name not in SUITES:
        raise KeyError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    if repeats is not None and repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    return SUITES[name] if repeats is None else dataclasses.replace(SUITES[name], repeats=repeats)
