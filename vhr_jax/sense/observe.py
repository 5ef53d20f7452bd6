"""From a scene (or a sensed RGB-D frame) to the model's ``Observation``: segment, filter, crop.

Shape glossary: H, W image rows and columns, Q = H * W pixels, P particles, F faces,
C_O object voxel capacity, C_C cloth voxel capacity, N observation capacity.

The VHR paper's input (Sec. III-C): the object cloud P_O is unprojected from a depth render of
the object alone (the object is static and observed before the cloth occludes it), the cloth
cloud P_C from each frame; both are voxel filtered (1.56 cm centroids); object points farther
than tau = 6.25 cm from every cloth point are removed; the gripper point is added. The result is
one padded ``Observation`` per frame, laid out as [gripper, kept object points, cloth points],
each group compacted in order and the rest masked.

Capacities are static (``SenseConfig``). Inside jit nothing raises: past a capacity an evenly
spread deterministic subsample is kept (every (count / capacity)-th voxel in the filter's
order; every (count / room)-th point over the object and cloth points of the layout above) and
the frame's ``Observation.overflow`` is set; ``ObservationInfo`` carries the true counts and
``check_observation_info`` raises on the host naming the count and the capacity.

The paper's ``-particle`` variant (ground-truth cloth particles in place of the cloth cloud) is
``SenseConfig(cloth_source="particles")``: the particles are used as they are (not rendered,
not voxel filtered); everything else is the same code.

Gradients: depth renders stop gradients (see raycast.py); the filter's centroids and the crop's
kept positions are differentiable in the points they are made of.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax.sense import camera as camera_lib
from vhr_jax.sense import raycast
from vhr_jax.sense import voxel as voxel_lib
from vhr_jax.sense.camera import CameraConfig, CameraPose
from vhr_jax.sense.observation import Observation, PointKind
from vhr_jax.sense.voxel import (PAPER_VOXEL_SIZE_M, CapacityError, VoxelCloud, compact_points,
                                 voxel_filter)

#: The VHR paper's crop radius tau [m].
PAPER_CROP_RADIUS_M = 0.0625
#: Lengths above these in a config are not a cloth scene in metres.
MAX_PLAUSIBLE_VOXEL_M = 0.5
MAX_PLAUSIBLE_CROP_M = 1.0

CLOTH_SOURCES = ("depth", "particles")


@dataclasses.dataclass(frozen=True)
class SenseConfig:
    """Static observation settings (a change recompiles).

    Attributes:
      camera: the depth camera.
      voxel_size_m: voxel grid filter size [m] (paper: 1.56 cm).
      crop_radius_m: tau, object points farther than this from all cloth points are cut [m].
      object_voxel_capacity: C_O, voxels of the object cloud (before the crop).
      cloth_voxel_capacity: C_C, voxels of the cloth cloud.
      capacity: N, points of the ``Observation`` (gripper + cropped object + cloth).
      cloth_source: "depth" (the rendered cloth cloud) or "particles" (ground-truth particles).
      voxel_origin: None for Open3D's cloud-relative grid, else a fixed (3,) world corner [m].
      include_gripper: add the gripper point (the paper's contact models drop it).
      cloth_pixel_capacity: None to voxel filter every pixel of the frame; else Q_C, the cloth
        pixels packed (in pixel order) into Q_C slots before the filter, whose sort then costs
        Q_C instead of Q = H * W. Past Q_C an evenly spread subsample of pixels is filtered and
        the frame's ``overflow`` is set; ``check_observation_info`` names count and capacity.
    """

    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    voxel_size_m: float = PAPER_VOXEL_SIZE_M
    crop_radius_m: float = PAPER_CROP_RADIUS_M
    object_voxel_capacity: int = 2048
    cloth_voxel_capacity: int = 4096
    capacity: int = 4096
    cloth_source: Literal["depth", "particles"] = "depth"
    voxel_origin: tuple[float, float, float] | None = None
    include_gripper: bool = True
    cloth_pixel_capacity: int | None = None

    @property
    def object_slots(self) -> int:
        """Leading observation slots that hold every object point: the gripper's and C_O."""
        return int(self.include_gripper) + self.object_voxel_capacity

    def __post_init__(self):
        errors = []
        hint = "; this looks like millimetres: lengths are in metres"
        if not 0 < self.voxel_size_m <= MAX_PLAUSIBLE_VOXEL_M:
            errors.append(f"voxel_size_m must be in (0, {MAX_PLAUSIBLE_VOXEL_M}] m, got "
                          f"{self.voxel_size_m}" + (hint if self.voxel_size_m > 1 else ""))
        if not 0 < self.crop_radius_m <= MAX_PLAUSIBLE_CROP_M:
            errors.append(f"crop_radius_m must be in (0, {MAX_PLAUSIBLE_CROP_M}] m, got "
                          f"{self.crop_radius_m}" + (hint if self.crop_radius_m > 1 else ""))
        for name in ("object_voxel_capacity", "cloth_voxel_capacity", "capacity"):
            if int(getattr(self, name)) < 1:
                errors.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.cloth_pixel_capacity is not None and int(self.cloth_pixel_capacity) < 1:
            errors.append(f"cloth_pixel_capacity must be None or >= 1, got {self.cloth_pixel_capacity}")
        if self.cloth_source not in CLOTH_SOURCES:
            errors.append(f"cloth_source must be one of {CLOTH_SOURCES}, got {self.cloth_source!r}")
        if self.voxel_origin is not None and len(self.voxel_origin) != 3:
            errors.append(f"voxel_origin must have 3 components, got {self.voxel_origin}")
        if errors:
            raise ValueError("invalid SenseConfig: " + "; ".join(errors))


def smoke_config() -> SenseConfig:
    """A CPU-sized configuration: a 64 x 48 camera and small capacities (tests, notebooks)."""
    intrinsics = camera_lib.d435i_intrinsics(10.0)
    return SenseConfig(
        camera=CameraConfig(intrinsics=intrinsics),
        object_voxel_capacity=256,
        cloth_voxel_capacity=256,
        capacity=512,
    )


@struct.dataclass
class ObservationInfo:
    """Counts behind one ``Observation`` (for capacity checks and dataset statistics).

    Attributes:
      object_count: () int32 object voxels before the crop (may exceed C_O).
      object_kept: () int32 object points kept by the crop.
      cloth_count: () int32 cloth points (voxels, may exceed C_C; or particles).
      point_count: () int32 points the observation needed (gripper + kept + cloth).
      dropped: () int32 points past the capacity N.
      object_overflow, cloth_overflow: () bool, a voxel capacity was exceeded.
      raster_overflow: () int32 cloth triangles not fully rendered.
      cloth_pixel_count: () int32 valid cloth pixels (or particles) before the filter.
      cloth_pixel_overflow: () bool, more cloth pixels than ``cloth_pixel_capacity``.
      raster_pair_count: () int32 (triangle, pixel) pairs the cloth render needed tested.
      raster_pair_overflow: () bool, more than ``camera.raster_pair_capacity`` (pairs past it
        were not tested).
    """

    object_count: jax.Array
    object_kept: jax.Array
    cloth_count: jax.Array
    point_count: jax.Array
    dropped: jax.Array
    object_overflow: jax.Array
    cloth_overflow: jax.Array
    raster_overflow: jax.Array
    cloth_pixel_count: jax.Array
    cloth_pixel_overflow: jax.Array
    raster_pair_count: jax.Array
    raster_pair_overflow: jax.Array


def check_observation_info(info: ObservationInfo, config: SenseConfig) -> None:
    """Host side: raises ``CapacityError`` naming the count and capacity of any overflow."""
    problems = []

    def worst(x):
        return int(np.max(np.asarray(x)))

    if np.any(np.asarray(info.object_overflow)):
        problems.append(f"{worst(info.object_count)} object voxels exceed object_voxel_capacity "
                        f"= {config.object_voxel_capacity}")
    if np.any(np.asarray(info.cloth_overflow)):
        problems.append(f"{worst(info.cloth_count)} cloth voxels exceed cloth_voxel_capacity = "
                        f"{config.cloth_voxel_capacity}")
    if np.any(np.asarray(info.cloth_pixel_overflow)):
        problems.append(f"{worst(info.cloth_pixel_count)} cloth pixels exceed cloth_pixel_capacity "
                        f"= {config.cloth_pixel_capacity}")
    if np.any(np.asarray(info.raster_pair_overflow)):
        problems.append(f"{worst(info.raster_pair_count)} cloth (triangle, pixel) pairs exceed "
                        f"camera.raster_pair_capacity = {config.camera.raster_pair_capacity}")
    if np.any(np.asarray(info.dropped) > 0):
        problems.append(f"{worst(info.point_count)} points exceed capacity = {config.capacity}")
    if np.any(np.asarray(info.raster_overflow) > 0):
        problems.append(
            f"{worst(info.raster_overflow)} cloth triangles were not fully rendered: larger on "
            f"screen than raster_window_px = {config.camera.raster_window_px} pixels (raise it), "
            f"a vertex nearer than min_depth_m = {config.camera.min_depth_m} m, or not finite"
        )
    if problems:
        raise CapacityError("observation overflow: " + "; ".join(problems))


def crop_near(object_points, object_mask, cloth_points, cloth_mask, radius: float) -> jax.Array:
    """(C_O,) bool: real object points closer than ``radius`` [m] to some real cloth point.

    Brute force over the C_O x C_C pairs, written as a min over cloth points (padding moved to
    infinity) of squared distances summed per component: a min-reduction of plain arithmetic
    that vectorises, where an ``any`` over a length-3 ``sum`` did not (9x faster on a CPU).
    """
    far = jnp.where(jnp.asarray(cloth_mask, bool)[:, None], cloth_points, jnp.inf)
    delta = [object_points[:, None, i] - far[None, :, i] for i in range(3)]
    d2 = delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2]  # (C_O, C_C)
    near = jnp.min(d2, axis=1, initial=jnp.inf) < radius * radius
    return jnp.asarray(object_mask, bool) & near


def assemble(object_points, object_keep, cloth_points, cloth_mask, gripper, gripper_velocity,
             *, capacity: int, include_gripper: bool = True):
    """Packs [gripper, kept object points, cloth points] into one padded ``Observation``.

    Args:
      object_points: (C_O, 3) [m]; object_keep: (C_O,) bool.
      cloth_points: (C_C, 3) [m]; cloth_mask: (C_C,) bool.
      gripper: (3,) gripper point [m]; gripper_velocity: (3,) [m/s].
      capacity: N (static).
      include_gripper: whether the gripper point is added.

    Returns:
      (Observation, point_count () int32, dropped () int32).
    """
    object_keep = jnp.asarray(object_keep, bool)
    cloth_mask = jnp.asarray(cloth_mask, bool)
    first = 1 if include_gripper else 0
    kept = jnp.sum(object_keep).astype(jnp.int32)
    cloth_count = jnp.sum(cloth_mask).astype(jnp.int32)
    # Ranks over [object, cloth]; over capacity every (count / room)-th point is kept (the first
    # of each slot), so both groups are thinned evenly instead of the cloth tail being cut.
    real = jnp.concatenate([object_keep, cloth_mask])
    rank = jnp.cumsum(real.astype(jnp.int32)) - 1
    # Dropped points get slot first + room = capacity: out of range for the scatters below.
    slot = first + voxel_lib.even_slots(rank, real, kept + cloth_count, capacity - first)
    object_slot, cloth_slot = slot[: object_keep.shape[0]], slot[object_keep.shape[0]:]
    dtype = jnp.float32
    points = jnp.zeros((capacity, 3), dtype)
    kind = jnp.full((capacity,), int(PointKind.OBJECT), jnp.int32)
    mask = jnp.zeros((capacity,), bool)
    points = points.at[object_slot].set(jnp.asarray(object_points, dtype), mode="drop")
    mask = mask.at[object_slot].set(True, mode="drop")
    points = points.at[cloth_slot].set(jnp.asarray(cloth_points, dtype), mode="drop")
    kind = kind.at[cloth_slot].set(int(PointKind.CLOTH), mode="drop")
    mask = mask.at[cloth_slot].set(True, mode="drop")
    if include_gripper:
        points = points.at[0].set(jnp.asarray(gripper, dtype))
        kind = kind.at[0].set(int(PointKind.GRIPPER))
        mask = mask.at[0].set(True)
    point_count = first + kept + cloth_count
    dropped = jnp.maximum(point_count - capacity, 0)
    obs = Observation(
        points=points,
        kind=kind,
        mask=mask,
        gripper_velocity=jnp.asarray(gripper_velocity, dtype),
        overflow=dropped > 0,
    )
    return obs, point_count, dropped


def _voxel_origin(config: SenseConfig):
    return None if config.voxel_origin is None else jnp.asarray(config.voxel_origin, jnp.float32)


def segment_cloud(config: CameraConfig, pose: CameraPose, depth, segment, kind: PointKind):
    """(Q, 3) world points and (Q,) mask of the valid pixels of one segment."""
    points, valid = camera_lib.unproject(config, pose, depth)
    return points, valid & (jnp.asarray(segment).reshape(-1) == int(kind))


def object_cloud(config: SenseConfig, pose: CameraPose, object_image: raycast.Image) -> VoxelCloud:
    """P_O: the voxel-filtered object points of a render (or sensed frame) without cloth."""
    points, mask = segment_cloud(config.camera, pose, object_image.depth, object_image.segment,
                                 PointKind.OBJECT)
    return voxel_filter(points, mask, voxel_size=config.voxel_size_m,
                        capacity=config.object_voxel_capacity, origin=_voxel_origin(config))


def observe_points(config: SenseConfig, objects: VoxelCloud, cloth_points, cloth_mask, gripper,
                   gripper_velocity, *, filter_cloth: bool = True, raster_overflow=0,
                   raster_pair_count=0):
    """The shared core: (cloth filter), crop, assemble. Every path ends here.

    Args:
      config: observation settings.
      objects: the object cloud P_O (already voxel filtered).
      cloth_points: (M, 3) cloth points [m] (pixels or particles); cloth_mask: (M,) bool.
      gripper: (3,) [m]; gripper_velocity: (3,) [m/s].
      filter_cloth: voxel filter the cloth points (False for ground-truth particles).
      raster_overflow: () int cloth triangles not fully rendered (passed through to the info).
      raster_pair_count: () int (triangle, pixel) pairs the render needed (checked against
        ``camera.raster_pair_capacity``).

    Returns:
      (Observation with N = config.capacity points, ObservationInfo).
    """
    cloth_mask = jnp.asarray(cloth_mask, bool) & jnp.all(jnp.isfinite(cloth_points), axis=-1)
    cloth_points = jnp.where(cloth_mask[:, None], cloth_points, 0.0)
    pixel_count = jnp.sum(cloth_mask).astype(jnp.int32)
    raster_pair_count = jnp.asarray(raster_pair_count, jnp.int32)
    pair_capacity = config.camera.raster_pair_capacity
    pair_overflow = (jnp.zeros((), bool) if pair_capacity is None
                     else raster_pair_count > pair_capacity)
    pixel_overflow = jnp.zeros((), bool)
    pixel_capacity = config.cloth_pixel_capacity
    if filter_cloth and pixel_capacity is not None and pixel_capacity < cloth_mask.shape[0]:
        with jax.named_scope("compact_cloth_pixels"):
            cloth_points, cloth_mask, pixel_count, pixel_overflow = compact_points(
                cloth_points, cloth_mask, pixel_capacity)
    if filter_cloth:
        with jax.named_scope("voxel_cloth"):
            cloth = voxel_filter(cloth_points, cloth_mask, voxel_size=config.voxel_size_m,
                                 capacity=config.cloth_voxel_capacity, origin=_voxel_origin(config))
        cloth_points, cloth_mask = cloth.points, cloth.mask
        cloth_count, cloth_overflow = cloth.count, cloth.overflow
    else:
        cloth_count, cloth_overflow = pixel_count, jnp.zeros((), bool)
    with jax.named_scope("crop"):
        keep = crop_near(objects.points, objects.mask, cloth_points, cloth_mask, config.crop_radius_m)
    obs, point_count, dropped = assemble(
        objects.points, keep, cloth_points, cloth_mask, gripper, gripper_velocity,
        capacity=config.capacity, include_gripper=config.include_gripper,
    )
    # Unrendered cloth triangles leave holes in the cloth cloud: the frame is incomplete too.
    obs = obs.replace(overflow=obs.overflow | objects.overflow | cloth_overflow | pixel_overflow
                      | pair_overflow | (jnp.asarray(raster_overflow) > 0))
    info = ObservationInfo(
        object_count=objects.count,
        object_kept=jnp.sum(keep).astype(jnp.int32),
        cloth_count=cloth_count,
        point_count=point_count,
        dropped=dropped,
        object_overflow=objects.overflow,
        cloth_overflow=cloth_overflow,
        raster_overflow=jnp.asarray(raster_overflow, jnp.int32),
        cloth_pixel_count=pixel_count,
        cloth_pixel_overflow=pixel_overflow,
        raster_pair_count=raster_pair_count,
        raster_pair_overflow=pair_overflow,
    )
    return obs, info


def observe_image(config: SenseConfig, pose: CameraPose, objects: VoxelCloud, image: raycast.Image,
                  gripper, gripper_velocity):
    """Observation of one rendered or sensed frame: its cloth pixels, filtered, cropped."""
    points, mask = segment_cloud(config.camera, pose, image.depth, image.segment, PointKind.CLOTH)
    return observe_points(config, objects, points, mask, gripper, gripper_velocity,
                          raster_overflow=image.raster_overflow,
                          raster_pair_count=image.raster_pair_count)


def observe(config: SenseConfig, pose: CameraPose, object_image: raycast.Image, objects: VoxelCloud,
            x, faces, gripper, gripper_velocity, particle_mask=None):
    """Observation of one simulated frame (pure; vmap over frames and scenes, jit at the top).

    Args:
      config: observation settings (``cloth_source`` picks the cloth cloud).
      pose: camera pose of the scene.
      object_image: ``raycast.render_geoms`` of the scene (once per scene).
      objects: ``object_cloud(config, pose, object_image)`` (once per scene).
      x: (P, 3) particle positions [m]; faces: (F, 3) cloth triangles.
      gripper: (3,) [m]; gripper_velocity: (3,) [m/s].
      particle_mask: (P,) bool real particles (for the particle variant; default all).

    Returns:
      (Observation, ObservationInfo).
    """
    if config.cloth_source == "particles":
        mask = jnp.ones(x.shape[:1], bool) if particle_mask is None else particle_mask
        return observe_points(config, objects, x, mask, gripper, gripper_velocity, filter_cloth=False)
    with jax.named_scope("render_cloth"):
        image = raycast.render_frame(config.camera, pose, object_image, x, faces)
    return observe_image(config, pose, objects, image, gripper, gripper_velocity)
