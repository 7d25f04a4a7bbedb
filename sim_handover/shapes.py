"""Collision primitives and their triangle meshes.

Every simulated body (object, human hand, table) is a list of primitive ``Part``s. The same
parts build the PyBullet collision shape and the triangle mesh the camera ray-casts and the
grasp sampler reads, so what the robot touches is exactly what the camera sees.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
from scipy.spatial import ConvexHull

from core.transforms import transform_points

PartKind = Literal["box", "cylinder", "sphere", "hull"]
CYLINDER_SEGMENTS = 24


@dataclasses.dataclass(frozen=True)
class Part:
    """One convex piece of a body, in the body frame.

    box: ``size`` = full extents (x, y, z); cylinder: ``size`` = (radius, length) along z;
    sphere: ``size`` = (radius,); hull: ``vertices`` (N, 3), convex hull taken.
    """

    kind: PartKind
    size: tuple[float, ...] = ()
    pose: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    vertices: np.ndarray | None = None

    def mesh(self) -> "TriMesh":
        return _part_mesh(self).transformed(self.pose)


@dataclasses.dataclass
class TriMesh:
    vertices: np.ndarray  # (N, 3) float64
    triangles: np.ndarray  # (M, 3) int64

    def transformed(self, T) -> "TriMesh":
        return TriMesh(transform_points(T, self.vertices), self.triangles)

    @staticmethod
    def merge(meshes: list["TriMesh"]) -> "TriMesh":
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return TriMesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]),
        )

    def triangle_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Area-weighted surface samples and their outward face normals."""
        areas = self.triangle_areas()
        tri = rng.choice(len(self.triangles), size=n, p=areas / areas.sum())
        a, b, c = (self.vertices[self.triangles[tri, i]] for i in range(3))
        u, v = rng.random((2, n, 1))
        flip = (u + v) > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        points = a + u * (b - a) + v * (c - a)
        normals = np.cross(b - a, c - a)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return points, normals

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)


def body_mesh(parts: list[Part]) -> TriMesh:
    return TriMesh.merge([p.mesh() for p in parts])


def _outward(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Orient the faces of a convex mesh so that normals point away from its centroid."""
    centre = vertices.mean(0)
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    inward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centre) < 0
    triangles = triangles.copy()
    triangles[inward] = triangles[inward][:, ::-1]
    return triangles


def _hull_mesh(vertices: np.ndarray) -> TriMesh:
    hull = ConvexHull(vertices)
    return TriMesh(vertices.astype(float), _outward(vertices, hull.simplices.astype(np.int64)))


def _part_mesh(part: Part) -> TriMesh:
    if part.kind == "box":
        h = np.asarray(part.size) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
        return _hull_mesh(corners)
    if part.kind == "cylinder":
        r, length = part.size
        ang = np.linspace(0, 2 * np.pi, CYLINDER_SEGMENTS, endpoint=False)
        ring = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
        vertices = np.concatenate(
            [np.c_[ring, np.full(len(ang), -length / 2)], np.c_[ring, np.full(len(ang), length / 2)]]
        )
        return _hull_mesh(vertices)
    if part.kind == "sphere":
        (r,) = part.size
        golden = np.pi * (3 - np.sqrt(5))
        k = np.arange(80)
        z = 1 - 2 * (k + 0.5) / 80
        rho = np.sqrt(1 - z * z)
        return _hull_mesh(r * np.stack([rho * np.cos(golden * k), rho * np.sin(golden * k), z], 1))
    if part.kind == "hull":
        return _hull_mesh(np.asarray(part.vertices, dtype=float))
    raise ValueError(f"unknown part kind {part.kind!r}")
