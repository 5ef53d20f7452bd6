"""Tests of vhr_jax.sense.camera: intrinsics, poses, projection and unprojection, unit checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sense import camera
from vhr_jax.sense.camera import CameraConfig, CameraError, CameraPose, Intrinsics

#: The paper's voxel [m]; a default pixel at the working distance must be far smaller.
VOXEL_M = 0.0156
WORKING_DISTANCE_M = 1.5
#: Pixels per voxel side the default camera must at least give at the working distance.
MIN_PIXELS_PER_VOXEL = 3
SMALL = Intrinsics(60.0, 62.0, 31.5, 23.0, 64, 48)
#: float32 round trip tolerances [px], [m].
UV_ATOL = 1e-3
POINT_ATOL = 1e-5


def _random_pose(rng):
    eye = rng.uniform(-1.0, 1.0, 3) + np.array([0.0, 0.0, 1.0])
    target = rng.uniform(-0.2, 0.2, 3)
    return camera.look_at(eye, target)


def test_default_intrinsics_resolve_the_voxel():
    intr = camera.d435i_intrinsics()
    assert (intr.width, intr.height) == (320, 240)
    assert intr.pixel_footprint_m(WORKING_DISTANCE_M) * MIN_PIXELS_PER_VOXEL < VOXEL_M
    # The 640 x 480 (4:3) mode of the D435i colour sensor sees about 55 x 43 degrees.
    assert camera.horizontal_fov_deg(intr) == pytest.approx(55.0, abs=0.5)


def test_scaled_keeps_pixel_centres_consistent():
    full = camera.Intrinsics(*camera.D435I_COLOR_640X480)
    half = full.scaled(2)
    # Half-resolution pixel (0, 0) covers full-resolution pixels 0..1: its centre is the
    # full-resolution coordinate 0.5, so both give the same ray.
    assert (0.0 - half.cx) / half.fx == pytest.approx((0.5 - full.cx) / full.fx, rel=1e-9)
    assert (0.0 - half.cy) / half.fy == pytest.approx((0.5 - full.cy) / full.fy, rel=1e-9)


def test_unproject_matches_numpy_and_round_trips():
    rng = np.random.default_rng(0)
    config = CameraConfig(intrinsics=SMALL)
    for _ in range(3):
        pose = _random_pose(rng)
        depth = rng.uniform(0.3, 3.0, SMALL.shape).astype(np.float32)
        points, mask = camera.unproject(config, pose, jnp.asarray(depth))
        # NumPy float64 reference: K^-1 [u, v, 1] * d, then camera to world.
        k_inv = np.linalg.inv(SMALL.matrix)
        v, u = np.mgrid[0 : SMALL.height, 0 : SMALL.width]
        pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(np.float64)
        pc = (pix @ k_inv.T) * depth.reshape(-1, 1)
        r, t = np.asarray(pose.rotation, np.float64), np.asarray(pose.position, np.float64)
        expected = pc @ r.T + t
        assert bool(mask.all())
        np.testing.assert_allclose(points, expected, atol=POINT_ATOL)
        uv, z = camera.project(SMALL, pose, points)
        np.testing.assert_allclose(uv, pix[:, :2], atol=UV_ATOL)
        np.testing.assert_allclose(z, depth.reshape(-1), atol=POINT_ATOL)


def test_bad_depths_are_dropped_and_stay_finite():
    config = CameraConfig(intrinsics=SMALL)
    depth = np.full(SMALL.shape, 1.0, np.float32)
    bad = {(0, 0): np.nan, (1, 2): np.inf, (2, 3): -np.inf, (3, 4): 0.0, (4, 5): -1.0,
           (5, 6): config.max_depth_m * 2, (6, 7): config.min_depth_m / 2}
    for (r, c), value in bad.items():
        depth[r, c] = value
    points, mask = camera.unproject(config, camera.identity_pose(), jnp.asarray(depth))
    mask = np.asarray(mask).reshape(SMALL.shape)
    assert np.isfinite(np.asarray(points)).all()
    assert mask.sum() == mask.size - len(bad)
    for r, c in bad:
        assert not mask[r, c]


def test_look_at_centres_the_target_and_is_orthonormal():
    rng = np.random.default_rng(1)
    for _ in range(5):
        eye = rng.uniform(-1, 1, 3) + [0, 0, 1.5]
        target = rng.uniform(-0.2, 0.2, 3)
        pose = camera.look_at(eye, target)
        r = np.asarray(pose.rotation)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-5)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-5)
        uv, z = camera.project(SMALL, pose, jnp.asarray(target, jnp.float32)[None])
        np.testing.assert_allclose(uv[0], [SMALL.cx, SMALL.cy], atol=1e-3)
        assert float(z[0]) == pytest.approx(np.linalg.norm(eye - target), rel=1e-5)
        # z up in the world appears up (negative image y) in the image.
        assert r[2, 1] < 0


def test_camera_info_dicts():
    ros1 = {"K": [600.0, 0, 319.5, 0, 601.0, 239.5, 0, 0, 1], "width": 640, "height": 480}
    ros2 = {"k": np.array(ros1["K"]).reshape(3, 3).tolist(), "width": 640, "height": 480}
    realsense = {"fx": 600.0, "fy": 601.0, "ppx": 319.5, "ppy": 239.5, "width": 640, "height": 480}
    expected = Intrinsics(600.0, 601.0, 319.5, 239.5, 640, 480)
    for info in (ros1, ros2, realsense):
        assert camera.intrinsics_from_camera_info(info) == expected
    with pytest.raises(CameraError, match="width"):
        camera.intrinsics_from_camera_info({"K": ros1["K"]})
    with pytest.raises(CameraError, match="9 entries"):
        camera.intrinsics_from_camera_info({"K": [1, 2, 3], "width": 2, "height": 2})


def test_unit_mistakes_say_millimetres():
    with pytest.raises(CameraError, match="millimetres"):
        CameraConfig(max_depth_m=4000.0)
    config = CameraConfig()
    mm_pose = camera.look_at((600.0, -500.0, 800.0), (0.0, 0.0, 150.0))
    with pytest.raises(CameraError, match="millimetres"):
        camera.check_camera(config, mm_pose)
    pose = camera.look_at((0.6, -0.5, 0.8), (0.0, 0.0, 0.15))
    camera.check_camera(config, pose, scene_points=[[0.0, 0.0, 0.15]])
    with pytest.raises(CameraError, match="outside the camera's range"):
        camera.check_camera(config, pose, scene_points=[[0.0, 0.0, -30.0]])
    with pytest.raises(CameraError, match="principal point"):
        Intrinsics(100.0, 100.0, 500.0, 20.0, 64, 48)
    with pytest.raises(CameraError, match="fx and fy"):
        Intrinsics(-1.0, 100.0, 30.0, 20.0, 64, 48)


def test_unproject_is_traceable_and_batched():
    config = CameraConfig(intrinsics=SMALL)
    rng = np.random.default_rng(2)
    poses = jax.tree.map(lambda *a: jnp.stack(a), *[_random_pose(rng) for _ in range(3)])
    depth = jnp.asarray(rng.uniform(0.5, 2.0, (3,) + SMALL.shape), jnp.float32)
    fn = jax.jit(jax.vmap(lambda p, d: camera.unproject(config, p, d)))
    batched, _ = fn(poses, depth)
    for i in range(3):
        pose = jax.tree.map(lambda a: a[i], poses)
        single, _ = camera.unproject(config, pose, depth[i])
        np.testing.assert_allclose(batched[i], single, atol=1e-6)
    assert isinstance(poses, CameraPose)
