"""``pack_slots`` and ``running_count`` against NumPy, and the packed scatter they serve."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.packing import pack_slots, running_count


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


@pytest.mark.parametrize("shape", [(1,), (2,), (127,), (128,), (129,), (216,), (4, 3, 300), (2, 70_001)])
def test_running_count_by_matrix_product_equals_numpy_cumsum(shape):
    """The blocked GEMM count equals NumPy's cumsum bit for bit: ragged last blocks, leading axes,
    every density, and long all-True rows (counts far past bfloat16's 256 and a block's 128)."""
    rng = np.random.default_rng(len(shape) * 1000 + shape[-1])
    for density in (0.0, 0.03, 0.5, 1.0):
        mask = rng.uniform(size=shape) < density
        expect = np.cumsum(mask, axis=-1)
        for method in ("matmul", "cumsum"):
            got = jax.jit(running_count, static_argnums=1)(mask, method)
            assert got.dtype == jnp.int32
            np.testing.assert_array_equal(np.asarray(got), expect, err_msg=f"{method} {density}")


def test_running_count_under_vmap_and_pack_slots_by_either_method():
    rng = np.random.default_rng(7)
    mask = rng.uniform(size=(6, 500)) < 0.3
    got = jax.vmap(lambda m: running_count(m, "matmul"))(jnp.asarray(mask))
    np.testing.assert_array_equal(np.asarray(got), np.cumsum(mask, axis=-1))
    for capacity in (0, 50, 600):
        slots = [np.asarray(jax.vmap(lambda m: pack_slots(m, capacity, method))(jnp.asarray(mask)))
                 for method in ("matmul", "cumsum")]
        np.testing.assert_array_equal(slots[0], slots[1])


def test_running_count_rejects_a_bad_method_and_a_non_bool_mask():
    with pytest.raises(ValueError, match="method must be one of"):
        running_count(jnp.ones(4, bool), "scan")
    with pytest.raises(ValueError, match="bool mask, got int32"):
        running_count(jnp.ones(4, jnp.int32), "matmul")
