"""Tests of vhr_jax.sense.raycast: ray kernels vs C MuJoCo's mj_ray, cloth z-buffer vs brute force."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import trimesh

from vhr_jax.sense import camera, raycast
from vhr_jax.sense.camera import CameraConfig, Intrinsics
from vhr_jax.sense.observation import PointKind
from vhr_jax.sim import validation
from vhr_jax.sim.colliders import Colliders, GeomType
from vhr_jax.sim.world import load_world

RAY_COUNT = 1500
#: float32 rays against float64 MuJoCo: absolute [m] plus relative (grazing plane hits far away).
RAY_ATOL = 2e-6
RAY_RTOL = 2e-5
#: Rays start on a sphere of this radius around the scene [m].
RAY_START_RADIUS_M = 1.2
SMALL = Intrinsics(60.0, 60.0, 39.5, 29.5, 80, 60)
#: A random cloth triangle edge within this many pixels of a pixel centre can go either way in
#: float32; such pixels are exempt from the exact hit-mask comparison.
EDGE_TOL = 1e-4
DEPTH_ATOL = 1e-5

SCENE_XML = """
<mujoco><asset><mesh name="ico" file="ico.stl"/></asset>
<!-- No rigid pairs: MJX need not collide ellipsoid or cylinder with box. -->
<default><geom contype="1" conaffinity="0"/></default>
<worldbody>
  <geom name="floor" type="plane" size="0 0 1" pos="0 0 -0.3"/>
  <geom name="ball" type="sphere" size=".1" pos="0.3 0 0" euler="10 20 30"/>
  <geom name="rod" type="capsule" size=".05 .1" pos="-0.3 0 0" euler="40 10 0"/>
  <geom name="egg" type="ellipsoid" size=".12 .07 .04" pos="0 0.3 0" euler="0 30 60"/>
  <geom name="can" type="cylinder" size=".06 .09" pos="0 -0.3 0" euler="70 0 20"/>
  <geom name="brick" type="box" size=".1 .06 .03" pos="0 0 0.2" euler="15 25 35"/>
  <geom name="tile" type="plane" size=".2 .1 1" pos="0 0 -0.2" euler="0 0 20"/>
  <geom name="gem" type="mesh" mesh="ico" pos="0.25 0.25 0.1" euler="20 40 10"/>
</worldbody></mujoco>
"""


def _assets():
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.08)
    ico.vertices *= [1.0, 0.7, 1.2]  # not a sphere: orientation matters
    return {"ico.stl": ico.export(file_type="stl")}


@pytest.fixture(scope="module")
def mj_scene():
    m = mujoco.MjModel.from_xml_string(SCENE_XML, assets=_assets())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    meshes = []
    for i in range(m.nmesh):
        v0, nv = m.mesh_vertadr[i], m.mesh_vertnum[i]
        f0, nf = m.mesh_faceadr[i], m.mesh_facenum[i]
        meshes.append((m.mesh_vert[v0 : v0 + nv], m.mesh_face[f0 : f0 + nf]))
    mesh_id = [0 if t == GeomType.MESH else -1 for t in m.geom_type]
    colliders = Colliders(
        geom_type=m.geom_type.copy(), mesh_id=mesh_id,
        pos=jnp.asarray(d.geom_xpos, jnp.float32),
        rot=jnp.asarray(d.geom_xmat.reshape(-1, 3, 3), jnp.float32),
        size=jnp.asarray(m.geom_size, jnp.float32), friction=jnp.ones(m.ngeom),
    )
    return m, d, colliders, raycast.make_mesh_triangles(meshes)


def _random_rays(rng, count):
    origin = rng.normal(size=(count, 3))
    origin *= RAY_START_RADIUS_M / np.linalg.norm(origin, axis=1, keepdims=True)
    target = rng.uniform(-0.35, 0.35, (count, 3))
    direction = target - origin
    return origin, direction / np.linalg.norm(direction, axis=1, keepdims=True)


def test_rays_match_mujoco_mj_ray(mj_scene):
    m, d, colliders, meshes = mj_scene
    rng = np.random.default_rng(0)
    origin, direction = _random_rays(rng, RAY_COUNT)
    ref_t, ref_geom = np.empty(RAY_COUNT), np.empty(RAY_COUNT, int)
    geomid = np.zeros(1, np.int32)
    for i in range(RAY_COUNT):
        ref_t[i] = mujoco.mj_ray(m, d, origin[i], direction[i], None, 1, -1, geomid)
        ref_geom[i] = geomid[0]
    miss = ref_t < 0
    ref_geom[miss], ref_t[miss] = -1, np.inf
    cast = jax.jit(jax.vmap(lambda o, v: raycast.cast_rays(colliders, o, v[None], meshes)))
    t, geom, normal = (np.asarray(a)[:, 0] for a in cast(jnp.asarray(origin, jnp.float32),
                                                          jnp.asarray(direction, jnp.float32)))
    np.testing.assert_array_equal(geom, ref_geom)
    hit = ~miss
    np.testing.assert_allclose(t[hit], ref_t[hit], atol=RAY_ATOL, rtol=RAY_RTOL)
    # Every geom type was hit many times, the cylinder included (mjx.ray misses cylinders).
    hit_types = m.geom_type[geom[hit]]
    for geom_type in GeomType:
        assert (hit_types == geom_type).sum() >= 20, geom_type.name
    # Normals are unit and face the ray (outward) on closed geoms.
    np.testing.assert_allclose(np.linalg.norm(normal[hit], axis=1), 1.0, atol=1e-5)
    closed = hit & (m.geom_type[np.maximum(geom, 0)] != GeomType.MESH)
    assert (np.sum(normal[closed] * direction[closed], axis=1) <= 1e-5).all()


def test_mesh_triangles_from_world_pose_like_mujoco(mj_scene):
    m, d, colliders, meshes = mj_scene
    world = load_world(SCENE_XML, assets=_assets(), mesh_grid_resolution=8)
    from_world = raycast.mesh_triangles_from_world(world)
    np.testing.assert_allclose(from_world.triangles, meshes.triangles, atol=1e-6)
    np.testing.assert_array_equal(from_world.mask, meshes.mask)


def test_render_gradients_are_finite_where_rays_miss():
    colliders = validation.colliders_of([
        (GeomType.SPHERE, (0.0, 0.0, 0.0), (0.1, 0.0, 0.0)),
        (GeomType.CAPSULE, (0.3, 0.0, 0.0), (0.05, 0.1, 0.0)),
        (GeomType.ELLIPSOID, (-0.3, 0.0, 0.0), (0.1, 0.05, 0.04)),
        (GeomType.CYLINDER, (0.0, 0.3, 0.0), (0.05, 0.1, 0.0)),
    ])
    config = CameraConfig(intrinsics=SMALL)
    pose = camera.look_at((0.0, -1.0, 0.6), (0.0, 0.0, 0.0))

    def total_depth(pos, size):
        image = raycast.render_geoms(config, pose, colliders.replace(pos=pos, size=size))
        return jnp.sum(image.depth)

    image = jax.jit(lambda c: raycast.render_geoms(config, pose, c))(colliders)
    assert (np.asarray(image.depth) == 0).any() and (np.asarray(image.depth) > 0).any()
    grads = jax.jit(jax.grad(total_depth, argnums=(0, 1)))(colliders.pos, colliders.size)
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()


def _brute_force_depth(intr, pose, vertices, faces):
    """Float64 NumPy Moeller-Trumbore of every pixel ray against every triangle."""
    r, p = np.asarray(pose.rotation, np.float64), np.asarray(pose.position, np.float64)
    cam = (np.asarray(vertices, np.float64) - p) @ r
    tri = cam[np.asarray(faces)]
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    rays = rays.reshape(-1, 1, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pvec = np.cross(rays, e2[None])
    det = np.sum(e1[None] * pvec, -1)
    inv = 1.0 / np.where(np.abs(det) > 1e-300, det, 1.0)
    s = -tri[None, :, 0]
    a = np.sum(s * pvec, -1) * inv
    q = np.cross(s, e1[None])
    b = np.sum(rays * q, -1) * inv
    t = np.sum(e2[None] * q, -1) * inv
    margin = np.minimum(np.minimum(a, b), 1 - a - b)
    hit = (margin >= 0) & (t > 0)
    depth = np.where(hit, t, np.inf).min(axis=1)
    # Distance of the nearest triangle boundary, for pixels whose hit is a float32 coin toss.
    near_edge = (np.abs(margin) < EDGE_TOL).any(axis=1)
    return depth.reshape(intr.shape), near_edge.reshape(intr.shape)


def _crumpled_cloth(rng, n=7, width=0.5):
    mesh = validation.flat_cloth(n, width, 0.0)
    x = np.asarray(mesh.rest_positions, np.float64)
    x[:, 2] = 0.08 * np.sin(6 * x[:, 0]) * np.cos(5 * x[:, 1]) + rng.normal(0, 0.01, len(x))
    x[:, :2] += rng.normal(0, 0.005, (len(x), 2))
    return x.astype(np.float32), np.asarray(mesh.faces)


def test_cloth_zbuffer_matches_brute_force_ray_triangle():
    rng = np.random.default_rng(3)
    x, faces = _crumpled_cloth(rng)
    config = CameraConfig(intrinsics=SMALL, raster_window_px=24)
    pose = camera.look_at((0.2, -0.4, 0.5), (0.0, 0.0, 0.0))
    depth, shade, overflow = jax.jit(lambda x: raycast.render_cloth(config, pose, x, faces))(x)
    depth = np.asarray(depth)
    expected, near_edge = _brute_force_depth(SMALL, pose, x, faces)
    assert int(overflow) == 0
    hit = np.isfinite(expected)
    assert hit.sum() > 0.2 * hit.size  # the cloth fills a good part of the image
    sure = ~near_edge
    np.testing.assert_array_equal((depth > 0)[sure], hit[sure])
    both = (depth > 0) & hit
    np.testing.assert_allclose(depth[both], expected[both], atol=DEPTH_ATOL)
    assert ((np.asarray(shade) > 0) == (depth > 0)).all()


def test_cloth_triangle_beyond_the_window_is_counted():
    rng = np.random.default_rng(4)
    x, faces = _crumpled_cloth(rng, n=3)
    pose = camera.look_at((0.0, -0.3, 0.5), (0.0, 0.0, 0.0))
    small = CameraConfig(intrinsics=SMALL, raster_window_px=4)
    large = CameraConfig(intrinsics=SMALL, raster_window_px=64)
    _, _, overflow_small = jax.jit(lambda x: raycast.render_cloth(small, pose, x, faces))(x)
    depth, _, overflow_large = jax.jit(lambda x: raycast.render_cloth(large, pose, x, faces))(x)
    assert int(overflow_small) > 0 and int(overflow_large) == 0
    expected, near_edge = _brute_force_depth(SMALL, pose, x, faces)
    sure = ~near_edge
    np.testing.assert_array_equal((np.asarray(depth) > 0)[sure], np.isfinite(expected)[sure])


def _occlusion_scene():
    # A box in front of a sphere (as seen from the camera on -y), over a floor (scenery).
    return validation.colliders_of([
        (GeomType.PLANE, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        (GeomType.SPHERE, (0.0, 0.3, 0.15), (0.1, 0.0, 0.0)),
        (GeomType.BOX, (0.0, 0.0, 0.15), (0.2, 0.05, 0.15)),
        (GeomType.CYLINDER, (0.35, 0.2, 0.1), (0.05, 0.1, 0.0)),
    ])


def test_occlusion_hidden_geoms_and_points_are_absent():
    colliders = _occlusion_scene()
    # A window as large as the image: the test's cloth is one big triangle.
    config = CameraConfig(intrinsics=SMALL, raster_window_px=SMALL.width)
    pose = camera.look_at((0.0, -1.0, 0.2), (0.0, 0.3, 0.15))
    image = jax.jit(lambda p: raycast.render_geoms(config, p, colliders))(pose)
    geom = np.asarray(image.geom)
    assert not (geom == 1).any()  # the sphere is entirely behind the box
    assert (geom == 2).any() and (geom == 3).any()
    seg = np.asarray(image.segment)
    assert ((geom == 0) == (seg == raycast.BACKGROUND) & (geom >= 0)).all()  # floor: scenery
    assert (seg[geom == 3] == int(PointKind.OBJECT)).all()
    # Each object point is the first hit of its own ray (mj_ray-free check: nearer than any
    # other geom along the ray from the camera).
    points, mask = jax.jit(lambda d: camera.unproject(config, pose, d))(image.depth)
    points = np.asarray(points)[np.asarray(mask)]
    direction = points - np.asarray(pose.position)
    length = np.linalg.norm(direction, axis=1)
    cast = jax.jit(lambda v: raycast.cast_rays(colliders, pose.position, v))
    t, _, _ = cast(jnp.asarray(direction / length[:, None], jnp.float32))
    np.testing.assert_allclose(np.asarray(t), length, atol=1e-5)
    # Cloth in front hides the object behind it; cloth behind the object is hidden.
    front = np.array([[-0.5, -0.2, 0.0], [0.5, -0.2, 0.0], [0.0, -0.2, 0.5]], np.float32)
    behind = front + np.array([0.0, 0.7, 0.0], np.float32)
    faces = np.array([[0, 1, 2]])
    frame = jax.jit(lambda x: raycast.render_frame(config, pose, image, x, faces))
    framed = frame(front)
    covered = (np.asarray(framed.segment) == int(PointKind.CLOTH))
    assert covered.any() and not (np.asarray(framed.geom)[covered] >= 0).any()
    hidden = frame(behind)
    assert int(framed.raster_overflow) == 0 and int(hidden.raster_overflow) == 0
    cloth_pixels = np.asarray(hidden.segment) == int(PointKind.CLOTH)
    assert cloth_pixels.any()  # visible beside the box
    assert not (cloth_pixels & (geom == 2)).any()  # never over the box in front of it


def test_colour_image_segments_and_shading():
    colliders = _occlusion_scene()
    config = CameraConfig(intrinsics=SMALL)
    pose = camera.look_at((0.0, -1.0, 0.4), (0.0, 0.3, 0.15))
    image, rgb = jax.jit(lambda p: (lambda i: (i, raycast.colour(i)))(
        raycast.render_geoms(config, p, colliders)))(pose)
    rgb = np.asarray(rgb)
    seg = np.asarray(image.segment)
    shade = np.asarray(image.shade)
    assert rgb.dtype == np.uint8 and rgb.shape == SMALL.shape + (3,)
    obj = seg == int(PointKind.OBJECT)
    assert (shade[obj] >= raycast.AMBIENT - 1e-6).all() and (shade <= 1 + 1e-6).all()
    np.testing.assert_allclose(rgb[obj], np.round(np.outer(shade[obj], raycast.OBJECT_RGB)), atol=1)
    assert (rgb[np.asarray(image.depth) == 0] == 0).all()


def test_ray_kernels_have_finite_gradients_on_hits_and_misses():
    # mjx.ray's gradients are NaN where a ray misses a quadric; ours stay finite everywhere.
    rng = np.random.default_rng(5)
    origin, direction = _random_rays(rng, 256)
    size = jnp.asarray([0.2, 0.15, 0.1], jnp.float32)
    tri = jnp.asarray([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.0, 0.1, 0.0]], jnp.float32)
    kernels = {geom_type.name: kernel for geom_type, kernel in raycast.RAY_KERNELS.items()}
    kernels["TRIANGLE"] = lambda o, d, s: raycast.ray_triangle(o, d, tri * s[0] * 5)

    def depth(o, d, s, kernel):
        t, n = kernel(o, d, s)
        return jnp.where(jnp.isfinite(t), t, 0.0) + jnp.sum(n)

    @jax.jit
    def values_and_grads(o, d, s):
        out = {}
        for name, kernel in kernels.items():
            f = lambda o, d, s, kernel=kernel: depth(o, d, s, kernel)
            out[name] = (jax.vmap(kernel, in_axes=(0, 0, None))(o, d, s)[0],
                         jax.vmap(jax.grad(f, argnums=(0, 1, 2)), in_axes=(0, 0, None))(o, d, s))
        return out

    out = values_and_grads(jnp.asarray(origin, jnp.float32), jnp.asarray(direction, jnp.float32), size)
    for name, (t, grads) in out.items():
        hit = np.isfinite(np.asarray(t))
        assert hit.any() and not hit.all(), name  # both hits and misses were differentiated
        for g in grads:
            assert np.isfinite(np.asarray(g)).all(), name


def test_packed_raster_pairs_equal_the_windows_and_overflow_is_counted():
    rng = np.random.default_rng(3)
    x, faces = _crumpled_cloth(rng)
    pose = camera.look_at((0.2, -0.4, 0.5), (0.0, 0.0, 0.0))
    windows = CameraConfig(intrinsics=SMALL, raster_window_px=24)
    depth, shade, overflow, needed = jax.jit(
        lambda x: raycast.render_cloth_counted(windows, pose, x, faces))(x)
    needed = int(needed)
    assert needed > 0
    for capacity in (needed, needed + 1):  # exactly full, and room to spare
        packed = CameraConfig(intrinsics=SMALL, raster_window_px=24, raster_pair_capacity=capacity)
        d, s, o, count = jax.jit(lambda x: raycast.render_cloth_counted(packed, pose, x, faces))(x)
        assert int(count) == needed and int(o) == int(overflow)
        # The same tests on the same pairs: same coverage, depth to float32 rounding.
        np.testing.assert_array_equal(np.asarray(d) > 0, np.asarray(depth) > 0)
        np.testing.assert_allclose(np.asarray(d), np.asarray(depth), atol=DEPTH_ATOL)
        np.testing.assert_allclose(np.asarray(s), np.asarray(shade), atol=1e-5)
    short = CameraConfig(intrinsics=SMALL, raster_window_px=24, raster_pair_capacity=needed - 1)
    d, _, _, count = jax.jit(lambda x: raycast.render_cloth_counted(short, pose, x, faces))(x)
    assert int(count) == needed  # reported, so the host can name count and capacity
    assert (np.asarray(d) > 0).sum() <= (np.asarray(depth) > 0).sum()
