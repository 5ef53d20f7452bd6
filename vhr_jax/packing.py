"""Packing the True entries of a mask into a fixed number of slots (static shapes, no sort).

The pattern of every capacity-bounded list here (self-collision pairs, neighbour hits, contacts
for the labels): a running sum gives each kept entry its rank, and a scatter with
``mode="drop"`` writes it there; entries not kept, and those past the capacity, get the slot
``capacity``, which the scatter drops.
"""

import jax
import jax.numpy as jnp


def pack_slots(mask: jax.Array, capacity: int) -> jax.Array:
    """Per entry of the 1-D bool `mask`: its rank among the True entries if that is below
    `capacity`, else `capacity` (a dropped slot). Order is kept: the first `capacity` True
    entries fill slots 0 .. capacity - 1 in their order."""
    slot = jnp.cumsum(mask, dtype=jnp.int32) - 1
    return jnp.where(mask & (slot < capacity), slot, capacity)
