"""Packing the True entries of a mask into a fixed number of slots (static shapes, no sort).

The pattern of every capacity-bounded list here (self-collision pairs, neighbour hits, contacts
for the labels): a running sum gives each kept entry its rank, and a scatter with
``mode="drop"`` writes it there; entries not kept, and those past the capacity, get the slot
``capacity``, which the scatter drops. Where a list's slots are found by a binary search (bucket
starts, the render's raster pairs), ``searchsorted`` picks the search's form for the backend;
where a packed slot needs the value of the few runs it falls in (a candidate's bucket among the
14 or 27 a point reads), ``select_run`` finds it by compares alone.
"""

import jax
import jax.numpy as jnp
import numpy as np


def pack_slots(mask: jax.Array, capacity: int) -> jax.Array:
    """Per entry of the 1-D bool `mask`: its rank among the True entries if that is below
    `capacity`, else `capacity` (a dropped slot). Order is kept: the first `capacity` True
    entries fill slots 0 .. capacity - 1 in their order."""
    slot = jnp.cumsum(mask, dtype=jnp.int32) - 1
    return jnp.where(mask & (slot < capacity), slot, capacity)


def nonzero(mask: jax.Array, size: int, fill_value=0) -> tuple[jax.Array, ...]:
    """``jnp.nonzero(mask, size=size, fill_value=fill_value)`` as int32 index arrays, by `pack_slots`.

    jnp.nonzero ranks the True entries with a ``bincount`` of their running sum: a scatter-add of
    every entry of `mask`, in long runs onto one index wherever the mask is sparse, so on a GPU the
    atomics of a run queue on one address (2.9 ms a step for the GNS radius graphs of a training
    batch, 8 frames x 4,096 points x 384 candidates). Here each True entry below `size` writes its
    own flat index to its own slot (no two share one), and the rest are dropped.

    Args:
      mask: bool array of any shape (at most 2**31 - 1 entries). size: number of slots (static).
      fill_value: a scalar or one per dimension, for the slots past the True entries.

    Returns:
      mask.ndim (size,) int32 arrays: the indices of the first `size` True entries in row-major
      order, then `fill_value`.
    """
    mask = jnp.asarray(mask, bool)
    if mask.ndim == 0:
        raise ValueError("nonzero needs an array of at least one dimension")
    if mask.size >= 2**31:
        raise ValueError(f"nonzero indexes at most 2**31 - 1 entries, got {mask.size}")
    fills = tuple(fill_value) if isinstance(fill_value, tuple) else (fill_value,) * mask.ndim
    if len(fills) != mask.ndim:
        raise ValueError(f"fill_value needs one value per dimension ({mask.ndim}), got {len(fills)}")
    flat = mask.reshape(-1)
    slot = pack_slots(flat, size)
    index = jnp.full((size,), flat.shape[0], jnp.int32).at[slot].set(
        jnp.arange(flat.shape[0], dtype=jnp.int32), mode="drop")
    found = index < flat.shape[0]
    strides = [int(np.prod(mask.shape[d + 1:])) for d in range(mask.ndim)]
    return tuple(jnp.where(found, (index // stride) % dim, fill).astype(jnp.int32)
                 for stride, dim, fill in zip(strides, mask.shape, fills))


def _default_search_method() -> str:
    return "scan" if jax.default_backend() == "cpu" else "scan_unrolled"


def searchsorted(sorted_values: jax.Array, queries: jax.Array, side: str = "left", method: str | None = None):
    """``jnp.searchsorted`` whose binary search, on an accelerator, is unrolled (``"scan_unrolled"``):
    XLA then fuses its steps into one kernel, where the default ``"scan"`` is a loop of one kernel
    (and one pass over every query) per step: 14 steps of a 134 MB pass for the dressing render's
    raster pairs, 256 scenes. On the CPU the loop is kept. The same indices either way.

    Args:
      sorted_values: (N,) ascending. queries: any shape. side: ``"left"`` or ``"right"``.
      method: a ``jnp.searchsorted`` method, or None (the above).
    """
    method = _default_search_method() if method is None else method
    return jnp.searchsorted(sorted_values, queries, side=side, method=method)


def select_run(values: jax.Array, ends: jax.Array, slots: jax.Array) -> jax.Array:
    """``values[o]`` for every slot t of `slots`, o = min(searchsorted(ends, t, "right"), K - 1): the
    value of the run holding slot t when K runs with non-decreasing running ends `ends` (a cumsum
    of their lengths) lie end to end, past the last run the last's.

    As ``values[0]`` plus, for each later run c, ``values[c] - values[c - 1]`` where
    ``ends[c - 1] <= t``: K - 1 compares and adds a slot, no search and no gather. Under ``vmap``
    over the particles of 256 dressing scenes, the search and its three gathers made XLA write
    their (particle, candidate, 3) gather indices, 3.1 GB a frame. Exact for integer values.

    Args:
      values: (K,) per run. ends: (K,) non-decreasing. slots: (S,) int slots.
    """
    out = jnp.broadcast_to(values[0], slots.shape)
    for c in range(1, values.shape[0]):
        out = out + jnp.where(ends[c - 1] <= slots, values[c] - values[c - 1], 0)
    return out
