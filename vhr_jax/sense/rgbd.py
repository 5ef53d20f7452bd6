"""Real RGB-D input: depth + colour + intrinsics -> segmented by HSV thresholds -> Observation.

Shape glossary: H, W image rows and columns.

A sensed frame enters the same code as a rendered one: ``sensed_image`` turns depth and colour
into a ``raycast.Image`` (segment from colour thresholds), then ``observe.object_cloud`` and
``observe.observe_image`` do the unprojection, voxel filter, crop and assembly. As in the paper,
the object cloud comes from a frame taken before the cloth occludes the object.

Depth arrives in metres (float) or as 16-bit integers with a scale (RealSense: 1 unit = 1 mm,
scale 0.001 m). Zero, NaN and inf depths are no return: they never become points. Points are in
the frame of the given ``CameraPose`` (the camera frame with ``camera.identity_pose()``); the
gripper point must be given in the same frame.

File input: NumPy ``.npy`` and PNG (8 / 16-bit grey, RGB, RGBA; a small built-in decoder, so no
imaging library is needed). Traceable parts (``rgb_to_hsv``, ``segment_rgb``, ``sensed_image``,
``observe_rgbd``) run under jit and vmap; loaders run on the host.
"""

from __future__ import annotations

import dataclasses
import io
import os
import struct as struct_lib
import zlib
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.sense import camera as camera_lib
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import raycast
from vhr_jax.sense.camera import CameraConfig, CameraError, CameraPose
from vhr_jax.sense.observation import PointKind
from vhr_jax.sense.voxel import VoxelCloud

#: Metres per unit of 16-bit RealSense depth (its default depth scale).
REALSENSE_DEPTH_SCALE_M = 0.001
#: Full hue circle [deg].
HUE_CIRCLE_DEG = 360.0

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG colour types -> channels.
_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}


# ----------------------------------------------------------------------------------------------
# Colour segmentation (traceable).


@dataclasses.dataclass(frozen=True)
class HsvRange:
    """An HSV box: hue [deg] (wraps around when lo > hi), saturation and value in [0, 1]."""

    hue_deg: tuple[float, float]
    saturation: tuple[float, float] = (0.3, 1.0)
    value: tuple[float, float] = (0.1, 1.0)

    def __post_init__(self):
        for name, (lo, hi), top in (("hue_deg", self.hue_deg, HUE_CIRCLE_DEG),
                                    ("saturation", self.saturation, 1.0),
                                    ("value", self.value, 1.0)):
            if not (0 <= lo <= top and 0 <= hi <= top):
                raise ValueError(f"HsvRange.{name} = {(lo, hi)} must lie in [0, {top}]")
            if name != "hue_deg" and lo > hi:
                raise ValueError(f"HsvRange.{name} = {(lo, hi)} needs lo <= hi")

    def contains(self, hsv) -> jax.Array:
        """(H, W) bool for an (H, W, 3) HSV image."""
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        lo, hi = self.hue_deg
        hue_ok = ((h >= lo) & (h <= hi)) if lo <= hi else ((h >= lo) | (h <= hi))
        return (hue_ok & (s >= self.saturation[0]) & (s <= self.saturation[1])
                & (v >= self.value[0]) & (v <= self.value[1]))


@dataclasses.dataclass(frozen=True)
class ColourSegmentation:
    """Which colours are cloth and which are the object (cloth wins where both match).

    The defaults match ``raycast``'s render colours (blue cloth, orange object); for a real
    scene, measure the cloth's and object's hues and set the ranges.
    """

    cloth: HsvRange = HsvRange(hue_deg=(200.0, 250.0))
    object: HsvRange = HsvRange(hue_deg=(10.0, 50.0))


def rgb_to_hsv(rgb) -> jax.Array:
    """(..., 3) RGB (uint8 0..255 or float 0..1) -> (..., 3) hue [deg], saturation, value."""
    rgb = jnp.asarray(rgb)
    x = rgb.astype(jnp.float32) / 255.0 if jnp.issubdtype(rgb.dtype, jnp.integer) else rgb.astype(jnp.float32)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    v = jnp.max(x, axis=-1)
    c = v - jnp.min(x, axis=-1)
    s = jnp.where(v > 0, c / jnp.where(v > 0, v, 1.0), 0.0)
    safe_c = jnp.where(c > 0, c, 1.0)
    h = jnp.where(v == r, ((g - b) / safe_c) % 6.0,
                  jnp.where(v == g, (b - r) / safe_c + 2.0, (r - g) / safe_c + 4.0))
    h = jnp.where(c > 0, 60.0 * h, 0.0) % HUE_CIRCLE_DEG
    return jnp.stack([h, s, v], axis=-1)


def segment_rgb(rgb, segmentation: ColourSegmentation = ColourSegmentation()) -> jax.Array:
    """(H, W) int32 segment (``PointKind.CLOTH`` / ``OBJECT`` / ``raycast.BACKGROUND``)."""
    hsv = rgb_to_hsv(rgb)
    cloth = segmentation.cloth.contains(hsv)
    obj = segmentation.object.contains(hsv)
    return jnp.where(cloth, int(PointKind.CLOTH),
                     jnp.where(obj, int(PointKind.OBJECT), raycast.BACKGROUND)).astype(jnp.int32)


def depth_to_metres(depth, depth_scale: float | None = None) -> jax.Array:
    """Depth in metres: integer depth times ``depth_scale`` (default 1 mm), floats as they are."""
    depth = jnp.asarray(depth)
    if jnp.issubdtype(depth.dtype, jnp.integer):
        scale = REALSENSE_DEPTH_SCALE_M if depth_scale is None else depth_scale
        return depth.astype(jnp.float32) * scale
    d = depth.astype(jnp.float32)
    return d if depth_scale is None else d * depth_scale


def sensed_image(depth, rgb, segmentation: ColourSegmentation = ColourSegmentation(),
                 depth_scale: float | None = None) -> raycast.Image:
    """An ``Image`` from sensor data: depth [m] (non-finite -> 0), segment from colour.

    Args:
      depth: (H, W) float metres or integer units of ``depth_scale`` [m].
      rgb: (H, W, 3) uint8 (or float in [0, 1]) colour aligned with the depth.
      segmentation: HSV ranges of cloth and object.
    """
    d = depth_to_metres(depth, depth_scale)
    if d.shape != rgb.shape[:2]:
        raise CameraError(f"depth {d.shape} and colour {rgb.shape[:2]} images differ in size")
    d = jnp.where(jnp.isfinite(d) & (d > 0), d, 0.0)
    segment = jnp.where(d > 0, segment_rgb(rgb, segmentation), raycast.BACKGROUND)
    return raycast.Image(
        depth=d,
        segment=segment.astype(jnp.int32),
        geom=jnp.full(d.shape, -1, jnp.int32),
        shade=jnp.zeros(d.shape, jnp.float32),
        raster_overflow=jnp.zeros((), jnp.int32),
    )


def object_cloud_rgbd(config: observe_lib.SenseConfig, pose: CameraPose, depth, rgb,
                      segmentation: ColourSegmentation = ColourSegmentation(),
                      depth_scale: float | None = None) -> VoxelCloud:
    """P_O from a frame of the object before the cloth covers it."""
    return observe_lib.object_cloud(config, pose, sensed_image(depth, rgb, segmentation, depth_scale))


def observe_rgbd(config: observe_lib.SenseConfig, pose: CameraPose, objects: VoxelCloud, depth,
                 rgb, gripper, gripper_velocity,
                 segmentation: ColourSegmentation = ColourSegmentation(),
                 depth_scale: float | None = None):
    """Observation of one sensed frame, through the same filter and crop as simulated frames.

    Args:
      config: observation settings (its camera's intrinsics must match the images).
      pose: camera pose (``camera.identity_pose()`` for camera-frame points).
      objects: ``object_cloud_rgbd`` of the scene.
      depth: (H, W) depth; rgb: (H, W, 3) colour.
      gripper: (3,) gripper point in the pose's frame [m]; gripper_velocity: (3,) [m/s].

    Returns:
      (Observation, ObservationInfo).
    """
    image = sensed_image(depth, rgb, segmentation, depth_scale)
    return observe_lib.observe_image(config, pose, objects, image, gripper, gripper_velocity)


def camera_config_from_info(info: Mapping, **kwargs) -> CameraConfig:
    """A ``CameraConfig`` from a camera-info dict (see ``camera.intrinsics_from_camera_info``)."""
    return CameraConfig(intrinsics=camera_lib.intrinsics_from_camera_info(info), **kwargs)


# ----------------------------------------------------------------------------------------------
# Host-side loading.


def check_depth_units(depth_m, max_depth_m: float = camera_lib.MAX_PLAUSIBLE_DEPTH_M) -> None:
    """Raises ``CameraError`` if a metre depth image looks like millimetres (median > 20 m)."""
    d = np.asarray(depth_m, np.float64)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size and float(np.median(valid)) > max_depth_m:
        raise CameraError(
            f"median depth is {float(np.median(valid)):g} m, above {max_depth_m:g} m: this looks "
            "like millimetres; pass integer depth with depth_scale=0.001, or divide by 1000"
        )


def load_depth(source, depth_scale: float | None = None) -> np.ndarray:
    """Reads a depth image (``.npy`` or 16-bit ``.png`` file, bytes, or an array) in metres.

    Integer data is multiplied by ``depth_scale`` (default 0.001 m, RealSense millimetres);
    float data is taken as metres (times ``depth_scale`` if given). Non-finite values are kept
    (they are no return downstream). Raises ``CameraError`` on a millimetre-looking result.
    """
    raw = _load_array(source)
    if raw.ndim != 2:
        raise CameraError(f"depth image must be (H, W), got shape {raw.shape}")
    if np.issubdtype(raw.dtype, np.integer):
        scale = REALSENSE_DEPTH_SCALE_M if depth_scale is None else depth_scale
        depth = raw.astype(np.float32) * np.float32(scale)
    else:
        depth = raw.astype(np.float32) * np.float32(1.0 if depth_scale is None else depth_scale)
    check_depth_units(depth)
    return depth


def load_rgb(source) -> np.ndarray:
    """Reads a colour image (``.npy`` / ``.png`` file, bytes, or an array) as (H, W, 3) uint8."""
    rgb = _load_array(source)
    if rgb.ndim != 3 or rgb.shape[-1] not in (3, 4):
        raise CameraError(f"colour image must be (H, W, 3) or (H, W, 4), got shape {rgb.shape}")
    if rgb.dtype == np.uint16:
        rgb = (rgb >> 8).astype(np.uint8)
    return np.ascontiguousarray(rgb[..., :3].astype(np.uint8))


def _load_array(source) -> np.ndarray:
    if isinstance(source, np.ndarray):
        return source
    if isinstance(source, (bytes, bytearray)):
        data = bytes(source)
        return read_png(data) if data.startswith(_PNG_SIGNATURE) else np.load(io.BytesIO(data))
    path = os.fspath(source)
    with open(path, "rb") as handle:
        data = handle.read()
    if data.startswith(_PNG_SIGNATURE):
        return read_png(data)
    if path.endswith(".npy") or data.startswith(b"\x93NUMPY"):
        return np.load(io.BytesIO(data))
    raise CameraError(f"{path}: not a PNG or .npy file")


def read_png(data: bytes) -> np.ndarray:
    """Decodes a non-interlaced 8/16-bit grey, grey+alpha, RGB or RGBA PNG to (H, W[, C])."""
    if not data.startswith(_PNG_SIGNATURE):
        raise CameraError("not a PNG file")
    pos, idat, header = len(_PNG_SIGNATURE), [], None
    while pos < len(data):
        (length,) = struct_lib.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct_lib.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None:
        raise CameraError("PNG has no IHDR chunk")
    width, height, bit_depth, colour_type, _, _, interlace = header
    if colour_type not in _PNG_CHANNELS or bit_depth not in (8, 16) or interlace:
        raise CameraError(
            f"unsupported PNG (colour type {colour_type}, {bit_depth} bit, interlace {interlace}); "
            "use 8/16-bit grey or RGB(A), not interlaced, or convert to .npy"
        )
    channels = _PNG_CHANNELS[colour_type]
    bpp = channels * bit_depth // 8
    stride = width * bpp
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(height, stride + 1)
    out = np.zeros((height, stride), np.uint8)
    previous = np.zeros(stride, np.uint8)
    for row in range(height):
        kind, line = raw[row, 0], raw[row, 1:]
        out[row] = previous = _unfilter(kind, line, previous, bpp)
    dtype = np.dtype(">u2") if bit_depth == 16 else np.uint8
    pixels = out.view(dtype).reshape(height, width, channels).astype(
        np.uint16 if bit_depth == 16 else np.uint8
    )
    return pixels[..., 0] if channels == 1 else pixels


def _unfilter(kind, line, previous, bpp):
    """Undoes one PNG row filter (None, Sub, Up, Average, Paeth)."""
    if kind == 0:
        return line.copy()
    if kind == 2:
        return (line.astype(np.uint16) + previous).astype(np.uint8)
    row = bytearray(line.tobytes())
    up = previous.tobytes()
    n = len(row)
    if kind == 1:
        for i in range(bpp, n):
            row[i] = (row[i] + row[i - bpp]) & 0xFF
    elif kind == 3:
        for i in range(n):
            left = row[i - bpp] if i >= bpp else 0
            row[i] = (row[i] + ((left + up[i]) >> 1)) & 0xFF
    elif kind == 4:
        for i in range(n):
            a = row[i - bpp] if i >= bpp else 0
            b = up[i]
            c = up[i - bpp] if i >= bpp else 0
            p = a + b - c
            pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
            pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
            row[i] = (row[i] + pred) & 0xFF
    else:
        raise CameraError(f"bad PNG filter type {kind}")
    return np.frombuffer(bytes(row), np.uint8)


def write_png(array) -> bytes:
    """Encodes (H, W) or (H, W, 3 | 4) uint8 / uint16 data as PNG bytes (filter None)."""
    a = np.asarray(array)
    if a.dtype not in (np.uint8, np.uint16):
        raise CameraError(f"PNG data must be uint8 or uint16, got {a.dtype}")
    channels = 1 if a.ndim == 2 else a.shape[-1]
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[channels]
    height, width = a.shape[:2]
    bit_depth = 16 if a.dtype == np.uint16 else 8
    rows = a.astype(">u2" if bit_depth == 16 else np.uint8).reshape(height, -1).view(np.uint8)
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rows], axis=1).tobytes()

    def chunk(kind, body):
        return (struct_lib.pack(">I", len(body)) + kind + body
                + struct_lib.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))

    header = struct_lib.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    return (_PNG_SIGNATURE + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))
