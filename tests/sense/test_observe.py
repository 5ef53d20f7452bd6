"""Tests of vhr_jax.sense.observe: crop and assembly vs NumPy, capacities, the particle switch, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sense import camera, observe, raycast
from vhr_jax.sense.camera import CameraConfig, Intrinsics
from vhr_jax.sense.observation import PointKind, check_observation
from vhr_jax.sense.observe import SenseConfig
from vhr_jax.sense.voxel import CapacityError, VoxelCloud
from vhr_jax.sim import validation
from vhr_jax.sim.colliders import GeomType

TAU = observe.PAPER_CROP_RADIUS_M
VOXEL = 0.0156
SMALL = Intrinsics(80.0, 80.0, 39.5, 29.5, 80, 60)
CENTROID_ATOL = 2e-6


def numpy_voxel_filter(points, voxel, origin=None):
    """Reference voxel filter (float64 mean per voxel; Open3D's corner when origin is None)."""
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros((0, 3))
    if origin is None:
        origin = points.min(axis=0) - voxel / 2
    groups = {}
    for p, key in zip(points, map(tuple, np.floor((points - origin) / voxel).astype(int))):
        groups.setdefault(key, []).append(p)
    return _sorted([np.mean(groups[k], axis=0) for k in groups])


def numpy_crop(objects, cloth, tau=TAU):
    d = np.linalg.norm(objects[:, None] - cloth[None], axis=-1)
    return (d < tau).any(axis=1) if len(cloth) else np.zeros(len(objects), bool)


def _sorted(a):
    a = np.asarray(a, np.float64).reshape(-1, 3)
    return a[np.lexsort(a.T[::-1])]


def test_crop_matches_numpy():
    rng = np.random.default_rng(0)
    objects = rng.uniform(0, 0.5, (200, 3))
    cloth = rng.uniform(0.2, 0.3, (50, 3))
    om, cm = rng.random(200) < 0.9, rng.random(50) < 0.8
    keep = jax.jit(lambda *a: observe.crop_near(*a, TAU))(objects, om, cloth, cm)
    expected = om & numpy_crop(objects, cloth[cm])
    np.testing.assert_array_equal(np.asarray(keep), expected)
    assert 0 < expected.sum() < om.sum()


def test_assemble_layout():
    rng = np.random.default_rng(1)
    objects, keep = rng.normal(size=(10, 3)), rng.random(10) < 0.5
    cloth, cm = rng.normal(size=(12, 3)), rng.random(12) < 0.5
    grip, vel = np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3])
    fn = jax.jit(lambda *a: observe.assemble(*a, capacity=32))
    obs, count, dropped = fn(objects, keep, cloth, cm, grip, vel)
    want = np.concatenate([grip[None], objects[keep], cloth[cm]])
    kinds = [PointKind.GRIPPER] + [PointKind.OBJECT] * keep.sum() + [PointKind.CLOTH] * cm.sum()
    n = len(want)
    assert int(count) == n and int(dropped) == 0 and not bool(obs.overflow)
    np.testing.assert_allclose(np.asarray(obs.points)[:n], want, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(obs.kind)[:n], kinds)
    assert np.asarray(obs.mask)[:n].all() and not np.asarray(obs.mask)[n:].any()
    assert (np.asarray(obs.points)[n:] == 0).all()
    np.testing.assert_allclose(obs.gripper_velocity, vel, atol=1e-7)
    check_observation(obs)


def _scene():
    """A sphere on a floor with a cloth draped over it (analytically, 5 mm above the surface)."""
    colliders = validation.colliders_of([
        (GeomType.PLANE, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        (GeomType.SPHERE, (0.0, 0.0, 0.12), (0.12, 0.0, 0.0)),
        (GeomType.BOX, (0.25, 0.0, 0.05), (0.05, 0.08, 0.05)),
    ])
    cloth = validation.flat_cloth(9, 0.3, 0.0)
    x = np.asarray(cloth.rest_positions, np.float64)
    r = np.linalg.norm(x[:, :2], axis=1)
    x[:, 2] = np.sqrt(np.maximum(0.125**2 - r**2, 0.0)) + 0.12
    x[:, 2] = np.where(r < 0.125, x[:, 2], 0.12 * np.exp(-(r - 0.125) * 10))
    pose = camera.look_at((0.5, -0.6, 0.6), (0.05, 0.0, 0.1))
    return colliders, x.astype(np.float32), np.asarray(cloth.faces), pose


def _config(**kwargs):
    defaults = dict(camera=CameraConfig(intrinsics=SMALL, raster_window_px=16),
                    object_voxel_capacity=512, cloth_voxel_capacity=512, capacity=1024)
    return SenseConfig(**{**defaults, **kwargs})


def _pipeline(config, colliders, faces):
    def run(pose, x, gripper, velocity):
        image = raycast.render_geoms(config.camera, pose, colliders)
        objects = observe.object_cloud(config, pose, image)
        frame = raycast.render_frame(config.camera, pose, image, x, faces)
        obs, info = observe.observe(config, pose, image, objects, x, faces, gripper, velocity)
        return image, frame, objects, obs, info
    return jax.jit(run)


GRIP = np.array([0.0, 0.0, 0.3], np.float32)
VEL = np.array([0.05, 0.0, 0.0], np.float32)


@pytest.fixture(scope="module")
def scene_run():
    """The scene, the config and one run of the whole pipeline (compiled once per module)."""
    colliders, x, faces, pose = _scene()
    config = _config()
    run = _pipeline(config, colliders, faces)
    return (colliders, x, faces, pose, config) + tuple(run(pose, x, GRIP, VEL)) + (run,)


def test_pipeline_equals_numpy_stage_by_stage(scene_run):
    colliders, x, faces, pose, config, image, frame, objects, obs, info, _ = scene_run
    grip = GRIP
    observe.check_observation_info(info, config)
    # The stages, each against NumPy, from the rendered images (the renders are tested apart).
    unproject = jax.jit(lambda d: camera.unproject(config.camera, pose, d))
    points, valid = unproject(image.depth)
    seg = np.asarray(image.segment).reshape(-1)
    object_ref = numpy_voxel_filter(np.asarray(points)[np.asarray(valid) & (seg == PointKind.OBJECT)], VOXEL)
    np.testing.assert_allclose(_sorted(np.asarray(objects.points)[np.asarray(objects.mask)]), object_ref,
                               atol=CENTROID_ATOL)
    fpoints, fvalid = unproject(frame.depth)
    fseg = np.asarray(frame.segment).reshape(-1)
    cloth_ref = numpy_voxel_filter(np.asarray(fpoints)[np.asarray(fvalid) & (fseg == PointKind.CLOTH)], VOXEL)
    kept_ref = object_ref[numpy_crop(object_ref, cloth_ref)]
    pts, kind, mask = (np.asarray(a) for a in (obs.points, obs.kind, obs.mask))
    np.testing.assert_allclose(pts[0], grip)
    assert kind[0] == PointKind.GRIPPER
    got_objects = pts[mask & (kind == PointKind.OBJECT)]
    got_cloth = pts[mask & (kind == PointKind.CLOTH)]
    assert len(cloth_ref) > 50 and 10 < len(kept_ref) < len(object_ref)
    np.testing.assert_allclose(_sorted(got_cloth), cloth_ref, atol=CENTROID_ATOL)
    np.testing.assert_allclose(_sorted(got_objects), kept_ref, atol=CENTROID_ATOL)
    assert int(info.object_kept) == len(kept_ref) and int(info.cloth_count) == len(cloth_ref)
    assert int(info.point_count) == 1 + len(kept_ref) + len(cloth_ref) == mask.sum()
    # Occlusion: the cloth hides part of the sphere in the frame, not in the object render.
    hidden = (np.asarray(image.segment) == PointKind.OBJECT) & (np.asarray(frame.segment) == PointKind.CLOTH)
    assert hidden.sum() > 20


def test_capacity_exactly_full_works_and_one_over_raises():
    rng = np.random.default_rng(3)
    # Cloth points in 5 x 4 well separated voxels of a world-anchored grid, objects around.
    cells = np.stack(np.meshgrid(np.arange(5), np.arange(4), [0], indexing="ij"), -1).reshape(-1, 3)
    cloth = np.repeat(cells * 3 * VOXEL + 0.5 * VOXEL, 4, axis=0) + rng.uniform(-0.3, 0.3, (80, 3)) * VOXEL
    objects = VoxelCloud(
        points=jnp.asarray(rng.uniform(-0.05, 0.3, (40, 3)), jnp.float32), mask=jnp.ones(40, bool),
        count=jnp.asarray(40, jnp.int32), overflow=jnp.asarray(False))

    def run(config):
        fn = jax.jit(lambda c: observe.observe_points(config, objects, c, jnp.ones(80, bool),
                                                      jnp.zeros(3), jnp.zeros(3)))
        return fn(jnp.asarray(cloth, jnp.float32))

    base = _config(voxel_origin=(0.0, 0.0, 0.0), capacity=256, cloth_voxel_capacity=64, object_voxel_capacity=64)
    _, info = run(base)
    n = int(info.point_count)
    kept = int(np.sum(numpy_crop(np.asarray(objects.points), numpy_voxel_filter(cloth, VOXEL, np.zeros(3)))))
    assert int(info.cloth_count) == 20 and n == 1 + kept + 20 and 0 < kept < 40
    full_config = _config(voxel_origin=(0.0, 0.0, 0.0), capacity=n, cloth_voxel_capacity=20, object_voxel_capacity=64)
    obs, full = run(full_config)
    observe.check_observation_info(full, full_config)
    assert bool(obs.mask.all()) and not bool(obs.overflow)
    over_config = _config(voxel_origin=(0.0, 0.0, 0.0), capacity=n - 1, cloth_voxel_capacity=19, object_voxel_capacity=64)
    obs_over, over = run(over_config)
    assert bool(obs_over.overflow) and bool(over.cloth_overflow) and int(over.cloth_count) == 20
    with pytest.raises(CapacityError, match=r"20 cloth voxels exceed cloth_voxel_capacity = 19"):
        observe.check_observation_info(over, over_config)
    # The observation capacity alone, one over: one point is dropped and reported; the rest of
    # the layout (gripper, objects, cloth) is the full observation less one point.
    tight = _config(voxel_origin=(0.0, 0.0, 0.0), capacity=n - 1, cloth_voxel_capacity=20, object_voxel_capacity=64)
    obs_tight, info_tight = run(tight)
    assert bool(obs_tight.overflow) and int(info_tight.dropped) == 1
    assert bool(obs_tight.mask.all())
    full_points = {tuple(p) for p in np.round(np.asarray(obs.points), 6)}
    tight_points = {tuple(p) for p in np.round(np.asarray(obs_tight.points), 6)}
    assert tight_points <= full_points and len(full_points - tight_points) == 1
    # Ten points of room for 1 + kept + 20: both object and cloth points survive the thinning.
    thin = _config(voxel_origin=(0.0, 0.0, 0.0), capacity=11, cloth_voxel_capacity=20, object_voxel_capacity=64)
    obs_thin, _ = run(thin)
    kinds = np.asarray(obs_thin.kind)[np.asarray(obs_thin.mask)]
    assert len(kinds) == 11 and kinds[0] == int(PointKind.GRIPPER)
    assert (kinds == int(PointKind.OBJECT)).sum() >= 1 and (kinds == int(PointKind.CLOTH)).sum() >= 5
    with pytest.raises(CapacityError, match=rf"{n} points exceed capacity = {n - 1}"):
        observe.check_observation_info(info_tight, tight)


def test_particle_variant_uses_the_particles(scene_run):
    colliders, x, faces, pose, _, image, _, objects, _, _, _ = scene_run
    config = _config(cloth_source="particles")
    particle_mask = np.ones(len(x), bool)
    particle_mask[:5] = False
    xs = x.copy()
    xs[5, 0] = np.nan  # a non-finite particle is dropped, not propagated

    @jax.jit
    def run(x):
        return observe.observe(config, pose, image, objects, x, faces, jnp.zeros(3), jnp.zeros(3),
                               particle_mask=jnp.asarray(particle_mask))

    obs, info = run(xs)
    cloth = np.asarray(obs.points)[np.asarray(obs.is_kind(PointKind.CLOTH))]
    keep = particle_mask.copy()
    keep[5] = False
    np.testing.assert_allclose(cloth, x[keep], atol=1e-7)
    assert int(info.cloth_count) == keep.sum()
    assert np.isfinite(np.asarray(obs.points)).all()
    kept = np.asarray(obs.points)[np.asarray(obs.is_kind(PointKind.OBJECT))]
    all_objects = np.asarray(objects.points)[np.asarray(objects.mask)]
    np.testing.assert_allclose(_sorted(kept), _sorted(all_objects[numpy_crop(all_objects, x[keep])]), atol=1e-7)


def test_batch_of_frames_compiles_once(scene_run):
    colliders, x, faces, pose, config, image, frame, objects, obs_single, info, _ = scene_run
    rng = np.random.default_rng(2)

    @jax.jit
    def frames(pose, xs, grips, vels):
        image = raycast.render_geoms(config.camera, pose, colliders)
        objects = observe.object_cloud(config, pose, image)
        return jax.vmap(lambda x, g, v: observe.observe(config, pose, image, objects, x, faces, g, v))(
            xs, grips, vels)

    grips, vels = np.tile(GRIP, (3, 1)), np.tile(VEL, (3, 1))
    for _ in range(2):
        xs = x[None] + rng.normal(0, 0.003, (3,) + x.shape).astype(np.float32)
        xs[2] = x
        obs, info = frames(pose, xs, grips, vels)
        assert obs.points.shape == (3, config.capacity, 3)
        # The unperturbed frame of the batch equals the frame run alone.
        np.testing.assert_allclose(obs.points[2], obs_single.points, atol=1e-6)
        np.testing.assert_array_equal(obs.kind[2], obs_single.kind)
        assert not np.allclose(obs.points[0], obs_single.points)
    assert frames._cache_size() == 1


def test_non_finite_particles_in_the_depth_path_stay_out(scene_run):
    colliders, x, faces, pose, config, image, frame, objects, obs, info, run = scene_run
    xs = x.copy()
    xs[40] = np.nan
    *_, obs_nan, info_nan = run(pose, xs, GRIP, VEL)
    assert np.isfinite(np.asarray(obs_nan.points)).all()
    touching_40 = int(np.sum(np.any(faces == 40, axis=1)))
    assert int(info_nan.raster_overflow) == touching_40  # its triangles are reported unrendered
    assert bool(obs_nan.overflow) and not bool(obs.overflow)  # ... and the frame is flagged incomplete
    with pytest.raises(CapacityError, match=rf"{touching_40} cloth triangles were not fully rendered"):
        observe.check_observation_info(info_nan, config)


def test_empty_clouds_give_only_the_gripper_and_finite_values():
    empty = VoxelCloud(points=jnp.zeros((16, 3)), mask=jnp.zeros(16, bool),
                       count=jnp.asarray(0, jnp.int32), overflow=jnp.asarray(False))
    for include_gripper in (True, False):
        config = _config(capacity=8, include_gripper=include_gripper)
        obs, info = jax.jit(lambda c: observe.observe_points(
            config, empty, c, jnp.zeros(32, bool), jnp.ones(3), jnp.zeros(3)))(jnp.full((32, 3), jnp.nan))
        assert np.isfinite(np.asarray(obs.points)).all()
        assert int(obs.mask.sum()) == int(include_gripper) == int(info.point_count)
        assert int(info.cloth_count) == 0 and int(info.object_kept) == 0 and not bool(obs.overflow)


def test_config_validation():
    with pytest.raises(ValueError, match="millimetres"):
        SenseConfig(voxel_size_m=15.6)
    with pytest.raises(ValueError, match="cloth_source"):
        SenseConfig(cloth_source="mesh")
    with pytest.raises(ValueError, match="capacity"):
        SenseConfig(capacity=0)


def test_pixel_and_pair_capacities_exactly_full_work_and_one_short_raises(scene_run):
    colliders, x, faces, pose, config, image, frame, objects, obs, info, _ = scene_run
    pixels, pairs = int(info.cloth_pixel_count), int(info.raster_pair_count)
    assert pixels > 0 and pairs > 0

    def with_capacities(pixel_capacity, pair_capacity):
        cam = CameraConfig(intrinsics=SMALL, raster_window_px=16, raster_pair_capacity=pair_capacity)
        return _config(camera=cam, cloth_pixel_capacity=pixel_capacity)

    full = with_capacities(pixels, pairs)
    _, _, _, packed, packed_info = _pipeline(full, colliders, faces)(pose, x, GRIP, VEL)
    observe.check_observation_info(packed_info, full)
    assert not bool(packed.overflow)
    assert int(packed_info.cloth_pixel_count) == pixels and int(packed_info.raster_pair_count) == pairs
    np.testing.assert_array_equal(np.asarray(packed.kind), np.asarray(obs.kind))
    np.testing.assert_array_equal(np.asarray(packed.mask), np.asarray(obs.mask))
    np.testing.assert_allclose(np.asarray(packed.points), np.asarray(obs.points), atol=CENTROID_ATOL)
    for short, name, count in ((with_capacities(pixels - 1, None), "cloth_pixel_capacity", pixels),
                               (with_capacities(None, pairs - 1), "raster_pair_capacity", pairs)):
        _, _, _, over, over_info = _pipeline(short, colliders, faces)(pose, x, GRIP, VEL)
        assert bool(over.overflow)
        with pytest.raises(CapacityError, match=rf"{count} .*{name} = {count - 1}"):
            observe.check_observation_info(over_info, short)
