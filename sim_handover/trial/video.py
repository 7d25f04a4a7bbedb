"""Short clips of trials from a viewing camera, so a person can see what happened.

Frames come from the same ray-casting camera as the sensor, from a viewpoint beside the
scene, coloured by label and shaded by depth; written as an animated GIF.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from core.camera import CameraConfig, Label
from sim_handover.camera import RaycastCamera

LABEL_COLOURS = {
    Label.BACKGROUND: (150, 130, 110),  # the table
    Label.OBJECT: (40, 120, 230),
    Label.HAND: (235, 180, 140),
    Label.ROBOT: (200, 200, 205),
}
SKY = np.array((245, 245, 245), dtype=np.uint8)

VIEW_CAMERA = CameraConfig(width=320, height=240, fx=260.0, fy=260.0, cx=159.5, cy=119.5,
                           position=(0.2, 0.9, 0.7), look_at=(0.5, 0.0, 0.33),
                           noise_std_base_m=0.0, noise_std_quadratic=0.0, dropout_prob=0.0)


def colourise(depth: np.ndarray, labels: np.ndarray) -> np.ndarray:
    image = np.empty(depth.shape + (3,), dtype=np.uint8)
    image[:] = SKY
    hit = depth > 0
    if hit.any():
        near, far = np.percentile(depth[hit], [2, 98])
        shade = 1.0 - 0.45 * np.clip((depth - near) / max(far - near, 1e-6), 0, 1)
        for label, colour in LABEL_COLOURS.items():
            mask = hit & (labels == label)
            image[mask] = (np.asarray(colour) * shade[mask, None]).astype(np.uint8)
    return image


@dataclasses.dataclass
class ClipRecorder:
    """Collects one view per policy step; ``save`` writes the GIF at real-time speed."""

    policy_dt_s: float
    camera: RaycastCamera = dataclasses.field(default_factory=lambda: RaycastCamera(VIEW_CAMERA))
    frames: list[np.ndarray] = dataclasses.field(default_factory=list)

    def capture(self, world) -> None:
        frame = self.camera.render(world.scene_meshes(), np.random.default_rng(0), noise=False)
        self.frames.append(colourise(frame.depth, frame.labels))

    def save(self, path: Path) -> Path:
        path.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(path, np.stack(self.frames), duration=int(self.policy_dt_s * 1000), loop=0)
        return path
