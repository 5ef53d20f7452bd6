"""The ``Observation`` record: a padded, segmented point cloud plus the gripper's motion.

Every model, the labels and ``predict`` meet at this record. Shapes: N points (a static
capacity per task), float32 positions in metres, z up.
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


class PointKind(enum.IntEnum):
    """What an observed point is. Stored as ``int32`` in ``Observation.kind``."""

    OBJECT = 0
    CLOTH = 1
    GRIPPER = 2


#: Number of point kinds (the width of the one-hot kind feature).
KIND_COUNT = len(PointKind)


@struct.dataclass
class Observation:
    """One frame as a robot sees it (the VHR paper's input, Sec. III).

    Attributes:
      points: (N, 3) positions [m]. Padded entries hold finite values (zeros) and are ignored.
      kind: (N,) int32 ``PointKind`` of each point; padded entries are ``OBJECT`` and masked.
      mask: (N,) bool, True for real points.
      gripper_velocity: (3,) gripper velocity [m/s] of this frame.
      overflow: () bool, True if the frame had more points than the capacity N (the extra points
        were dropped deterministically; see the producer's docstring). Labels and losses should
        exclude such frames.

    N is static: changing the capacity recompiles. Under ``vmap`` every field gets a leading
    batch axis B.
    """

    points: jax.Array
    kind: jax.Array
    mask: jax.Array
    gripper_velocity: jax.Array
    overflow: jax.Array

    @property
    def capacity(self) -> int:
        return self.points.shape[-2]

    def is_kind(self, kind: PointKind) -> jax.Array:
        """(N,) bool: real points of the given kind."""
        return self.mask & (self.kind == int(kind))


def make_observation(points, kind, mask=None, gripper_velocity=None, overflow=False) -> Observation:
    """Builds an ``Observation`` from arrays, zeroing padded entries so they stay finite.

    Args:
      points: (N, 3) [m]. kind: (N,) ints of ``PointKind``. mask: (N,) bool (default all True).
      gripper_velocity: (3,) [m/s] (default zeros). overflow: scalar bool.
    """
    points = jnp.asarray(points, jnp.float32)
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    n = points.shape[0]
    kind = jnp.asarray(kind, jnp.int32)
    if kind.shape != (n,):
        raise ValueError(f"kind must have shape ({n},) to match points, got {kind.shape}")
    mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != (n,):
        raise ValueError(f"mask must have shape ({n},) to match points, got {mask.shape}")
    v = jnp.zeros((3,), jnp.float32) if gripper_velocity is None else jnp.asarray(gripper_velocity, jnp.float32)
    if v.shape != (3,):
        raise ValueError(f"gripper_velocity must have shape (3,), got {v.shape}")
    return Observation(
        points=jnp.where(mask[:, None], points, 0.0),
        kind=jnp.where(mask, kind, int(PointKind.OBJECT)),
        mask=mask,
        gripper_velocity=v,
        overflow=jnp.asarray(overflow, bool),
    )


def check_observation(obs: Observation) -> None:
    """Host-side validation of a concrete (unbatched or batched) observation; raises ValueError."""
    points = np.asarray(obs.points)
    mask = np.asarray(obs.mask)
    if points.shape[-1] != 3 or points.shape[:-1] != mask.shape:
        raise ValueError(f"points {points.shape} and mask {mask.shape} disagree (want (..., N, 3) and (..., N))")
    bad = ~np.isfinite(points).all(-1) & mask
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"points{list(first)} is not finite ({points[first]})")
    kinds = np.asarray(obs.kind)[mask]
    if kinds.size and (kinds.min() < 0 or kinds.max() >= KIND_COUNT):
        raise ValueError(f"kind values must be in [0, {KIND_COUNT}), got {kinds.min()}..{kinds.max()}")
