"""Tests of vhr_jax.sim.world: MJCF -> MJX world -> cloth colliders, units, errors, randomising."""

import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh
from mujoco import mjx

from vhr_jax.sim.colliders import Colliders, GeomType
from vhr_jax.sim.world import (
    DUMMY_MATERIAL_NAME,
    UnitsError,
    UnsupportedCollisionPairError,
    UnsupportedGeomError,
    World,
    WorldError,
    compile_mjcf,
    geom_poses,
    load_world,
    make_colliders,
    randomize,
)

MM_PER_M = 1000.0
#: Torus radii of the test mesh [m]: tube-centre circle and tube.
TORUS_MAJOR_M = 0.1
TORUS_MINOR_M = 0.04
#: 2 * 16 * 8 = 256 faces: small enough to keep MJX's mesh preprocessing and the grid fast.
TORUS_SECTIONS = (16, 8)
#: Grid nodes per axis in these tests (the default, 32, is 8x the host work).
GRID_RESOLUTION = 16
#: float32 MJX against float64 MuJoCo on a scene about 1 m across [m].
POSE_ATOL = 2e-5
#: Worlds compiled from metres and from millimetres agree to float32 rounding [m].
ROUND_TRIP_ATOL = 1e-5
MESH_FILE = "torus.stl"

# The colliding geoms of scene_xml(), in model order, and their types.
EXPECTED_COLLIDERS = {
    "floor": GeomType.PLANE,
    "ring2": GeomType.MESH,
    "top": GeomType.BOX,
    "ball": GeomType.SPHERE,
    "rod": GeomType.CAPSULE,
    "can": GeomType.CYLINDER,
    "egg": GeomType.ELLIPSOID,
    "ring": GeomType.MESH,
}


def torus_assets(scale: float = 1.0) -> dict[str, bytes]:
    """A watertight, non-convex torus (axis z) as a binary STL, lengths multiplied by ``scale``."""
    torus = trimesh.creation.torus(
        major_radius=TORUS_MAJOR_M * scale,
        minor_radius=TORUS_MINOR_M * scale,
        major_sections=TORUS_SECTIONS[0],
        minor_sections=TORUS_SECTIONS[1],
    )
    return {MESH_FILE: torus.export(file_type="stl")}


def scene_xml(scale: float = 1.0, *, joint: bool = False, split_contypes: bool = True) -> str:
    """Nested, rotated bodies with every supported geom type, lengths multiplied by ``scale``.

    Lengths set through a default class, a <frame> and ``fromto`` exercise the mm conversion.
    ``joint`` puts a hinge on "arm" (so the model has a DoF); ``split_contypes`` gives the
    cylinder and the ellipsoid their own contype/conaffinity bit so MJX never pairs them with the
    box (ellipsoid-box and cylinder-box have no MJX collision function).
    """

    def length(*values: float) -> str:
        return " ".join(f"{v * scale:.12g}" for v in values)

    own_bit = 'contype="2" conaffinity="2"' if split_contypes else ""
    hinge = '<joint name="hinge" type="hinge" axis="0 1 0"/>' if joint else ""
    return f"""
<mujoco model="cloth_world">
  <default>
    <default class="visual"><geom contype="0" conaffinity="0" size="{length(0.01)}"/></default>
  </default>
  <asset><mesh name="torus" file="{MESH_FILE}"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="{length(2, 2, 0.1)}" friction="0.8 0.005 0.0001"/>
    <geom name="deco" class="visual" type="sphere" pos="{length(0, 0, 1)}"/>
    <frame pos="{length(0.7, 0, 0.1)}" euler="0 0 20">
      <geom name="ring2" type="mesh" mesh="torus" pos="{length(0.1, 0, 0.2)}" euler="0 90 0"/>
    </frame>
    <body name="table" pos="{length(0.1, -0.2, 0.4)}" euler="0 0 30">
      <geom name="top" type="box" size="{length(0.3, 0.2, 0.02)}" friction="0.6 0.005 0.0001"/>
      <body name="arm" pos="{length(0.2, 0.1, 0.1)}" quat="0.9 0.1 0.2 0.3">
        {hinge}
        <geom name="ball" type="sphere" size="{length(0.05)}" pos="{length(0.01, 0, 0.02)}"/>
        <geom name="rod" type="capsule" size="{length(0.02)}"
              fromto="{length(-0.05, 0, 0, 0.05, 0.02, 0.08)}"/>
        <body name="tip" pos="{length(0, 0, 0.2)}" euler="15 -25 40">
          <geom name="can" type="cylinder" size="{length(0.04, 0.06)}" pos="{length(0.03, 0, 0)}"
                {own_bit}/>
          <geom name="egg" type="ellipsoid" size="{length(0.03, 0.04, 0.05)}"
                pos="{length(-0.03, 0.01, 0)}" euler="0 45 0" {own_bit}/>
          <geom name="ring" type="mesh" mesh="torus" pos="{length(0, 0.05, 0.02)}" euler="30 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""


#: One jitted make_colliders for all tests: worlds of one MJCF share its compiled code.
colliders_of = jax.jit(make_colliders)


def mj_forward_poses(mjm: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    data = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, data)
    return data.geom_xpos.copy(), data.geom_xmat.reshape(-1, 3, 3).copy()


def load_scene(scale: float = 1.0, **kwargs) -> World:
    units = kwargs.pop("units", "m")
    return load_world(
        scene_xml(scale, **kwargs),
        units=units,
        mesh_grid_resolution=GRID_RESOLUTION,
        assets=torus_assets(scale),
    )


@pytest.fixture(scope="module")
def static_world() -> World:
    return load_scene()


@pytest.fixture(scope="module")
def joint_world() -> World:
    return load_scene(joint=True)


def test_colliders_are_the_non_visual_geoms(static_world):
    world = static_world
    assert isinstance(world.model, mjx.Model)
    assert world.geom_names == tuple(EXPECTED_COLLIDERS)
    np.testing.assert_array_equal(world.geom_type, [int(t) for t in EXPECTED_COLLIDERS.values()])
    # Both mesh geoms use the one torus, so they share one grid in their (common) mesh frame.
    np.testing.assert_array_equal(
        world.mesh_id, [0 if t == GeomType.MESH else -1 for t in EXPECTED_COLLIDERS.values()]
    )
    assert world.meshes.values.shape == (1,) + (GRID_RESOLUTION,) * 3
    mjm = compile_mjcf(scene_xml(), assets=torus_assets())
    deco = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_GEOM, "deco")
    assert deco not in world.geom_ids


def test_compile_mjcf_matches_from_xml_string():
    # MjSpec (used for the units conversion and the dummy material) compiles what MjModel does.
    spec_model = compile_mjcf(scene_xml(joint=True), assets=torus_assets())
    plain = mujoco.MjModel.from_xml_string(scene_xml(joint=True), torus_assets())
    for field in ("body_pos", "body_quat", "geom_pos", "geom_quat", "geom_size", "mesh_vert"):
        np.testing.assert_array_equal(getattr(spec_model, field), getattr(plain, field))
    assert (plain.nmat, spec_model.nmat) == (0, 1)


@pytest.mark.parametrize("joint", [False, True], ids=["zero_dof", "hinge"])
def test_geom_poses_match_mj_forward(joint, static_world, joint_world):
    world = joint_world if joint else static_world
    assert (world.model.nv > 0) == joint
    mjm = compile_mjcf(scene_xml(joint=joint), assets=torus_assets())
    want_pos, want_rot = mj_forward_poses(mjm)
    pos, rot = jax.jit(geom_poses)(world.model)
    np.testing.assert_allclose(pos, want_pos, atol=POSE_ATOL)
    np.testing.assert_allclose(rot, want_rot, atol=POSE_ATOL)


def test_make_colliders_selects_colliding_geoms(static_world):
    world = static_world
    mjm = compile_mjcf(scene_xml(), assets=torus_assets())
    want_pos, want_rot = mj_forward_poses(mjm)
    colliders = colliders_of(world)
    ids = world.geom_ids
    assert isinstance(colliders, Colliders) and colliders.geom_count == len(EXPECTED_COLLIDERS)
    np.testing.assert_array_equal(colliders.geom_type, world.geom_type)
    np.testing.assert_array_equal(colliders.mesh_id, world.mesh_id)
    np.testing.assert_allclose(colliders.pos, want_pos[ids], atol=POSE_ATOL)
    np.testing.assert_allclose(colliders.rot, want_rot[ids], atol=POSE_ATOL)
    np.testing.assert_allclose(colliders.size, mjm.geom_size[ids], rtol=1e-6)
    np.testing.assert_allclose(colliders.friction, mjm.geom_friction[ids, 0], rtol=1e-6)
    np.testing.assert_array_equal(colliders.meshes.values, world.meshes.values)


def test_equal_worlds_share_the_jit_cache(static_world):
    # The static parts are tuples, so a second load of the same MJCF hashes and compares equal.
    again = load_scene()
    traces = []

    def positions(world):
        traces.append(world)  # runs once per trace, not per call
        return make_colliders(world).pos

    fn = jax.jit(positions)
    np.testing.assert_allclose(fn(static_world), fn(again))
    assert len(traces) == 1


def test_mesh_grid_is_in_the_geom_frame(static_world):
    """The grid, read through the geom's pose, puts the torus where the MJCF put it.

    MuJoCo recentres and reorients the mesh (here: to its principal axes); a grid built from the
    file's vertices would be off by that transform.
    """
    world = static_world
    mjm = compile_mjcf(scene_xml(), assets=torus_assets())
    data = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, data)
    tip = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, "tip")
    # "ring" sits at pos (0, 0.05, 0.02) of "tip", its file frame turned 30 deg about x.
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.deg2rad([30.0, 0.0, 0.0]), "xyz")
    file_to_tip = np.zeros(9)
    mujoco.mju_quat2Mat(file_to_tip, quat)
    file_to_world = data.xmat[tip].reshape(3, 3) @ file_to_tip.reshape(3, 3)
    centre = data.xpos[tip] + data.xmat[tip].reshape(3, 3) @ np.array([0.0, 0.05, 0.02])
    tube = centre + file_to_world @ np.array([TORUS_MAJOR_M, 0.0, 0.0])

    colliders = colliders_of(world)
    k = world.geom_names.index("ring")
    grids = world.meshes
    m = int(world.mesh_id[k])
    origin, spacing = np.asarray(grids.origin[m]), float(grids.spacing[m])
    values = np.asarray(grids.values[m])

    def grid_phi(world_point):
        local = np.asarray(colliders.rot[k]).T @ (world_point - np.asarray(colliders.pos[k]))
        return trilinear(values, (local - origin) / spacing)

    # Tessellation and trilinear reads are exact only to about one node spacing.
    assert abs(grid_phi(tube) + TORUS_MINOR_M) < spacing
    assert abs(grid_phi(centre) - (TORUS_MAJOR_M - TORUS_MINOR_M)) < spacing


def trilinear(values: np.ndarray, index: np.ndarray) -> float:
    """Trilinear read of (R, R, R) node values at a fractional node index (3,)."""
    base = np.floor(index).astype(int)
    frac = index - base
    total = 0.0
    for corner in np.ndindex(2, 2, 2):
        weight = np.prod(np.where(corner, frac, 1.0 - frac))
        total += weight * values[tuple(base + corner)]
    return float(total)


MATERIAL_LESS_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="b" pos="0 0 1"><geom name="ball" type="sphere" size="0.1"/></body>
  </worldbody>
</mujoco>"""


def test_dummy_material_lets_mjx_ray_work():
    # Regression: mjx.ray gathers mat_rgba[geom_matid] and fails on a model with no material.
    world = load_world(MATERIAL_LESS_XML)
    assert world.model.nmat == 1
    pos, rot = geom_poses(world.model)
    data = mjx.make_data(world.model).replace(geom_xpos=pos, geom_xmat=rot)
    down = jnp.array([0.0, 0.0, -1.0])
    ray = jax.jit(mjx.ray)
    dist, hit = ray(world.model, data, jnp.array([0.0, 0.0, 2.0]), down)
    assert int(hit) == 1 and float(dist) == pytest.approx(0.9, abs=1e-5)
    dist, hit = ray(world.model, data, jnp.array([0.5, 0.5, 2.0]), down)
    assert int(hit) == 0 and float(dist) == pytest.approx(2.0, abs=1e-5)


def test_own_material_means_no_dummy():
    xml = MATERIAL_LESS_XML.replace(
        "<worldbody>", '<asset><material name="red" rgba="1 0 0 1"/></asset><worldbody>'
    )
    mjm = compile_mjcf(xml)
    assert mjm.nmat == 1 and mjm.material(0).name == "red"
    assert compile_mjcf(MATERIAL_LESS_XML).material(0).name == DUMMY_MATERIAL_NAME


HFIELD_XML = """
<mujoco>
  <asset><hfield name="h" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset>
  <worldbody>
    <geom name="terrain" type="hfield" hfield="h" {bits}/>
    <body pos="0 0 1"><geom name="ball" type="sphere" size="0.1"/></body>
  </worldbody>
</mujoco>"""


def test_unsupported_geom_type_is_named():
    with pytest.raises(UnsupportedGeomError, match=r"'terrain' \(#0, hfield\).*supported"):
        load_world(HFIELD_XML.format(bits=""))
    # A visual-only hfield is no cloth collider, so it is allowed.
    world = load_world(HFIELD_XML.format(bits='contype="0" conaffinity="0"'))
    assert world.geom_names == ("ball",)


PAIR_XML = """
<mujoco>
  <worldbody>
    <geom name="table" type="box" size="0.3 0.3 0.02"/>
    <body pos="0 0 0.5">
      <joint type="hinge"/>
      <geom name="can" type="cylinder" size="0.05 0.1" {bits}/>
    </body>
  </worldbody>
</mujoco>"""


def test_put_model_error_names_the_geoms():
    # MJX has no cylinder-box collision; its own message names only the two types.
    with pytest.raises(UnsupportedCollisionPairError) as caught:
        load_world(PAIR_XML.format(bits=""))
    message = str(caught.value)
    assert isinstance(caught.value, NotImplementedError)
    assert "geom 'table' (#0, box) with geom 'can' (#1, cylinder)" in message
    assert "contype/conaffinity" in message
    # Bits that do not match keep the pair out of MJX, while both stay cloth colliders.
    world = load_world(PAIR_XML.format(bits='contype="2" conaffinity="2"'))
    assert world.geom_names == ("table", "can")
    # In the full scene the cylinder and ellipsoid clash with the box and the static mesh.
    with pytest.raises(UnsupportedCollisionPairError, match="'can'|'egg'"):
        load_scene(joint=True, split_contypes=False)


def test_millimetre_scene_is_caught():
    with pytest.raises(UnitsError, match=r'looks like millimetres.*units="mm"') as caught:
        load_scene(MM_PER_M)
    assert re.search(r"geom '\w+' \(#\d+, \w+\) has size .* 5 m limit", str(caught.value))


SPREAD_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="50 50 0.1"/>
    <geom name="a" type="sphere" size="0.1"/>
    <geom name="b" type="sphere" size="0.1" pos="{x} 0 0"/>
  </worldbody>
</mujoco>"""


def test_scene_extent_is_checked_without_planes():
    # A 100 m floor alone is fine (planes are infinite); 20 m between two balls is not.
    assert len(load_world(SPREAD_XML.format(x=1)).geom_ids) == 3
    with pytest.raises(UnitsError, match="looks like millimetres"):
        load_world(SPREAD_XML.format(x=20))


def test_units_must_be_known():
    with pytest.raises(WorldError, match="units"):
        load_world(MATERIAL_LESS_XML, units="cm")


def test_millimetre_input_equals_metre_input(static_world):
    in_mm = load_scene(MM_PER_M, units="mm")
    for field in ("body_pos", "body_quat", "geom_pos", "geom_quat", "geom_size", "geom_rbound"):
        np.testing.assert_allclose(
            getattr(in_mm.model, field), getattr(static_world.model, field), atol=ROUND_TRIP_ATOL
        )
    assert in_mm.geom_ids == static_world.geom_ids
    assert in_mm.geom_type == static_world.geom_type
    got, want = colliders_of(in_mm), colliders_of(static_world)
    for field in ("pos", "rot", "size", "friction"):
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), atol=ROUND_TRIP_ATOL)
    for field in ("origin", "spacing", "values"):
        np.testing.assert_allclose(
            getattr(in_mm.meshes, field), getattr(static_world.meshes, field), atol=ROUND_TRIP_ATOL
        )


#: Randomisation ranges of the vmap test: size factor [-] and body shift [m].
SIZE_FACTOR_RANGE = (0.5, 1.5)
BODY_SHIFT_M = 0.05
BATCH = 16


def test_randomize_vmap_equals_loop(joint_world):
    world = joint_world
    model = world.model

    def sample(key):
        size_key, shift_key = jax.random.split(key)
        factor = jax.random.uniform(
            size_key, (model.ngeom, 1), minval=SIZE_FACTOR_RANGE[0], maxval=SIZE_FACTOR_RANGE[1]
        )
        shift = jax.random.uniform(
            shift_key, (model.nbody, 3), minval=-BODY_SHIFT_M, maxval=BODY_SHIFT_M
        )
        return randomize(world, geom_size=model.geom_size * factor, body_pos=model.body_pos + shift)

    keys = jax.random.split(jax.random.key(0), BATCH)
    batched = jax.jit(jax.vmap(lambda k: make_colliders(sample(k))))(keys)
    looped = [colliders_of(sample(k)) for k in keys]
    for field in ("pos", "rot", "size", "friction"):
        want = np.stack([getattr(c, field) for c in looped])
        np.testing.assert_allclose(getattr(batched, field), want, atol=1e-6)
    assert not np.allclose(batched.size[0], batched.size[1])  # the keys really differ


@pytest.mark.parametrize("joint", [False, True], ids=["zero_dof", "hinge"])
def test_randomized_body_pos_moves_geoms_like_mj_forward(joint, static_world, joint_world):
    world = joint_world if joint else static_world
    mjm = compile_mjcf(scene_xml(joint=joint), assets=torus_assets())
    arm = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, "arm")
    tip = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, "tip")
    shift = np.zeros((mjm.nbody, 3))
    shift[arm] = (0.03, -0.02, 0.05)
    shift[tip] = (-0.01, 0.04, 0.0)
    mjm.body_pos[:] += shift
    want_pos, want_rot = mj_forward_poses(mjm)

    colliders = colliders_of(randomize(world, body_pos=world.model.body_pos + shift))
    ids = world.geom_ids
    np.testing.assert_allclose(colliders.pos, want_pos[ids], atol=POSE_ATOL)
    np.testing.assert_allclose(colliders.rot, want_rot[ids], atol=POSE_ATOL)
    unmoved = colliders_of(world)
    assert not np.allclose(colliders.pos, unmoved.pos, atol=POSE_ATOL)


def test_randomize_rejects_static_unknown_or_misshaped_fields(static_world):
    model = static_world.model
    with pytest.raises(WorldError, match="geom_type.*static"):
        randomize(static_world, geom_type=model.geom_type)
    with pytest.raises(WorldError, match="no_such_field"):
        randomize(static_world, no_such_field=model.geom_size)
    with pytest.raises(WorldError, match="shape"):
        randomize(static_world, body_pos=model.body_pos[1:])
