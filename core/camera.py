"""The camera's vocabulary: pixel labels, the camera model (intrinsics, placement, sensor
model), a depth frame, and projection between pixels and world points.

Conventions:

* World frame = robot base frame (x forward toward the person, y left, z up), metres.
* Camera frame is OpenCV's: z along the optical axis, x right, y down in the image.
* Pixel (u, v) = (column, row); the ray of a pixel goes through its centre, and pixel
  centres sit at integer coordinates (OpenCV), so the exact image centre is
  ((W - 1) / 2, (H - 1) / 2).
* Depth is z-depth (distance along the optical axis, what a depth camera reports), not
  ray length; 0 means "no measurement".
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from core.transforms import invert, make_pose, transform_points


class Label(enum.IntEnum):
    """Per-pixel semantic label. The table (and anything static) counts as BACKGROUND."""

    BACKGROUND = 0
    OBJECT = 1
    HAND = 2
    ROBOT = 3


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Every camera default lives here: resolution, intrinsics, placement, sensor model."""

    # Azure Kinect depth mode NFOV 2x2 binned: 320 x 288 at up to 30 fps.
    width: int = 320
    height: int = 288
    # Pinhole intrinsics of the (undistorted) depth image. The Azure Kinect depth camera's
    # factory calibration stores fx, fy normalised by its 1024 px sensor; typical units
    # read fx ~= fy ~= 0.492 * 1024 ~= 504 px, and the NFOV modes crop the sensor without
    # scaling, so NFOV unbinned (640 x 576) has fx ~= 504 and 2x2 binning halves it to
    # ~252. (The datasheet's 75 x 65 deg NFOV is wider than 2*atan(160/252) = 65 deg
    # because the real lens is strongly distorted; we render an ideal pinhole image.)
    # Real units have their principal point a few pixels off centre; we use the centre.
    fx: float = 252.0
    fy: float = 252.0
    cx: float = 159.5
    cy: float = 143.5
    # Frame rate the simulator captures at (the camera itself renders on request).
    fps: float = 15.0
    # Pose: on the robot's right, 1 m to the side of the handover zone, slightly above it.
    position: tuple[float, float, float] = (0.6, -1.0, 0.65)
    look_at: tuple[float, float, float] = (0.6, 0.0, 0.3)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    # NFOV binned operating range is 0.5-5.46 m on the datasheet; we keep readings from
    # 0.25 m (hand close to the sensor) and cut at 2.5 m so the far room is never seen.
    depth_min_m: float = 0.25
    depth_max_m: float = 2.5
    # sigma(z) = base + quadratic * z**2: ToF noise grows roughly with the square of the
    # distance (signal falls off as 1/z^2). 2 mm at 1 m, 7 mm at 2.5 m, in line with
    # published Azure Kinect NFOV measurements (1-3 mm std at 1 m; datasheet bound 17 mm).
    noise_std_base_m: float = 0.001
    noise_std_quadratic: float = 0.001
    # Fraction of pixels that randomly return no depth (low IR return, multipath).
    dropout_prob: float = 0.015
    # A pixel whose true depth differs from a 4-neighbour by more than this is dropped,
    # like the sensor's invalidation of "flying pixels" that mix foreground and background.
    edge_dropout_m: float = 0.05
    # Optional world-frame box (min and max corners). When set, only the pixels in the
    # bounding rectangle of the box's projection are cast; the rest are missing. This cuts
    # render time when the perception stack only needs the handover workspace.
    roi_min: tuple[float, float, float] | None = None
    roi_max: tuple[float, float, float] | None = None
    # Focus: cast only the pixels that can see the meshes with these labels (their projected
    # bounding boxes plus a margin), inside the ROI. Rays are the camera's main cost (~100 ns
    # each on one core), and perception needs only object and hand points; what the focus
    # leaves out is reported missing. Empty = the whole ROI every frame.
    focus_labels: tuple[int, ...] = ()
    focus_margin_px: int = 6
    # Threads for Open3D's BVH build and ray cast. 1 keeps a trial on one core, so that
    # trials run in parallel processes do not oversubscribe the CPU; 0 = Open3D's choice.
    raycast_threads: int = 1
    # The simulated camera's transport faults, applied by the simulator in every mode (a real
    # camera brings its own): this fraction of frames never arrives; each arriving frame comes
    # latency_s after its capture, plus a uniformly drawn jitter of up to latency_jitter_s, and
    # frames stay in capture order.
    drop_fraction: float = 0.0
    latency_s: float = 0.0
    latency_jitter_s: float = 0.0

    def __post_init__(self):
        if not 0.0 <= self.drop_fraction < 1.0:
            raise ValueError(f"drop_fraction must be in [0, 1), got {self.drop_fraction}")
        if self.latency_s < 0 or self.latency_jitter_s < 0:
            raise ValueError(f"latency_s and latency_jitter_s must be >= 0, got {self.latency_s}, {self.latency_jitter_s}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("width and height must be positive")
        if not 0.0 < self.depth_min_m < self.depth_max_m:
            raise ValueError("need 0 < depth_min_m < depth_max_m")
        if (self.roi_min is None) != (self.roi_max is None):
            raise ValueError("roi_min and roi_max must be given together")
        if self.roi_min is not None and np.any(np.asarray(self.roi_min) > np.asarray(self.roi_max)):
            raise ValueError("roi_min must be <= roi_max on every axis")
        forward = np.subtract(self.look_at, self.position)
        up = np.asarray(self.up, dtype=float)
        if np.linalg.norm(np.cross(forward, up)) <= 1e-9 * np.linalg.norm(forward) * np.linalg.norm(up):
            raise ValueError("look_at must differ from position and not lie along up")

    @property
    def faulty(self) -> bool:
        """Some frames are dropped or late."""
        return self.drop_fraction > 0 or self.latency_s > 0 or self.latency_jitter_s > 0

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def T_world_camera(self) -> np.ndarray:
        """4x4 camera pose in the world, OpenCV axes: z toward look_at, x right, y down.

        Right = forward x up, so ``up`` appears at the top of the image (down = -up,
        projected onto the image plane).
        """
        position = np.asarray(self.position, dtype=float)
        z = np.asarray(self.look_at, dtype=float) - position
        z /= np.linalg.norm(z)
        x = np.cross(z, self.up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return make_pose(position, np.column_stack([x, y, z]))


@dataclasses.dataclass
class Frame:
    """One depth frame. Pixels outside the ROI rectangle are missing like any other."""

    depth: np.ndarray  # (H, W) float32 z-depth in metres; 0 = missing
    labels: np.ndarray  # (H, W) uint8 Label values; BACKGROUND where missing
    T_world_camera: np.ndarray  # 4x4 float64
    intrinsics: np.ndarray  # 3x3 K, float64
    capture_time: float  # simulation time of the exposure, seconds


def project_points(K: np.ndarray, T_world_camera: np.ndarray, points) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixel coordinates (N, 2) as (u, v) and z-depth (N,).

    Points at or behind the camera plane get non-finite or meaningless pixel coordinates:
    check ``z > 0`` before using ``uv``.
    """
    p_cam = transform_points(invert(T_world_camera), points)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = p_cam[:, :2] / z[:, None] * np.diag(K)[:2] + K[:2, 2]
    return uv, z


def backproject_pixels(K: np.ndarray, T_world_camera: np.ndarray, uv, depth) -> np.ndarray:
    """Pixel coordinates (N, 2) as (u, v) with z-depth (N,) -> world points (N, 3).

    Computes in the floating dtype of ``depth`` (float32 in, float32 out), so the per-frame
    point cloud never goes through float64. The camera-frame points are built as a (4, N)
    homogeneous array and moved to the world in one matrix product: numpy broadcasting over
    a trailing axis of length 2 or 3 is several times slower than this.
    """
    uv = np.asarray(uv)
    depth = np.asarray(depth)
    dtype = depth.dtype if depth.dtype.kind == "f" else np.float64
    K = K.astype(dtype, copy=False)
    p_cam = np.empty((4, len(depth)), dtype)
    np.multiply(uv[:, 0] - K[0, 2], depth / K[0, 0], out=p_cam[0])
    np.multiply(uv[:, 1] - K[1, 2], depth / K[1, 1], out=p_cam[1])
    p_cam[2] = depth
    p_cam[3] = 1.0
    return p_cam.T @ T_world_camera[:3].T.astype(dtype)


def frame_to_points(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """Labelled world-frame point cloud of a frame: (P, 3) float32 points, (P,) uint8 labels.

    Missing pixels (depth 0) are dropped; points come in row-major pixel order.
    """
    v, u = np.nonzero(frame.depth)
    uv = np.column_stack([u, v]).astype(np.float32)
    return backproject_pixels(frame.intrinsics, frame.T_world_camera, uv, frame.depth[v, u]), frame.labels[v, u]
