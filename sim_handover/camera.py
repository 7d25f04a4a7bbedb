"""Simulated external RGB-D camera (Azure Kinect-like) that renders labelled depth.

The simulator hands this module the world-frame triangle meshes of every body (table,
hand, object, robot links), each tagged with a ``Label``. ``RaycastCamera.render`` ray
casts them with Open3D's Embree-backed ``RaycastingScene`` and returns a ``Frame``
(core/camera.py): a z-depth image with a per-pixel label image, after a sensor model
(depth-dependent Gaussian noise, random missing pixels, flying-pixel dropout at depth edges,
operating range). It needs no PyBullet, so it can be tested and profiled on its own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import open3d as o3d

from core.camera import CameraConfig, Frame, Label, backproject_pixels, project_points


@dataclasses.dataclass
class LabelledMesh:
    """A triangle mesh already placed in the WORLD frame, with the label its pixels get."""

    vertices: np.ndarray  # (N, 3) float32, world frame
    triangles: np.ndarray  # (M, 3) uint32 vertex indices
    label: int  # a Label value


class RaycastCamera:
    """Renders ``Frame``s of a set of labelled world-frame meshes by ray casting.

    The camera is static, so the rays (world-frame origin and direction per pixel of the
    cast rectangle) are built once here; ``render`` only rebuilds the BVH of the moving
    meshes and casts.
    """

    def __init__(self, config: CameraConfig):
        self.config = config
        self.T_world_camera = config.T_world_camera()
        self.K = config.intrinsics()
        self.roi_rect = self._roi_rect()
        # Rays through every pixel centre, built once (the camera is static); a render casts
        # the slice it needs. Directions to the points at z-depth 1 are left unnormalised:
        # their camera-z component is 1, so the hit distance Open3D returns (in units of the
        # direction length) already is the z-depth, with no per-frame conversion.
        u, v = np.meshgrid(np.arange(config.width), np.arange(config.height))
        uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
        origin = self.T_world_camera[:3, 3]
        directions = backproject_pixels(self.K, self.T_world_camera, uv, np.ones(len(uv))) - origin
        rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions], axis=1)
        self._rays = np.ascontiguousarray(rays.reshape(config.height, config.width, 6).astype(np.float32))

    def _roi_rect(self) -> tuple[int, int, int, int]:
        """Half-open pixel rectangle (u0, v0, u1, v1) that is cast; the full image without ROI.

        A ray through a pixel centre can only hit the ROI box if the centre lies in the
        convex hull of the box's projected corners, hence in their bounding rectangle
        (rounded outward, so float error never loses a pixel).
        """
        cfg = self.config
        if cfg.roi_min is None:
            return 0, 0, cfg.width, cfg.height
        corners = np.array(np.meshgrid(*zip(cfg.roi_min, cfg.roi_max), indexing="ij")).reshape(3, 8).T
        return self._box_rect(corners, margin=0)

    def _box_rect(self, corners: np.ndarray, margin: int) -> tuple[int, int, int, int]:
        """Bounding pixel rectangle of projected box corners, grown by ``margin`` pixels."""
        cfg = self.config
        uv, z = project_points(self.K, self.T_world_camera, corners)
        if np.all(z <= 0.0):
            return 0, 0, 0, 0  # box entirely behind the camera
        if np.any(z <= 0.0):
            # The box straddles the camera plane: its projection is unbounded, so every
            # pixel may see it.
            return 0, 0, cfg.width, cfg.height
        u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int) - margin, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 1 + margin, cfg.width)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 1 + margin, cfg.height)
        if u1 <= u0 or v1 <= v0:
            return 0, 0, 0, 0  # projects outside the image
        return int(u0), int(v0), u1, v1

    def cast_rect(self, meshes: Sequence[LabelledMesh]) -> tuple[int, int, int, int]:
        """The pixels a render casts: the ROI, narrowed to the focus meshes if configured."""
        u0, v0, u1, v1 = self.roi_rect
        focus = [m for m in meshes if m.label in self.config.focus_labels]
        if not self.config.focus_labels or not focus:
            return u0, v0, u1, v1
        rects = []
        for m in focus:
            lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
            corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, 8).T
            rects.append(self._box_rect(corners, self.config.focus_margin_px))
        rects = np.array([r for r in rects if r[2] > r[0] and r[3] > r[1]])
        if len(rects) == 0:
            return 0, 0, 0, 0
        f0, g0 = rects[:, :2].min(axis=0)
        f1, g1 = rects[:, 2:].max(axis=0)
        u0, v0, u1, v1 = max(u0, f0), max(v0, g0), min(u1, f1), min(v1, g1)
        return (int(u0), int(v0), int(u1), int(v1)) if u1 > u0 and v1 > v0 else (0, 0, 0, 0)

    def render(
        self,
        meshes: Sequence[LabelledMesh],
        rng: np.random.Generator,
        capture_time: float = 0.0,
        noise: bool = True,
    ) -> Frame:
        """Labelled depth of ``meshes`` as the sensor would report it.

        With ``noise=False`` the frame is the ideal geometric render (only the depth range
        applies) and ``rng`` is not used. With ``noise=True`` the sensor model draws from
        ``rng``, so a given rng state always gives the same frame.
        """
        cfg = self.config
        depth = np.zeros((cfg.height, cfg.width), np.float32)
        labels = np.zeros((cfg.height, cfg.width), np.uint8)
        frame = Frame(depth, labels, self.T_world_camera.copy(), self.K.copy(), capture_time)
        u0, v0, u1, v1 = self.cast_rect(meshes)
        if u1 <= u0 or v1 <= v0:
            return frame  # nothing to cast
        # The edge test of a pixel needs its 4-neighbours, so cast a 1-pixel margin around
        # the rectangle (where the image allows) and crop it off after the test. This way a
        # pixel inside the rectangle sees exactly what it sees in a full-image render.
        cu0, cv0 = max(u0 - 1, 0), max(v0 - 1, 0)
        cu1, cv1 = min(u1 + 1, cfg.width), min(v1 + 1, cfg.height)
        crop = (slice(v0 - cv0, v1 - cv0), slice(u0 - cu0, u1 - cu0))
        rays = o3d.core.Tensor.from_numpy(np.ascontiguousarray(self._rays[cv0:cv1, cu0:cu1]))

        # The bodies move every frame, so the BVH is built anew each frame. On one core that
        # costs ~0.4 us per triangle (~8 ms for 20k, as much as casting a full frame), so the
        # triangle count of the meshes handed in sets a large part of the frame time.
        scene = o3d.t.geometry.RaycastingScene(nthreads=cfg.raycast_threads)
        # Label lookup indexed by geometry id + 1: INVALID_ID (no hit) is 2**32 - 1, so in
        # uint32 arithmetic it wraps to entry 0, BACKGROUND, with no extra masking pass.
        label_of_id_plus_1 = np.full(len(meshes) + 1, Label.BACKGROUND, np.uint8)
        for mesh in meshes:
            geometry_id = scene.add_triangles(
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)),
            )
            label_of_id_plus_1[geometry_id + 1] = mesh.label
        hits = scene.cast_rays(rays, nthreads=cfg.raycast_threads)
        t_hit = hits["t_hit"].numpy()  # z-depth (see __init__), inf where nothing is hit
        geometry_ids = hits["geometry_ids"].numpy()

        z = t_hit[crop]
        valid = np.isfinite(z)
        z = np.where(valid, z, np.float32(0.0))  # keep inf out of the noise arithmetic
        if noise:
            valid &= ~self._edge_mask(t_hit)[crop]
            valid &= rng.random(z.shape, dtype=np.float32) >= cfg.dropout_prob
            # Real ToF noise is along the ray, so its z part shrinks by cos(ray angle), by up
            # to 24% at the image corners; we neglect that, it is within unit-to-unit spread.
            sigma = np.float32(cfg.noise_std_base_m) + np.float32(cfg.noise_std_quadratic) * z * z
            z = z + sigma * rng.standard_normal(z.shape, dtype=np.float32)
        # Out-of-range readings are invalidated (not clamped), as the sensor does.
        valid &= (z >= cfg.depth_min_m) & (z <= cfg.depth_max_m)

        depth[v0:v1, u0:u1] = np.where(valid, z, np.float32(0.0))
        cast_labels = label_of_id_plus_1[geometry_ids[crop] + np.uint32(1)]
        labels[v0:v1, u0:u1] = np.where(valid, cast_labels, np.uint8(Label.BACKGROUND))
        return frame

    def _edge_mask(self, t_hit: np.ndarray) -> np.ndarray:
        """Pixels whose true depth jumps by more than ``edge_dropout_m`` to a 4-neighbour.

        Both sides of a jump are flagged (the sensor loses the mixed pixels on both). A
        pixel that sees nothing counts as infinitely far, so silhouettes against empty space
        are edges too; it is replaced by a large finite depth so differences stay finite.
        """
        z = np.minimum(t_hit, np.float32(1e4))
        threshold = self.config.edge_dropout_m
        jump_u = np.abs(np.diff(z, axis=1)) > threshold
        jump_v = np.abs(np.diff(z, axis=0)) > threshold
        edge = np.zeros(z.shape, bool)
        edge[:, 1:] |= jump_u
        edge[:, :-1] |= jump_u
        edge[1:, :] |= jump_v
        edge[:-1, :] |= jump_v
        return edge
