"""Pure geometry and colour helpers for the dashboard node: what to draw, as numpy arrays; no viser calls here.

Frames follow docs/architecture.md: world = robot base; the hand frame has z along the approach and
the fingers opening along y, as the gripper keypoints assume.
"""

from __future__ import annotations

import math
import socket

import numpy as np

from core.camera import CameraConfig, Label
from core.errors import ConfigError
from core.transforms import GRIPPER_KEYPOINTS, quat_from_rotation

# Point colours by label: saturated, so the camera's points stand out on the meshes.
POINT_COLORS: dict[Label, tuple[int, int, int]] = {
    Label.ROBOT: (110, 110, 120),
    Label.OBJECT: (0, 230, 255),
    Label.HAND: (255, 110, 30),
    Label.BACKGROUND: (95, 75, 55),
}
MAX_BACKGROUND_POINTS = 8000  # table points are thinned to this; object/hand/robot points all kept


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


def gripper_outline_segments(keypoints: np.ndarray = GRIPPER_KEYPOINTS) -> np.ndarray:
    """(4, 2, 3) line segments of the gripper outline in the hand frame, from the six
    keypoints (``core.transforms.GRIPPER_KEYPOINTS``): the stem from the palm to the finger base, the finger base
    and the two fingers (the usual GA-DDPG drawing)."""
    k = np.asarray(keypoints, dtype=np.float64)
    finger_base_centre = (k[2] + k[3]) / 2
    return np.array([[k[0], finger_base_centre], [k[2], k[3]], [k[2], k[4]], [k[3], k[5]]], np.float32)


def box_edge_segments(lower, upper) -> np.ndarray:
    """(12, 2, 3) edges of the axis-aligned box between corners ``lower`` and ``upper``."""
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
        raise ValueError(f"box corners must be two 3-vectors with lower < upper, got {lo} and {hi}")
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    # Corner index bits are (x, y, z); an edge joins two corners differing in one bit.
    edges = [(a, a | bit) for a in range(8) for bit in (1, 2, 4) if not a & bit]
    return corners[np.array(edges)].astype(np.float32)


def covariance_ellipsoid(covariance: np.ndarray, n_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, semi-axis lengths) of the ``n_sigma`` position ellipsoid of a covariance over
    position (3x3) or position and velocity (6x6, its top-left block is used): a unit sphere
    scaled by the lengths along its local axes, then rotated by wxyz."""
    c = np.asarray(covariance, dtype=np.float64)
    if c.shape not in ((3, 3), (6, 6)):
        raise ValueError(f"covariance must be 3x3 or 6x6, got shape {c.shape}")
    eigenvalues, eigenvectors = np.linalg.eigh((c[:3, :3] + c[:3, :3].T) / 2)
    if np.linalg.det(eigenvectors) < 0:  # a rotation, not a reflection
        eigenvectors[:, 2] *= -1
    return quat_from_rotation(eigenvectors), n_sigma * np.sqrt(np.clip(eigenvalues, 0.0, None))


def has_estimate(status: str, position: np.ndarray, covariance: np.ndarray) -> bool:
    """Whether a track has a position estimate to draw: none before its first measurement
    (``init``, NaN by design) or once ``lost``."""
    return status not in ("init", "lost") and bool(np.isfinite(position).all() and np.isfinite(covariance).all())


def frustum_fov_aspect(camera: CameraConfig) -> tuple[float, float]:
    """(vertical field of view in radians, width / height) of the camera's pinhole image."""
    return 2 * math.atan(camera.height / 2 / camera.fy), camera.width / camera.height


def check_bindable(host: str) -> None:
    """Fail fast on an address this machine cannot listen on (viser would retry forever)."""
    try:
        family = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
    except OSError as e:
        raise ConfigError(f"cannot serve on host {host!r}: {e}") from None


def server_url(host: str, port: int) -> str:
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"
