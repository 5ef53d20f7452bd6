"""Pinhole depth camera: intrinsics, pose, pixel rays, projection and unprojection.

Shape glossary: H image rows, W image columns, N points.

Conventions (OpenCV / ROS ``CameraInfo``): the camera frame has x right, y down, z forward;
pixel (u, v) is column u, row v, and its centre sits at integer coordinates, so the ray of pixel
(u, v) is ``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame. Images are indexed
``[v, u]`` (row-major, H x W). Depth is the camera-frame z of the surface point (what an RGB-D
sensor reports), not the distance along the ray; depth 0 means "no return", as on a RealSense.

Static (recompiles) vs dynamic: ``Intrinsics`` and ``CameraConfig`` are static (the image shape
depends on them); ``CameraPose`` is dynamic (one pose per scene, batched under vmap).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax.safe import EXACT, safe_div, safe_normalize

#: Intel RealSense D435i colour stream at 640 x 480 (the stream depth is aligned to for colour
#: segmentation): fx, fy, cx, cy [px] typical of factory calibrations; this 4:3 mode of the
#: 69 x 42 degree (16:9) sensor sees about 55 x 43 degrees.
D435I_COLOR_640X480 = (615.0, 615.0, 319.5, 239.5, 640, 480)
#: Default down-scaling of that stream: 320 x 240, a pixel of 3.3 mm at 1 m, a fifth of the
#: 1.56 cm voxel, so every voxel the camera sees holds many pixels.
DEFAULT_DOWNSCALE = 2
#: D435i depth range: its minimum depth at 640 x 480 is about 0.1 m and its useful range is a
#: few metres (Intel datasheet); returns outside are dropped.
DEFAULT_MIN_DEPTH_M = 0.1
DEFAULT_MAX_DEPTH_M = 4.0
#: Depth ranges or camera positions beyond these are not a table-top cloth scene in metres.
MAX_PLAUSIBLE_DEPTH_M = 20.0
MAX_PLAUSIBLE_CAMERA_DISTANCE_M = 10.0
#: Default side of the pixel window a cloth triangle is rasterised in (see raycast.py) [px]:
#: 5 cm at 1 m with the default intrinsics, room for cloth edges of 2 to 3 cm at half a metre.
DEFAULT_RASTER_WINDOW_PX = 16
#: Pixels per chunk when mesh geoms are ray cast (bounds the (pixels x triangles) temporaries).
DEFAULT_MESH_PIXEL_CHUNK = 4096
_MM_HINT = "this looks like millimetres: lengths are in metres"


class CameraError(ValueError):
    """Implausible camera settings or pose (usually a unit mistake)."""


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (static: the image shape depends on them).

    Attributes:
      fx, fy: focal lengths [px]. cx, cy: principal point [px] (pixel centres at integers).
      width, height: image size W, H [px].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        errors = []
        if not (self.fx > 0 and self.fy > 0):
            errors.append(f"fx and fy must be > 0 px, got {self.fx}, {self.fy}")
        if not (int(self.width) >= 1 and int(self.height) >= 1):
            errors.append(f"width and height must be >= 1 px, got {self.width}, {self.height}")
        if not (-1 <= self.cx <= self.width and -1 <= self.cy <= self.height):
            errors.append(
                f"principal point ({self.cx}, {self.cy}) px lies outside the {self.width} x "
                f"{self.height} image"
            )
        if errors:
            raise CameraError("invalid Intrinsics: " + "; ".join(errors))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.height, self.width

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``1 / factor`` (pixel centres kept consistent)."""
        return Intrinsics(
            fx=self.fx / factor,
            fy=self.fy / factor,
            cx=(self.cx + 0.5) / factor - 0.5,
            cy=(self.cy + 0.5) / factor - 0.5,
            width=int(round(self.width / factor)),
            height=int(round(self.height / factor)),
        )

    def pixel_footprint_m(self, depth_m: float) -> float:
        """Side of one pixel on a fronto-parallel surface at ``depth_m`` [m]."""
        return depth_m / min(self.fx, self.fy)


def d435i_intrinsics(downscale: float = DEFAULT_DOWNSCALE) -> Intrinsics:
    """RealSense D435i colour-aligned intrinsics, reduced by ``downscale`` (2: 320 x 240)."""
    return Intrinsics(*D435I_COLOR_640X480).scaled(downscale)


def intrinsics_from_camera_info(info: Mapping) -> Intrinsics:
    """Intrinsics from a camera-info style dict (ROS ``sensor_msgs/CameraInfo`` and alikes).

    Accepts ``K`` or ``k`` (9 numbers, row-major, or a 3 x 3 nested list) with ``width`` and
    ``height``; or explicit ``fx``, ``fy``, ``cx``, ``cy`` (also ``ppx`` / ``ppy`` as in
    pyrealsense2) with ``width`` and ``height``. Distortion is ignored (RealSense colour and
    aligned depth streams are rectified).
    """
    keys = {str(k).lower(): v for k, v in info.items()}
    missing = [k for k in ("width", "height") if k not in keys]
    if missing:
        raise CameraError(f"camera info lacks {missing}; it has {sorted(keys)}")
    if "k" in keys:
        k = np.asarray(keys["k"], dtype=np.float64).reshape(-1)
        if k.size != 9:
            raise CameraError(f"camera info K must have 9 entries, got {k.size}")
        fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    else:
        try:
            fx, fy = keys["fx"], keys["fy"]
            cx, cy = keys.get("cx", keys.get("ppx")), keys.get("cy", keys.get("ppy"))
        except KeyError as error:
            raise CameraError(f"camera info needs K or fx/fy/cx/cy; it has {sorted(keys)}") from error
        if cx is None or cy is None:
            raise CameraError(f"camera info needs cx/cy (or ppx/ppy); it has {sorted(keys)}")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), int(keys["width"]), int(keys["height"]))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera settings.

    Attributes:
      intrinsics: the pinhole model (default: D435i at 320 x 240).
      min_depth_m, max_depth_m: returns outside [min, max] are dropped (no return) [m].
      raster_window_px: side of the pixel window each cloth triangle is rasterised in; a
        triangle whose on-screen bounding box is larger is counted in ``raster_overflow``.
      mesh_pixel_chunk: pixels ray cast at once against mesh triangles.
      raster_pair_capacity: None to test every triangle against its whole K x K window (F K^2
        ray-triangle tests); else R, the (triangle, pixel) pairs inside the triangles' clipped
        bounding boxes packed into R slots (a dressing cloth fills a tenth of its windows).
        Pairs past R are not tested and counted in ``Image.raster_pair_count`` (R is exceeded
        when that count is above it; the frame is then flagged as overflowing).
    """

    intrinsics: Intrinsics = dataclasses.field(default_factory=d435i_intrinsics)
    min_depth_m: float = DEFAULT_MIN_DEPTH_M
    max_depth_m: float = DEFAULT_MAX_DEPTH_M
    raster_window_px: int = DEFAULT_RASTER_WINDOW_PX
    mesh_pixel_chunk: int = DEFAULT_MESH_PIXEL_CHUNK
    raster_pair_capacity: int | None = None

    def __post_init__(self):
        errors = []
        if not 0 < self.min_depth_m < self.max_depth_m:
            errors.append(
                f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}"
            )
        if self.max_depth_m > MAX_PLAUSIBLE_DEPTH_M:
            errors.append(
                f"max_depth_m = {self.max_depth_m:g} exceeds {MAX_PLAUSIBLE_DEPTH_M:g} m; {_MM_HINT}"
            )
        if self.raster_window_px < 1 or self.mesh_pixel_chunk < 1:
            errors.append(
                f"raster_window_px and mesh_pixel_chunk must be >= 1, got "
                f"{self.raster_window_px}, {self.mesh_pixel_chunk}"
            )
        if self.raster_pair_capacity is not None and self.raster_pair_capacity < 1:
            errors.append(f"raster_pair_capacity must be None or >= 1, got {self.raster_pair_capacity}")
        if errors:
            raise CameraError("invalid CameraConfig: " + "; ".join(errors))


@struct.dataclass
class CameraPose:
    """Where the camera is (dynamic: one per scene).

    Attributes:
      position: (3,) optical centre in the world [m].
      rotation: (3, 3) camera-to-world rotation; its columns are the camera's x (right),
        y (down) and z (forward) axes in world coordinates.
    """

    position: jax.Array
    rotation: jax.Array


def identity_pose() -> CameraPose:
    """The camera frame as the world frame (points of an RGB-D path without extrinsics)."""
    return CameraPose(position=jnp.zeros(3, jnp.float32), rotation=jnp.eye(3, dtype=jnp.float32))


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> CameraPose:
    """A pose at ``eye`` looking at ``target`` with image-up along ``up`` (traceable).

    Args:
      eye: (3,) camera position [m]. target: (3,) point on the optical axis [m].
      up: (3,) world direction that appears up in the image (must not be parallel to the view).
    """
    eye = jnp.asarray(eye, jnp.float32)
    forward = safe_normalize(jnp.asarray(target, jnp.float32) - eye)
    up = jnp.asarray(up, jnp.float32)
    right = safe_normalize(jnp.cross(forward, up))
    down = jnp.cross(forward, right)
    return CameraPose(position=eye, rotation=jnp.stack([right, down, forward], axis=1))


def check_camera(config: CameraConfig, pose: CameraPose, scene_points=None) -> None:
    """Host-side plausibility check of a concrete pose; raises ``CameraError``.

    Args:
      config: the camera settings.
      pose: a concrete (possibly batched) pose.
      scene_points: optional (..., 3) points the camera should see [m] (e.g. the object
        centre); each must lie within the depth range in front of the camera.
    """
    position = np.asarray(pose.position, np.float64)
    rotation = np.asarray(pose.rotation, np.float64)
    if not (np.isfinite(position).all() and np.isfinite(rotation).all()):
        raise CameraError("camera pose is not finite")
    distance = float(np.max(np.linalg.norm(position.reshape(-1, 3), axis=-1)))
    if distance > MAX_PLAUSIBLE_CAMERA_DISTANCE_M:
        raise CameraError(
            f"camera position is {distance:g} m from the origin (limit "
            f"{MAX_PLAUSIBLE_CAMERA_DISTANCE_M:g} m); {_MM_HINT}"
        )
    r = rotation.reshape(-1, 3, 3)
    orthonormal_error = float(np.max(np.abs(np.einsum("bji,bjk->bik", r, r) - np.eye(3))))
    if orthonormal_error > 1e-3:
        raise CameraError(f"camera rotation is not orthonormal (|R^T R - I| = {orthonormal_error:.2g})")
    if scene_points is not None:
        pts = np.asarray(scene_points, np.float64).reshape(-1, 3)
        depth = np.einsum("bij,bi->bj", r, pts - position.reshape(-1, 3))[:, 2]
        bad = (depth < config.min_depth_m) | (depth > config.max_depth_m)
        if bad.any():
            value = float(depth[np.argmax(bad)])
            hint = f"; {_MM_HINT}" if value > MAX_PLAUSIBLE_DEPTH_M else ""
            raise CameraError(
                f"a scene point lies at depth {value:g} m, outside the camera's range "
                f"[{config.min_depth_m:g}, {config.max_depth_m:g}] m{hint}"
            )


# ----------------------------------------------------------------------------------------------
# Traceable geometry.


def pixel_grid(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) column and row coordinates u, v of every pixel centre (static NumPy)."""
    v, u = np.meshgrid(np.arange(intrinsics.height), np.arange(intrinsics.width), indexing="ij")
    return u.astype(np.float32), v.astype(np.float32)


def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera-frame ray of each pixel, scaled to z = 1 (t along it is depth)."""
    u, v = pixel_grid(intrinsics)
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


def world_rays(intrinsics: Intrinsics, pose: CameraPose) -> tuple[jax.Array, jax.Array]:
    """Unit world-frame ray directions of all pixels and the depth per unit ray length.

    Returns:
      directions: (H * W, 3) unit directions, row-major pixel order.
      depth_per_length: (H * W,) camera-frame z per metre along the ray (> 0).
    """
    rays = camera_rays(intrinsics).reshape(-1, 3)
    length = np.linalg.norm(rays, axis=-1)
    directions = jnp.einsum("ij,nj->ni", pose.rotation, rays / length[:, None], precision=EXACT)
    return directions, jnp.asarray(1.0 / length)


def to_camera(pose: CameraPose, points: jax.Array) -> jax.Array:
    """(..., 3) world points -> camera frame [m]."""
    return jnp.einsum("...j,jk->...k", points - pose.position, pose.rotation, precision=EXACT)


def to_world(pose: CameraPose, points: jax.Array) -> jax.Array:
    """(..., 3) camera-frame points -> world [m]."""
    return jnp.einsum("ij,...j->...i", pose.rotation, points, precision=EXACT) + pose.position


def project(intrinsics: Intrinsics, pose: CameraPose, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World points to pixel coordinates and depth.

    Args:
      points: (N, 3) world positions [m].

    Returns:
      uv: (N, 2) pixel coordinates (column, row) [px]; meaningful where depth > 0.
      depth: (N,) camera-frame z [m] (<= 0 behind the camera).
    """
    pc = to_camera(pose, points)
    z = pc[..., 2]
    u = intrinsics.fx * safe_div(pc[..., 0], z) + intrinsics.cx
    v = intrinsics.fy * safe_div(pc[..., 1], z) + intrinsics.cy
    return jnp.stack([u, v], axis=-1), z


def valid_depth(config: CameraConfig, depth: jax.Array) -> jax.Array:
    """Bool mask of depths that are finite returns within the camera's range."""
    return jnp.isfinite(depth) & (depth >= config.min_depth_m) & (depth <= config.max_depth_m)


def unproject(config: CameraConfig, pose: CameraPose, depth: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Depth image to world points, one per pixel (row-major), with a validity mask.

    Non-finite, zero and out-of-range depths are invalid; their points are zeros (finite).

    Args:
      config: camera settings (intrinsics and depth range).
      pose: camera pose.
      depth: (H, W) depth [m].

    Returns:
      points: (H * W, 3) world positions [m]; mask: (H * W,) bool.
    """
    intr = config.intrinsics
    if depth.shape != intr.shape:
        raise CameraError(f"depth image has shape {depth.shape}, the intrinsics say {intr.shape}")
    d = depth.reshape(-1)
    mask = valid_depth(config, d)
    d = jnp.where(mask, d, 0.0)
    pc = jnp.asarray(camera_rays(intr).reshape(-1, 3)) * d[:, None]
    points = jnp.where(mask[:, None], to_world(pose, pc), 0.0)
    return points, mask


def horizontal_fov_deg(intrinsics: Intrinsics) -> float:
    """Horizontal field of view [deg]."""
    return math.degrees(2.0 * math.atan(0.5 * intrinsics.width / intrinsics.fx))
