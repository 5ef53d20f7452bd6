"""Voxel grid filter: the centroid of the points in each occupied voxel, at a fixed capacity.

Shape glossary: N input points, C output capacity (static).

Grid origin. ``origin=None`` follows Open3D's ``voxel_down_sample``: the grid's corner is
``min(points) - voxel_size / 2`` over the valid points, so a cloud's lowest point sits in the
middle of its voxel. A fixed ``origin`` (3,) [m] anchors the grid in the world instead, so that
static surfaces fall in the same voxels every frame. Point p lies in voxel
``floor((p - origin) / voxel_size)``.

Implementation: one lexicographic sort of the integer voxel coordinates (``lax.sort`` over three
keys, no hashing and no key overflow), run boundaries as segment ids, ``segment_sum`` for the
centroids. Output voxels come in ascending (ix, iy, iz) order. Past the capacity C a
deterministic subsample spread evenly over that order is kept (voxel rank r goes to slot
floor(r C / count), the first voxel of each slot is kept: every (count / C)-th voxel), so an
overflowing cloud is thinned everywhere rather than cut off at one side; ``overflow`` is set,
with ``count`` the true number of occupied voxels, so the host can raise naming both.

Gradients: centroids are differentiable in the point positions (segment means); the voxel
assignment is piecewise constant (its integer keys carry no gradient).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax.safe import safe_div

#: Voxel size of the VHR paper [m].
PAPER_VOXEL_SIZE_M = 0.0156
#: Sort key of invalid points: above any real voxel coordinate.
_INVALID_KEY = jnp.iinfo(jnp.int32).max
#: Largest |voxel coordinate| kept; points beyond are out of any sane grid and dropped.
_MAX_COORD = 2**30


class CapacityError(ValueError):
    """More elements than a fixed capacity holds; the message names the count and capacity."""


@struct.dataclass
class VoxelCloud:
    """Centroids of occupied voxels, padded to a capacity C.

    Attributes:
      points: (C, 3) centroids [m]; zeros where masked.
      mask: (C,) bool, True for occupied voxels.
      count: () int32 occupied voxels (may exceed C).
      overflow: () bool, count > C (an evenly spread subsample of C voxels was kept).
    """

    points: jax.Array
    mask: jax.Array
    count: jax.Array
    overflow: jax.Array

    @property
    def capacity(self) -> int:
        return self.points.shape[-2]


def voxel_coordinates(points: jax.Array, voxel_size: float, origin: jax.Array) -> jax.Array:
    """(N, 3) int32 voxel coordinates floor((p - origin) / voxel_size), clamped to +-2^30."""
    coord = jnp.floor((points - origin) / voxel_size)
    return jnp.clip(coord, -_MAX_COORD, _MAX_COORD).astype(jnp.int32)


def cloud_origin(points: jax.Array, mask: jax.Array, voxel_size: float) -> jax.Array:
    """Open3D's grid corner: min over valid points minus half a voxel; zeros if none are valid."""
    low = jnp.min(jnp.where(mask[:, None], points, jnp.inf), axis=0)
    return jnp.where(jnp.any(mask), low - 0.5 * voxel_size, 0.0)


def voxel_filter(points: jax.Array, mask: jax.Array, *, voxel_size: float, capacity: int,
                 origin: jax.Array | None = None) -> VoxelCloud:
    """Replaces the points of each occupied voxel by their centroid.

    Non-finite points are treated as masked out (never propagated).

    Args:
      points: (N, 3) positions [m].
      mask: (N,) bool, True for real points.
      voxel_size: voxel side [m] (static).
      capacity: C, voxels kept (static).
      origin: (3,) grid corner [m]; None for Open3D's cloud-relative corner.

    Returns:
      The ``VoxelCloud`` (C voxels).
    """
    n = points.shape[0]
    mask = jnp.asarray(mask, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    points = jnp.where(mask[:, None], points, 0.0)
    if origin is None:
        origin = cloud_origin(points, mask, voxel_size)
    coord = voxel_coordinates(jax.lax.stop_gradient(points), voxel_size, jax.lax.stop_gradient(origin))
    keys = [jnp.where(mask, coord[:, i], _INVALID_KEY) for i in range(3)]
    order = jnp.arange(n, dtype=jnp.int32)
    # Stable: the points of a voxel are summed in input order, so compacting the input first
    # (``compact_points``, which keeps that order) gives the same bits.
    *sorted_keys, order = jax.lax.sort((*keys, order), num_keys=3, is_stable=True)
    valid = jnp.take(mask, order)
    key = jnp.stack(sorted_keys, axis=-1)
    new_run = jnp.concatenate([jnp.ones((min(n, 1),), bool), jnp.any(key[1:] != key[:-1], axis=-1)])
    run = jnp.cumsum(new_run.astype(jnp.int32)) - 1
    count = jnp.sum(new_run & valid).astype(jnp.int32)
    # Over capacity: keep every (count / C)-th voxel, evenly spread; C is dropped by segment_sum.
    segment = even_slots(run, valid, count, capacity)
    sums = jax.ops.segment_sum(jnp.take(points, order, axis=0), segment, num_segments=capacity)
    counts = jax.ops.segment_sum(valid.astype(points.dtype), segment, num_segments=capacity)
    out_mask = counts > 0
    centroids = safe_div(sums, counts[:, None])
    return VoxelCloud(
        points=jnp.where(out_mask[:, None], centroids, 0.0),
        mask=out_mask,
        count=count,
        overflow=count > capacity,
    )


def even_slots(rank: jax.Array, real: jax.Array, count: jax.Array, capacity: int) -> jax.Array:
    """Slot of each element ranked ``rank`` among ``count`` real ones, for a capacity C.

    Within capacity the slot is the rank; past it every (count / C)-th element (the first of
    each slot floor(rank C / count)) keeps one, the rest get C (out of range, dropped by
    ``mode="drop"`` scatters), so an overflowing set is thinned evenly, not cut at one side.
    """
    over = count > capacity
    ratio = capacity / jnp.maximum(count, 1).astype(jnp.float32)
    slot_of = lambda r: jnp.floor(r.astype(jnp.float32) * ratio).astype(jnp.int32)
    thinned = slot_of(rank)
    first_of_slot = (rank == 0) | (thinned != slot_of(rank - 1))
    return jnp.where(real & (~over | first_of_slot), jnp.where(over, thinned, rank), capacity)


def compact_points(points: jax.Array, mask: jax.Array, capacity: int):
    """Packs the masked points, in order, into C leading slots (static shape, one scatter).

    Used before the voxel filter so that its sort sees the pixels a segment covers rather than
    the whole image. Past the capacity an evenly spread subsample is kept (``even_slots``).

    Args:
      points: (N, 3) [m]; mask: (N,) bool.
      capacity: C (static).

    Returns:
      points: (C, 3) [m], zeros past the real ones; mask: (C,) bool; count: () int32 masked
      points (may exceed C); overflow: () bool, count > C.
    """
    mask = jnp.asarray(mask, bool)
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1
    count = jnp.sum(mask).astype(jnp.int32)
    slot = even_slots(rank, mask, count, capacity)
    packed = jnp.zeros((capacity, 3), points.dtype).at[slot].set(points, mode="drop")
    packed_mask = jnp.zeros((capacity,), bool).at[slot].set(True, mode="drop")
    return packed, packed_mask, count, count > capacity


def check_voxel_cloud(cloud: VoxelCloud, what: str = "voxel cloud") -> None:
    """Host side: raises ``CapacityError`` naming the count and capacity if a cloud overflowed."""
    count = np.asarray(cloud.count)
    if np.any(np.asarray(cloud.overflow)):
        worst = int(count.max())
        raise CapacityError(
            f"{what}: {worst} occupied voxels exceed the capacity of {cloud.capacity}; raise the "
            f"capacity to at least {worst}"
        )
