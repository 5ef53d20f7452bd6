"""Tests of vhr_jax.sense.rgbd: files, HSV segmentation, and rendered RGB-D == the direct path."""

import colorsys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sense import camera, observe, raycast, rgbd
from vhr_jax.sense.camera import CameraError, Intrinsics
from vhr_jax.sense.observation import PointKind
from vhr_jax.sense.observe import SenseConfig
from vhr_jax.sim import validation
from vhr_jax.sim.colliders import GeomType

SMALL = Intrinsics(100.0, 100.0, 39.5, 29.5, 80, 60)
CAMERA_INFO = {"K": list(SMALL.matrix.reshape(-1)), "width": 80, "height": 60,
               "D": [0.0] * 5, "distortion_model": "plumb_bob"}
VOXEL = 0.0156
GRIP = np.array([0.0, 0.0, 0.3], np.float32)
VEL = np.array([0.0, 0.1, 0.0], np.float32)


def _png_with_filters(array, filters):
    """PNG bytes of (H, W[, C]) uint8 data with the given filter type per row (test encoder)."""
    import struct
    import zlib

    a = np.asarray(array, np.uint8)
    h = a.shape[0]
    channels = 1 if a.ndim == 2 else a.shape[2]
    rows = a.reshape(h, -1).astype(np.int64)
    bpp = channels
    out = bytearray()
    prev = np.zeros(rows.shape[1], np.int64)
    for r in range(h):
        f = filters[r % len(filters)]
        x = rows[r]
        left = np.concatenate([np.zeros(bpp, np.int64), x[:-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), prev[:-bpp]])
        if f == 0:
            y = x
        elif f == 1:
            y = x - left
        elif f == 2:
            y = x - prev
        elif f == 3:
            y = x - (left + prev) // 2
        else:
            p = left + prev - upleft
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - upleft)
            y = x - np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
        out += bytes([f]) + bytes((y % 256).astype(np.uint8))
        prev = x

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    colour_type = {1: 0, 3: 2, 4: 6}[channels]
    ihdr = struct.pack(">IIBBBBB", a.shape[1], h, 8, colour_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(out))) + chunk(b"IEND", b"")


def test_png_round_trips_and_all_row_filters():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (5, 6), dtype=np.uint16)
    np.testing.assert_array_equal(rgbd.read_png(rgbd.write_png(rgb)), rgb)
    np.testing.assert_array_equal(rgbd.read_png(rgbd.write_png(depth)), depth)
    for channels in (1, 3, 4):
        a = rng.integers(0, 256, (10, 8) + ((channels,) if channels > 1 else ()), dtype=np.uint8)
        np.testing.assert_array_equal(rgbd.read_png(_png_with_filters(a, [0, 1, 2, 3, 4])), a)


def test_hsv_matches_colorsys():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    rgb[:5] = [[0, 0, 0], [255, 255, 255], [255, 0, 0], [10, 10, 10], [0, 0, 255]]
    hsv = np.asarray(jax.jit(rgbd.rgb_to_hsv)(rgb))
    expected = np.array([colorsys.rgb_to_hsv(*(c / 255.0)) for c in rgb])
    np.testing.assert_allclose(hsv[:, 0], expected[:, 0] * 360 % 360, atol=1e-3)
    np.testing.assert_allclose(hsv[:, 1:], expected[:, 1:], atol=1e-6)
    wrap = rgbd.HsvRange(hue_deg=(350.0, 10.0), saturation=(0.5, 1.0))
    inside = np.asarray(wrap.contains(jnp.asarray([[355.0, 0.9, 0.5], [5.0, 0.9, 0.5], [20.0, 0.9, 0.5],
                                                     [0.0, 0.1, 0.5]])))
    np.testing.assert_array_equal(inside, [True, True, False, False])


def _scene():
    colliders = validation.colliders_of([
        (GeomType.PLANE, (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
        (GeomType.CAPSULE, (0.0, 0.0, 0.08), (0.06, 0.15, 0.0)),
    ], rotations=[np.eye(3), np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])])
    cloth = validation.flat_cloth(8, 0.22, 0.0)
    x = np.asarray(cloth.rest_positions, np.float64)
    x[:, 2] = 0.08 + np.sqrt(np.maximum(0.065**2 - x[:, 1] ** 2, 0.0)) - 0.3 * np.maximum(np.abs(x[:, 1]) - 0.065, 0)
    pose = camera.look_at((0.35, -0.45, 0.55), (0.0, 0.0, 0.08))
    return colliders, x.astype(np.float32), np.asarray(cloth.faces), pose


@pytest.fixture(scope="module")
def rendered():
    colliders, x, faces, pose = _scene()
    config = SenseConfig(camera=rgbd.camera_config_from_info(CAMERA_INFO, raster_window_px=16),
                         object_voxel_capacity=512, cloth_voxel_capacity=512, capacity=1024)

    @jax.jit
    def direct(pose, x):
        image = raycast.render_geoms(config.camera, pose, colliders)
        objects = observe.object_cloud(config, pose, image)
        frame = raycast.render_frame(config.camera, pose, image, x, faces)
        obs, info = observe.observe(config, pose, image, objects, x, faces, GRIP, VEL)
        return image, raycast.colour(image), frame, raycast.colour(frame), obs, info

    return config, pose, direct(pose, x)


@pytest.fixture(scope="module")
def rgbd_path(rendered):
    config, pose, _ = rendered

    @jax.jit
    def run(object_depth, object_rgb, depth, rgb):
        objects = rgbd.object_cloud_rgbd(config, pose, object_depth, object_rgb)
        return rgbd.observe_rgbd(config, pose, objects, depth, rgb, GRIP, VEL)

    return run


def test_rgbd_float_depth_equals_direct_path(rendered, rgbd_path, tmp_path):
    config, pose, (image, image_rgb, frame, frame_rgb, obs, info) = rendered
    assert int(info.object_kept) > 10 and int(info.cloth_count) > 30
    # Through files: float metres as .npy, colour as PNG.
    np.save(tmp_path / "object_depth.npy", np.asarray(image.depth))
    np.save(tmp_path / "depth.npy", np.asarray(frame.depth))
    (tmp_path / "object.png").write_bytes(rgbd.write_png(np.asarray(image_rgb)))
    (tmp_path / "rgb.png").write_bytes(rgbd.write_png(np.asarray(frame_rgb)))
    loaded = [rgbd.load_depth(tmp_path / "object_depth.npy"), rgbd.load_rgb(tmp_path / "object.png"),
              rgbd.load_depth(tmp_path / "depth.npy"), rgbd.load_rgb(tmp_path / "rgb.png")]
    obs_rgbd, info_rgbd = rgbd_path(*loaded)
    # Colour thresholds recover the rendered segments exactly.
    np.testing.assert_array_equal(np.asarray(rgbd.segment_rgb(frame_rgb))[np.asarray(frame.depth) > 0],
                                  np.asarray(frame.segment)[np.asarray(frame.depth) > 0])
    np.testing.assert_array_equal(np.asarray(obs_rgbd.kind), np.asarray(obs.kind))
    np.testing.assert_array_equal(np.asarray(obs_rgbd.mask), np.asarray(obs.mask))
    np.testing.assert_allclose(np.asarray(obs_rgbd.points), np.asarray(obs.points), atol=1e-6)
    np.testing.assert_allclose(np.asarray(obs_rgbd.gripper_velocity), VEL)


def test_rgbd_millimetre_png_matches_up_to_quantisation(rendered, rgbd_path, tmp_path):
    config, pose, (image, image_rgb, frame, frame_rgb, obs, info) = rendered
    mm = lambda d: np.round(np.asarray(d) * 1000).astype(np.uint16)
    (tmp_path / "object_depth.png").write_bytes(rgbd.write_png(mm(image.depth)))
    (tmp_path / "depth.png").write_bytes(rgbd.write_png(mm(frame.depth)))
    obs_mm, info_mm = rgbd_path(rgbd.load_depth(tmp_path / "object_depth.png"), np.asarray(image_rgb),
                                rgbd.load_depth(tmp_path / "depth.png"), np.asarray(frame_rgb))
    for kind in (PointKind.OBJECT, PointKind.CLOTH, PointKind.GRIPPER):
        a = np.asarray(obs.points)[np.asarray(obs.is_kind(kind))]
        b = np.asarray(obs_mm.points)[np.asarray(obs_mm.is_kind(kind))]
        assert abs(len(a) - len(b)) <= max(2, 0.05 * len(a)), kind
        nearest = np.linalg.norm(b[:, None] - a[None], axis=-1).min(axis=1)
        assert np.median(nearest) < 1e-3 and nearest.max() < VOXEL, kind


def test_non_finite_depth_pixels_are_dropped(rendered, rgbd_path):
    config, pose, (image, image_rgb, frame, frame_rgb, obs, info) = rendered
    rng = np.random.default_rng(2)
    depth = np.asarray(frame.depth).copy()
    cloth_pixels = np.flatnonzero((np.asarray(frame.segment) == PointKind.CLOTH).reshape(-1))
    bad = rng.choice(cloth_pixels, 30, replace=False)
    zeroed = depth.copy().reshape(-1)
    zeroed[bad] = 0.0
    dirty = depth.copy().reshape(-1)
    dirty[bad[:10]], dirty[bad[10:20]], dirty[bad[20:]] = np.nan, np.inf, -np.inf
    shape = depth.shape
    clean_obs, _ = rgbd_path(image.depth, image_rgb, zeroed.reshape(shape), frame_rgb)
    dirty_obs, _ = rgbd_path(image.depth, image_rgb, dirty.reshape(shape), frame_rgb)
    assert np.isfinite(np.asarray(dirty_obs.points)).all()
    np.testing.assert_array_equal(np.asarray(dirty_obs.points), np.asarray(clean_obs.points))
    np.testing.assert_array_equal(np.asarray(dirty_obs.kind), np.asarray(clean_obs.kind))


def test_millimetre_looking_depth_and_bad_shapes_raise():
    with pytest.raises(CameraError, match="millimetres"):
        rgbd.load_depth(np.full((4, 4), 800.0, np.float32))
    metres = rgbd.load_depth(np.full((4, 4), 800, np.uint16))
    np.testing.assert_allclose(metres, 0.8, rtol=1e-6)
    with pytest.raises(CameraError, match=r"\(H, W\)"):
        rgbd.load_depth(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(CameraError, match="differ in size"):
        rgbd.sensed_image(np.zeros((4, 4), np.float32), np.zeros((5, 4, 3), np.uint8))
