"""``pack_slots`` against a NumPy loop, and the packed scatter it serves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.packing import pack_slots


@pytest.mark.parametrize("capacity", [0, 1, 7, 40, 100])
def test_slots_equal_a_numpy_loop(capacity):
    rng = np.random.default_rng(capacity)
    mask = rng.uniform(size=60) < 0.4
    expect, rank = [], 0
    for m in mask:
        expect.append(rank if m and rank < capacity else capacity)
        rank += int(m)
    np.testing.assert_array_equal(np.asarray(jax.jit(pack_slots, static_argnums=1)(mask, capacity)), expect)
    # The scatter it feeds keeps the first `capacity` True entries in order and drops the rest.
    packed = jnp.full((capacity,), -1).at[pack_slots(mask, capacity)].set(jnp.arange(60), mode="drop")
    np.testing.assert_array_equal(np.asarray(packed), np.pad(np.flatnonzero(mask)[:capacity], (0, max(0, capacity - mask.sum())), constant_values=-1))
