"""Packing the True entries of a mask into a fixed number of slots (static shapes, no sort).

The pattern of every capacity-bounded list here (self-collision pairs, neighbour hits, contacts
for the labels): a running sum gives each kept entry its rank, and a scatter with
``mode="drop"`` writes it there; entries not kept, and those past the capacity, get the slot
``capacity``, which the scatter drops.

The running sum of a mask is a matrix product on an accelerator (``running_count``): XLA lowers
``cumsum`` there to a windowed reduction, many passes over the data for every entry, while the
mask's blocks of 128 times a triangle of ones is one GEMM (0/1 inputs, sums of at most 128:
exact in bfloat16 with a float32 accumulator), and only the block totals need a scan.
"""

import jax
import jax.numpy as jnp

#: Entries per block of the matrix-product running count.
COUNT_BLOCK = 128
#: ``running_count`` methods.
COUNT_METHODS = ("cumsum", "matmul")


def _default_method() -> str:
    return "cumsum" if jax.default_backend() == "cpu" else "matmul"


def running_count(mask: jax.Array, method: str | None = None) -> jax.Array:
    """(..., L) int32: the number of True entries of the bool `mask` up to and including each,
    along the last axis (an inclusive ``cumsum``).

    Args:
      mask: (..., L) bool.
      method: ``"cumsum"`` (``jnp.cumsum``), ``"matmul"`` (blocks of ``COUNT_BLOCK`` times a
        triangle of ones, then a scan of the block totals) or None: ``"matmul"`` on an
        accelerator, ``"cumsum"`` on the CPU (where the GEMM is the slower). Both are exact.
    """
    method = _default_method() if method is None else method
    if method not in COUNT_METHODS:
        raise ValueError(f"running_count method must be one of {COUNT_METHODS}, got {method!r}")
    mask = jnp.asarray(mask)
    if mask.dtype != jnp.bool_:
        raise ValueError(f"running_count takes a bool mask, got {mask.dtype}")
    length = mask.shape[-1]
    if method == "cumsum" or length <= 1:
        return jnp.cumsum(mask, axis=-1, dtype=jnp.int32)
    b = min(COUNT_BLOCK, length)
    blocks = -(-length // b)
    pad = [(0, 0)] * (mask.ndim - 1) + [(0, blocks * b - length)]
    m = jnp.pad(mask, pad).reshape(mask.shape[:-1] + (blocks, b)).astype(jnp.bfloat16)
    upper = jnp.arange(b)[:, None] <= jnp.arange(b)[None, :]  # upper[i, j]: entry i counts at j
    within = jnp.matmul(m, upper.astype(jnp.bfloat16), preferred_element_type=jnp.float32).astype(jnp.int32)
    before = jnp.cumsum(within[..., -1], axis=-1) - within[..., -1]  # True entries of earlier blocks
    count = within + before[..., None]
    return count.reshape(mask.shape[:-1] + (blocks * b,))[..., :length]


def pack_slots(mask: jax.Array, capacity: int, method: str | None = None) -> jax.Array:
    """Per entry of the 1-D bool `mask`: its rank among the True entries if that is below
    `capacity`, else `capacity` (a dropped slot). Order is kept: the first `capacity` True
    entries fill slots 0 .. capacity - 1 in their order. `method`: as ``running_count``'s."""
    slot = running_count(jnp.asarray(mask, bool), method) - 1
    return jnp.where(mask & (slot < capacity), slot, capacity)
