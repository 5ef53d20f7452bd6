"""``pack_slots`` against a NumPy loop, the packed scatter it serves, and ``packing.searchsorted``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import packing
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


@pytest.mark.parametrize("side", ["left", "right"])
def test_searchsorted_by_either_method_equals_numpy(side):
    """``packing.searchsorted``, unrolled (the accelerator default) or as a loop (the CPU's): the
    indices of ``np.searchsorted``, repeated values and queries past both ends included."""
    rng = np.random.default_rng(5)
    values = np.sort(rng.integers(0, 50, 300)).astype(np.int32)
    queries = np.arange(-3, 55, dtype=np.int32)
    expect = np.searchsorted(values, queries, side=side)
    for method in ("scan", "scan_unrolled", None):
        got = jax.jit(lambda v, q, m=method: packing.searchsorted(v, q, side=side, method=m))(values, queries)
        np.testing.assert_array_equal(np.asarray(got), expect)


def test_select_run_equals_a_search_and_a_gather():
    """``select_run`` against ``values[min(searchsorted(ends, t, "right"), K - 1)]``: runs of zero length
    (a bucket read twice), slots past the last run, negative values, under vmap."""
    rng = np.random.default_rng(9)
    lengths = rng.integers(0, 6, (50, 14))
    lengths[:, [2, 3, 9]] = 0
    ends = np.cumsum(lengths, axis=1).astype(np.int32)
    values = rng.integers(-1000, 1000, (50, 14)).astype(np.int32)
    slots = np.arange(80, dtype=np.int32)
    got = jax.jit(jax.vmap(lambda v, e: packing.select_run(v, e, jnp.asarray(slots))))(values, ends)
    o = np.minimum(np.stack([np.searchsorted(e, slots, side="right") for e in ends]), 13)
    np.testing.assert_array_equal(np.asarray(got), np.take_along_axis(values, o, axis=1))


@pytest.mark.parametrize("shape,density,size", [((60,), 0.4, 7), ((60,), 0.4, 100), ((9, 13), 0.3, 20),
                                                ((9, 13), 0.3, 200), ((4, 5, 6), 0.5, 60), ((8, 8), 0.0, 10),
                                                ((8, 8), 1.0, 64)])
def test_nonzero_equals_numpy_and_jnp_nonzero(shape, density, size):
    """``packing.nonzero``: NumPy's indices of the first `size` True entries, row-major, then the fill
    (one value per dimension); more True entries than slots, fewer, none, exactly as many, under vmap."""
    rng = np.random.default_rng(int(size + 100 * density))
    masks = rng.uniform(size=(3,) + shape) < density
    fill = tuple(range(-1, -1 - len(shape), -1))
    got = jax.jit(jax.vmap(lambda m: packing.nonzero(m, size, fill)))(masks)
    for b, mask in enumerate(masks):
        want = [np.concatenate([i[:size], np.full(max(0, size - i.size), f)]) for i, f in zip(np.nonzero(mask), fill)]
        for g, w, j in zip(got, want, jnp.nonzero(mask, size=size, fill_value=fill)):
            assert g.dtype == jnp.int32
            np.testing.assert_array_equal(np.asarray(g[b]), w)
            np.testing.assert_array_equal(np.asarray(g[b]), np.asarray(j))


def test_nonzero_names_bad_input():
    with pytest.raises(ValueError, match="at least one dimension"):
        packing.nonzero(jnp.asarray(True), 3)
    with pytest.raises(ValueError, match="one value per dimension"):
        packing.nonzero(jnp.zeros((2, 3), bool), 3, fill_value=(0, 0, 0))
