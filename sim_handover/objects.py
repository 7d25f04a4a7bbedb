"""Object library: the paper's ten household objects, the random_urdfs training pool, user objects.

An object is a list of convex ``Part``s in its own frame (origin at the bounding-box centre),
a mass and a friction coefficient. Household objects are parametric models with realistic
dimensions and masses; pool and user objects come from URDF or mesh files, each collision mesh
taken as its convex hull (what PyBullet simulates for a dynamic mesh body anyway).
"""

from __future__ import annotations

import dataclasses
import functools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pybullet_data

from core.config import SpecError, load_toml
from core.suite import HOUSEHOLD_OBJECTS
from core.transforms import make_pose, rotation_from_euler_xyz
from sim_handover.shapes import Part, TriMesh, body_mesh
from sim_handover.specs import Fields


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    name: str
    parts: tuple[Part, ...]
    mass_kg: float
    friction: float
    source: str = "library"

    @functools.cached_property
    def mesh(self) -> TriMesh:
        return body_mesh(list(self.parts))

    @property
    def extents(self) -> np.ndarray:
        lo, hi = self.mesh.bounds()
        return hi - lo


def _centred(name: str, parts: list[Part], mass: float, friction: float, source: str) -> ObjectModel:
    """Shift the parts so that the bounding-box centre is the object origin."""
    lo, hi = body_mesh(parts).bounds()
    shift = make_pose(-(lo + hi) / 2)
    moved = tuple(dataclasses.replace(p, pose=shift @ p.pose) for p in parts)
    return ObjectModel(name, moved, mass, friction, source)


def _box(x, y, z, at=(0, 0, 0), rpy=(0, 0, 0)) -> Part:
    return Part("box", (x, y, z), make_pose(at, rotation_from_euler_xyz(*rpy)))


def _cyl(r, length, at=(0, 0, 0), rpy=(0, 0, 0)) -> Part:
    return Part("cylinder", (r, length), make_pose(at, rotation_from_euler_xyz(*rpy)))


def _mug() -> list[Part]:
    """Hollow cylinder (wall segments and a bottom) with a C-shaped handle on +x."""
    r_out, wall, height, bottom = 0.040, 0.005, 0.095, 0.006
    n = 12  # with bottom and handle: 16 parts, PyBullet's most for one compound shape
    seg_len = 2 * r_out * np.tan(np.pi / n) * 1.02
    parts = [_cyl(r_out, bottom, at=(0, 0, bottom / 2))]
    for k in range(n):
        a = 2 * np.pi * k / n
        r_mid = r_out - wall / 2
        parts.append(_box(wall, seg_len, height, at=(r_mid * np.cos(a), r_mid * np.sin(a), height / 2), rpy=(0, 0, a)))
    parts += [
        _box(0.030, 0.012, 0.008, at=(r_out + 0.013, 0, 0.080)),
        _box(0.008, 0.012, 0.060, at=(r_out + 0.026, 0, 0.050)),
        _box(0.030, 0.012, 0.008, at=(r_out + 0.013, 0, 0.020)),
    ]
    return parts


def _scissors() -> list[Part]:
    return [
        _box(0.110, 0.016, 0.006, at=(0.055, 0, 0)),  # closed blades
        _box(0.070, 0.026, 0.008, at=(-0.035, 0.016, 0)),  # handle loops
        _box(0.070, 0.026, 0.008, at=(-0.035, -0.016, 0)),
    ]


def _spoon() -> list[Part]:
    return [
        _box(0.130, 0.012, 0.004, at=(0, 0, 0)),  # handle
        _cyl(0.019, 0.010, at=(0.083, 0, 0.002)),  # bowl, flattened
    ]


# name -> (parts, mass kg, friction). Dimensions of typical household items.
_HOUSEHOLD = {
    "medicine_box": (lambda: [_box(0.105, 0.055, 0.030)], 0.06, 0.8),
    "newspaper": (lambda: [_box(0.290, 0.190, 0.012)], 0.20, 0.9),  # folded twice
    "plate": (lambda: [_cyl(0.105, 0.018)], 0.35, 0.7),
    "mug": (_mug, 0.30, 0.8),
    "remote": (lambda: [_box(0.180, 0.048, 0.022)], 0.12, 0.8),
    "toothpaste": (lambda: [_box(0.170, 0.045, 0.032), _cyl(0.012, 0.020, at=(0.095, 0, 0), rpy=(0, np.pi / 2, 0))], 0.12, 0.8),
    "scissors": (_scissors, 0.08, 0.7),
    "towel": (lambda: [_box(0.240, 0.150, 0.040)], 0.25, 1.0),  # folded
    "pen": (lambda: [_cyl(0.0055, 0.140, rpy=(0, np.pi / 2, 0))], 0.015, 0.8),
    "spoon": (_spoon, 0.035, 0.7),
}
assert tuple(_HOUSEHOLD) == HOUSEHOLD_OBJECTS, "the library defines exactly the suite's objects, in its order"


def household_object(name: str) -> ObjectModel:
    if name not in _HOUSEHOLD:
        raise KeyError(f"unknown object {name!r}; library objects: {', '.join(HOUSEHOLD_OBJECTS)}")
    make_parts, mass, friction = _HOUSEHOLD[name]
    return _centred(name, make_parts(), mass, friction, "library")


# --- meshes and URDFs ------------------------------------------------------------------------

MAX_PARTS = 16  # PyBullet builds at most this many children into one compound shape


def read_mesh_vertices(path: Path) -> np.ndarray:
    """Vertices of an OBJ or STL file (all we need: collision is the convex hull)."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        rows = [line.split()[1:4] for line in path.read_text(errors="replace").splitlines() if line.startswith("v ")]
        vertices = np.array(rows, dtype=float) if rows else np.zeros((0, 3))
    elif suffix == ".stl":
        import open3d as o3d  # only STL needs it; keep the import off the common path

        vertices = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices, dtype=float)
    else:
        raise ValueError(f"unsupported mesh format {suffix!r} (OBJ or STL)")
    return vertices


def _mesh_part(path: Path, scale: np.ndarray, pose: np.ndarray, spec_path: Path, field: str) -> Part:
    if not path.is_file():
        raise SpecError(spec_path, field, "an existing mesh file", str(path))
    try:
        vertices = read_mesh_vertices(path)
    except ValueError as e:
        raise SpecError(spec_path, field, str(e), str(path)) from None
    if len(vertices) < 4 or np.linalg.matrix_rank(vertices - vertices.mean(0)) < 3:
        raise SpecError(spec_path, field, "a mesh with at least 4 non-coplanar vertices", str(path))
    return Part("hull", vertices=vertices * scale, pose=pose)


def _urdf_numbers(path: Path, field: str, element, attribute: str, count: int, default: str | None = None) -> np.ndarray:
    raw = element.get(attribute, default) if element is not None else default
    try:
        values = np.array(raw.split(), dtype=float)
    except (AttributeError, ValueError):
        values = np.zeros(0)
    if len(values) != count:
        raise SpecError(path, f"{field}.{attribute}", f"{count} number{'s' if count > 1 else ''}", raw)
    return values


def parts_from_urdf(path: Path, scale: float = 1.0) -> tuple[list[Part], float | None, float | None]:
    """Collision parts, mass and lateral friction of a single-link URDF: either primitives
    (box, cylinder, sphere) or one mesh, taken as its convex hull."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise SpecError(path, "<file>", f"a readable URDF ({e})") from None
    links = root.findall("link")
    if len(links) != 1:
        raise SpecError(path, "robot.link", "exactly one link (articulated objects are not supported)", len(links))
    link = links[0]
    parts = []
    for i, col in enumerate(link.findall("collision")):
        field = f"link.collision[{i}]"
        origin = col.find("origin")
        xyz = _urdf_numbers(path, field + ".origin", origin, "xyz", 3, "0 0 0")
        rpy = _urdf_numbers(path, field + ".origin", origin, "rpy", 3, "0 0 0")
        # URDF rpy is fixed-axis roll, pitch, yaw: R = Rz(y) Ry(p) Rx(r)
        R = rotation_from_euler_xyz(0, 0, rpy[2]) @ rotation_from_euler_xyz(0, rpy[1], 0) @ rotation_from_euler_xyz(rpy[0], 0, 0)
        pose = make_pose(xyz * scale, R)
        geom = col.find("geometry")
        shape = geom[0] if geom is not None and len(geom) else None
        if shape is None:
            raise SpecError(path, field + ".geometry", "box, cylinder, sphere or mesh")
        where = f"{field}.geometry.{shape.tag}"
        if shape.tag == "box":
            parts.append(Part("box", tuple(_urdf_numbers(path, where, shape, "size", 3) * scale), pose))
        elif shape.tag == "cylinder":
            radius = _urdf_numbers(path, where, shape, "radius", 1)[0]
            length = _urdf_numbers(path, where, shape, "length", 1)[0]
            parts.append(Part("cylinder", (radius * scale, length * scale), pose))
        elif shape.tag == "sphere":
            parts.append(Part("sphere", (_urdf_numbers(path, where, shape, "radius", 1)[0] * scale,), pose))
        elif shape.tag == "mesh":
            mesh_scale = _urdf_numbers(path, where, shape, "scale", 3, "1 1 1") * scale
            mesh_path = (path.parent / shape.get("filename", "").replace("package://", "")).resolve()
            parts.append(_mesh_part(mesh_path, mesh_scale, pose, path, where + ".filename"))
        else:
            raise SpecError(path, field + ".geometry", "box, cylinder, sphere or mesh", shape.tag)
    if not parts:
        raise SpecError(path, "link.collision", "at least one collision element")
    if len(parts) > 1 and any(p.kind == "hull" for p in parts):
        raise SpecError(path, "link.collision", "either one mesh or only primitives (box, cylinder, sphere)",
                        f"{len(parts)} elements including a mesh")
    if len(parts) > MAX_PARTS:
        raise SpecError(path, "link.collision", f"at most {MAX_PARTS} collision elements", len(parts))
    mass_el = link.find("inertial/mass")
    friction_el = link.find("contact/lateral_friction")
    mass = float(mass_el.get("value")) if mass_el is not None else None
    friction = float(friction_el.get("value")) if friction_el is not None else None
    return parts, mass, friction


# --- random_urdfs training pool -------------------------------------------------------------

RANDOM_URDFS_DIR = Path(pybullet_data.getDataPath()) / "random_urdfs"
POOL_SIZE = 1000
POOL_TEST_EVERY = 5  # every fifth pool object is held out: a fixed 80/20 train/test split
POOL_MASS_KG = 0.15
POOL_FRICTION = 0.8
MAX_GRASPABLE_WIDTH_M = 0.07


def pool_split(split: str) -> list[str]:
    """Names ``pool_NNN`` of the train or test split of the random_urdfs pool."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    held_out = split == "test"
    return [f"pool_{i:03d}" for i in range(POOL_SIZE) if (i % POOL_TEST_EVERY == 0) == held_out]


def pool_object(name: str) -> ObjectModel:
    """A random_urdfs blob, scaled so its smallest extent fits in the gripper."""
    index = int(name.removeprefix("pool_"))
    path = RANDOM_URDFS_DIR / f"{index:03d}" / f"{index:03d}.urdf"
    parts, _, _ = parts_from_urdf(path)
    extents = np.ptp(body_mesh(parts).vertices, axis=0)
    scale = min(1.0, MAX_GRASPABLE_WIDTH_M / extents.min())
    if scale < 1.0:
        parts, _, _ = parts_from_urdf(path, scale)
    return _centred(name, parts, POOL_MASS_KG, POOL_FRICTION, f"random_urdfs/{index:03d}")


# --- user objects from TOML -----------------------------------------------------------------

OBJECT_SPEC_FIELDS = {"name", "mesh", "urdf", "scale", "mass_kg", "friction"}


def load_object_spec(path: Path | str) -> ObjectModel:
    """A user object from TOML::

        name = "my_bottle"
        mesh = "bottle.obj"        # OBJ or STL, relative to this file; or urdf = "bottle.urdf"
        scale = 0.001              # file units -> metres (number or [x, y, z])
        mass_kg = 0.3
        friction = 0.8
    """
    path = Path(path)
    f = Fields(path, load_toml(path))
    f.reject_unknown(OBJECT_SPEC_FIELDS)
    name = f.string("name")
    has_mesh, has_urdf = "mesh" in f.table, "urdf" in f.table
    if has_mesh == has_urdf:
        raise SpecError(path, "mesh", "exactly one of 'mesh' or 'urdf'")
    raw_scale = f.table.get("scale", 1.0)
    if isinstance(raw_scale, list):
        scale = np.array(f.vector("scale", 3))
    else:
        scale = np.full(3, f.number("scale", 1.0, minimum=0.0))
    if np.any(scale <= 0):
        raise SpecError(path, "scale", "positive numbers", raw_scale)
    mass = f.number("mass_kg", minimum=0.0)
    friction = f.number("friction", minimum=0.0)
    if has_mesh:
        parts = [_mesh_part((path.parent / f.string("mesh")).resolve(), scale, np.eye(4), path, "mesh")]
    else:
        if not np.allclose(scale, scale[0]):
            raise SpecError(path, "scale", "a single number for a URDF", raw_scale)
        urdf = (path.parent / f.string("urdf")).resolve()
        if not urdf.is_file():
            raise SpecError(path, "urdf", "an existing URDF file", str(urdf))
        parts, _, _ = parts_from_urdf(urdf, float(scale[0]))
    model = _centred(name, parts, mass, friction, str(path))
    if model.extents.max() > 0.6 or model.extents.min() < 0.002:
        raise SpecError(path, "scale", "an object between 2 mm and 0.6 m across after scaling",
                        [round(float(e), 4) for e in model.extents])
    return model


def resolve_object(name: str) -> ObjectModel:
    """Library name, ``pool_NNN``, ``proc-<family>-<seed>``, or a path to a TOML object spec."""
    if name in _HOUSEHOLD:
        return household_object(name)
    if name.startswith("pool_"):
        return pool_object(name)
    if name.startswith("proc-"):
        from sim_handover.procedural import procedural_object  # it builds on this module: import it late

        return procedural_object(name)
    if name.endswith(".toml"):
        return load_object_spec(name)
    raise KeyError(f"unknown object {name!r}; library objects: {', '.join(HOUSEHOLD_OBJECTS)}, "
                   "pool_NNN (random_urdfs), proc-<family>-<seed> (procedural), or a .toml object spec")
