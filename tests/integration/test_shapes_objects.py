"""The object library, the random_urdfs pool split, mesh helpers and user object specs."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest

from core.config import SpecError
from core.suite import HOUSEHOLD_OBJECTS
from core.transforms import make_pose
from sim_handover.objects import POOL_SIZE, household_object, load_object_spec, pool_object, pool_split, resolve_object
from sim_handover.shapes import Part, TriMesh, body_mesh

# --- library objects -------------------------------------------------------------------------


def test_library_has_the_ten_household_objects():
    assert len(HOUSEHOLD_OBJECTS) == 10
    assert len(set(HOUSEHOLD_OBJECTS)) == 10


@pytest.mark.parametrize("name", HOUSEHOLD_OBJECTS)
def test_household_object_builds_with_realistic_size_and_mass(name):
    obj = household_object(name)
    assert obj.name == name
    assert obj.source == "library"
    assert len(obj.parts) >= 1
    ext = obj.extents
    assert ext.shape == (3,)
    assert np.all(ext >= 0.005) and np.all(ext <= 0.35), ext
    assert 0.010 <= obj.mass_kg <= 1.0
    assert obj.friction > 0
    lo, hi = obj.mesh.bounds()
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)  # bbox centred at the origin
    np.testing.assert_allclose(hi - lo, ext)
    # a sane triangle mesh: indices in range, no degenerate surface
    m = obj.mesh
    assert m.triangles.min() >= 0 and m.triangles.max() < len(m.vertices)
    assert m.triangle_areas().sum() > 0


@pytest.mark.parametrize("name", HOUSEHOLD_OBJECTS)
def test_household_surface_samples_lie_within_bounds(name):
    obj = household_object(name)
    lo, hi = obj.mesh.bounds()
    pts, normals = obj.mesh.sample_surface(500, np.random.default_rng(0))
    assert pts.shape == (500, 3) and normals.shape == (500, 3)
    assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_unknown_household_object():
    with pytest.raises(KeyError, match="unknown object"):
        household_object("banana")
    with pytest.raises(KeyError, match="unknown object"):
        resolve_object("banana")


def test_resolve_object_library_and_pool():
    assert resolve_object("pen").name == "pen"
    assert resolve_object("pool_005").source == "random_urdfs/005"


# --- shapes ----------------------------------------------------------------------------------


def test_box_surface_samples_lie_on_faces_with_outward_normals():
    size = np.array([0.1, 0.06, 0.02])
    mesh = Part("box", tuple(size)).mesh()
    lo, hi = mesh.bounds()
    np.testing.assert_allclose(hi - lo, size)
    np.testing.assert_allclose(mesh.triangle_areas().sum(), 2 * (size[0] * size[1] + size[1] * size[2] + size[0] * size[2]))
    pts, normals = mesh.sample_surface(400, np.random.default_rng(1))
    on_face = np.isclose(np.abs(pts), size / 2, atol=1e-9)
    assert np.all(on_face.any(axis=1))  # every sample lies on one of the box faces
    # outward normals: axis-aligned, pointing the way of the face the sample is on
    assert np.all(np.einsum("ij,ij->i", normals, pts) > 0)
    np.testing.assert_allclose(np.abs(normals).max(axis=1), 1.0, atol=1e-9)


@pytest.mark.parametrize("part", [
    Part("cylinder", (0.02, 0.1)),
    Part("sphere", (0.03,)),
    Part("hull", vertices=np.random.default_rng(0).normal(size=(30, 3)) * 0.05),
    Part("box", (0.05, 0.02, 0.03), make_pose((0.1, -0.2, 0.3))),
])
def test_part_meshes_have_outward_faces(part):
    mesh = part.mesh()
    centre = mesh.vertices.mean(0)
    a, b, c = (mesh.vertices[mesh.triangles[:, i]] for i in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - centre)
    assert np.all(outward > 0)
    pts, _ = mesh.sample_surface(200, np.random.default_rng(2))
    lo, hi = mesh.bounds()
    assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)


def test_cylinder_mesh_dimensions():
    lo, hi = Part("cylinder", (0.02, 0.1)).mesh().bounds()
    np.testing.assert_allclose(hi - lo, [0.04, 0.04, 0.1], atol=1e-9)


def test_body_mesh_merges_parts():
    parts = [Part("box", (0.1, 0.1, 0.1)), Part("box", (0.1, 0.1, 0.1), make_pose((0.3, 0, 0)))]
    m = body_mesh(parts)
    assert len(m.vertices) == 16 and len(m.triangles) == 24
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo, [-0.05, -0.05, -0.05])
    np.testing.assert_allclose(hi, [0.35, 0.05, 0.05])
    moved = TriMesh.transformed(m, make_pose((1, 0, 0)))
    np.testing.assert_allclose(moved.bounds()[0], [0.95, -0.05, -0.05])


def test_unknown_part_kind():
    with pytest.raises(ValueError, match="unknown part kind"):
        Part("torus", (1.0,)).mesh()


# --- random_urdfs pool -----------------------------------------------------------------------


def test_pool_split_disjoint_and_complete():
    train, test = pool_split("train"), pool_split("test")
    assert not set(train) & set(test)
    assert len(set(train) | set(test)) == POOL_SIZE == 1000
    assert len(test) == 200 and len(train) == 800
    assert len(set(train)) == len(train) and len(set(test)) == len(test)
    assert all(n.startswith("pool_") and len(n) == 8 for n in train + test)
    # deterministic
    assert pool_split("test") == test


def test_pool_split_rejects_unknown_split():
    with pytest.raises(ValueError):
        pool_split("val")


def test_pool_object_loads_and_fits_the_gripper():
    obj = pool_object("pool_005")
    assert obj.name == "pool_005"
    assert obj.extents.min() <= 0.07 + 1e-9
    assert obj.extents.max() > 0
    lo, hi = obj.mesh.bounds()
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
    assert obj.mass_kg > 0


# --- user object specs -----------------------------------------------------------------------

BOX_OBJ = """\
# a 60 x 40 x 20 mm box, in millimetres
v -30 -20 -10
v 30 -20 -10
v 30 20 -10
v -30 20 -10
v -30 -20 10
v 30 -20 10
v 30 20 10
v -30 20 10
f 1 2 3 4
f 5 6 7 8
f 1 2 6 5
f 2 3 7 6
f 3 4 8 7
f 4 1 5 8
"""

BOX_URDF = """\
<?xml version="1.0"?>
<robot name="block">
  <link name="block">
    <inertial><mass value="0.5"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <collision>
      <origin xyz="0.01 0 0" rpy="0 0 0"/>
      <geometry><box size="0.08 0.05 0.03"/></geometry>
    </collision>
  </link>
</robot>
"""


def write(path, text):
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def box_obj(tmp_path):
    return write(tmp_path / "box.obj", BOX_OBJ)


def test_load_mesh_object_spec(tmp_path, box_obj):
    spec = write(tmp_path / "mybox.toml", """\
        name = "my_box"
        mesh = "box.obj"
        scale = 0.001
        mass_kg = 0.2
        friction = 0.7
    """)
    obj = load_object_spec(spec)
    assert obj.name == "my_box"
    assert obj.mass_kg == 0.2 and obj.friction == 0.7
    np.testing.assert_allclose(obj.extents, [0.06, 0.04, 0.02], atol=1e-9)
    lo, hi = obj.mesh.bounds()
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)
    assert resolve_object(str(spec)).name == "my_box"


def test_load_mesh_object_spec_per_axis_scale(tmp_path, box_obj):
    spec = write(tmp_path / "s.toml", """\
        name = "stretched"
        mesh = "box.obj"
        scale = [0.002, 0.001, 0.001]
        mass_kg = 0.2
        friction = 0.7
    """)
    np.testing.assert_allclose(load_object_spec(spec).extents, [0.12, 0.04, 0.02], atol=1e-9)


def test_load_urdf_object_spec(tmp_path):
    write(tmp_path / "block.urdf", BOX_URDF)
    spec = write(tmp_path / "block.toml", """\
        name = "block"
        urdf = "block.urdf"
        mass_kg = 0.3
        friction = 0.9
    """)
    obj = load_object_spec(spec)
    assert obj.name == "block"
    assert obj.mass_kg == 0.3  # the spec's mass, not the URDF's
    np.testing.assert_allclose(obj.extents, [0.08, 0.05, 0.03], atol=1e-9)
    lo, hi = obj.mesh.bounds()
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-9)


GOOD_FIELDS = {
    "name": '"x"',
    "mesh": '"box.obj"',
    "scale": "0.001",
    "mass_kg": "0.2",
    "friction": "0.8",
}


def spec_text(**changes) -> str:
    fields = dict(GOOD_FIELDS)
    for k, v in changes.items():
        if v is None:
            fields.pop(k, None)
        else:
            fields[k] = v
    return "".join(f"{k} = {v}\n" for k, v in fields.items())


MALFORMED = {
    "missing_mass": (spec_text(mass_kg=None), "mass_kg", "missing"),
    "mass_not_number": (spec_text(mass_kg='"heavy"'), "mass_kg", "a number"),
    "mesh_and_urdf": (spec_text(urdf='"block.urdf"'), "mesh", "exactly one"),
    "neither_mesh_nor_urdf": (spec_text(mesh=None), "mesh", "exactly one"),
    "mesh_file_missing": (spec_text(mesh='"nope.obj"'), "mesh", "existing mesh file"),
    "unknown_field": (spec_text(colour='"red"'), "colour", "known field"),
    "scale_negative": (spec_text(scale="-0.001"), "scale", "> 0"),
    "scale_vector_negative": (spec_text(scale="[0.001, -0.001, 0.001]"), "scale", "positive"),
    "scale_too_big": (spec_text(scale="1.0"), "scale", "between"),
    "mass_negative": (spec_text(mass_kg="-1"), "mass_kg", "> 0"),
    "name_not_string": (spec_text(name="3"), "name", "a string"),
    "invalid_toml": ('name = "x"\nmass_kg = = 0.2\n', "<file>", "valid TOML"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_object_spec_names_file_field_and_expectation(tmp_path, box_obj, case):
    text, field, expectation = MALFORMED[case]
    spec = tmp_path / f"bad_{case}.toml"
    spec.write_text(text)
    with pytest.raises(SpecError) as info:
        load_object_spec(spec)
    msg = str(info.value)
    assert spec.name in msg, msg
    assert f"'{field}'" in msg, msg
    assert "expected" in msg, msg
    assert expectation in msg, msg
    assert info.value.field == field
    assert info.value.path == str(spec)


def test_missing_spec_file(tmp_path):
    with pytest.raises(SpecError, match="existing TOML file") as info:
        load_object_spec(tmp_path / "absent.toml")
    assert "absent.toml" in str(info.value)


def test_mesh_with_too_few_vertices(tmp_path):
    write(tmp_path / "flat.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\n")
    spec = write(tmp_path / "flat.toml", spec_text(mesh='"flat.obj"', scale="0.05"))
    with pytest.raises(SpecError, match="non-coplanar") as info:
        load_object_spec(spec)
    assert "flat.toml" in str(info.value) and "'mesh'" in str(info.value)


def test_unsupported_mesh_format(tmp_path):
    write(tmp_path / "box.ply", BOX_OBJ)
    spec = write(tmp_path / "ply.toml", spec_text(mesh='"box.ply"'))
    with pytest.raises(SpecError, match="unsupported mesh format") as info:
        load_object_spec(spec)
    assert "'mesh'" in str(info.value)


def test_urdf_spec_missing_urdf_file(tmp_path):
    spec = write(tmp_path / "u.toml", spec_text(mesh=None, urdf='"missing.urdf"', scale=None))
    with pytest.raises(SpecError, match="existing URDF file") as info:
        load_object_spec(spec)
    assert "u.toml" in str(info.value) and "'urdf'" in str(info.value)


def test_urdf_with_unsupported_geometry(tmp_path):
    write(tmp_path / "cap.urdf", BOX_URDF.replace('<box size="0.08 0.05 0.03"/>', '<capsule radius="0.01" length="0.05"/>'))
    spec = write(tmp_path / "cap.toml", spec_text(mesh=None, urdf='"cap.urdf"', scale=None))
    with pytest.raises(SpecError) as info:
        load_object_spec(spec)
    msg = str(info.value)
    assert "cap.urdf" in msg and "geometry" in msg and "expected" in msg


# --- malformed inputs -------------------------------------------------------------------


def test_non_utf8_spec_is_a_spec_error(tmp_path, box_obj):
    spec = tmp_path / "latin1.toml"
    spec.write_bytes(spec_text().encode() + "# caf\xe9\n".encode("latin-1"))
    with pytest.raises(SpecError) as info:
        load_object_spec(spec)
    assert "latin1.toml" in str(info.value) and "expected" in str(info.value)


def test_urdf_box_without_size_is_a_spec_error(tmp_path):
    write(tmp_path / "nosize.urdf", BOX_URDF.replace('<box size="0.08 0.05 0.03"/>', "<box/>"))
    spec = write(tmp_path / "nosize.toml", spec_text(mesh=None, urdf='"nosize.urdf"', scale=None))
    with pytest.raises(SpecError) as info:
        load_object_spec(spec)
    assert "nosize.urdf" in str(info.value) and "geometry" in str(info.value)


def test_urdf_origin_with_two_numbers_is_a_spec_error(tmp_path):
    write(tmp_path / "origin.urdf", BOX_URDF.replace('xyz="0.01 0 0"', 'xyz="0.01 0"'))
    spec = write(tmp_path / "origin.toml", spec_text(mesh=None, urdf='"origin.urdf"', scale=None))
    try:
        load_object_spec(spec)
    except SpecError as e:
        assert "origin.urdf" in str(e)
        return
    pytest.fail("accepted an origin with two numbers")


def test_accepted_urdf_object_can_be_simulated(tmp_path, box_obj):
    from sim_handover.trial.runner import TrialConfig, TrialKey, build_world

    write(tmp_path / "two.urdf", """\
        <robot name="two"><link name="two">
          <collision><geometry><mesh filename="box.obj" scale="0.002 0.001 0.001"/></geometry></collision>
          <collision><origin xyz="0.07 0 0"/><geometry><box size="0.04 0.03 0.02"/></geometry></collision>
        </link></robot>
    """)
    spec = write(tmp_path / "two.toml", spec_text(mesh=None, urdf='"two.urdf"', scale=None))
    try:
        model = load_object_spec(spec)
    except SpecError as e:  # rejecting it up front, with the file and field, is fine too
        assert "two" in str(e)
        return
    world, _ = build_world(TrialKey(str(spec), "middle", 0, 0), TrialConfig(), model=model)
    world.close()
