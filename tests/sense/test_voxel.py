"""Tests of vhr_jax.sense.voxel against a NumPy brute-force voxel grid filter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sense import voxel
from vhr_jax.sense.voxel import CapacityError, check_voxel_cloud, voxel_filter

VOXEL = 0.0156
#: Centroids of float32 sums of ~100 points of metre-sized coordinates [m].
CENTROID_ATOL = 2e-6


def numpy_voxel_filter(points, voxel, origin=None):
    """Reference: dict of voxel -> points, float64 mean; Open3D's corner when origin is None."""
    points = np.asarray(points, np.float64)
    if origin is None:
        origin = points.min(axis=0) - voxel / 2
    groups = {}
    for p, key in zip(points, map(tuple, np.floor((points - origin) / voxel).astype(int))):
        groups.setdefault(key, []).append(p)
    return {k: np.mean(v, axis=0) for k, v in groups.items()}


def _as_sorted(centroids):
    c = np.asarray(centroids, np.float64).reshape(-1, 3)
    return c[np.lexsort(c.T[::-1])]


def _run(points, mask, capacity, origin=None):
    fn = jax.jit(lambda p, m, o: voxel_filter(p, m, voxel_size=VOXEL, capacity=capacity, origin=o))
    return fn(jnp.asarray(points, jnp.float32), jnp.asarray(mask), origin)


@pytest.mark.parametrize("origin", [None, np.array([0.003, -0.01, 0.2], np.float32)])
def test_matches_numpy_reference(origin):
    rng = np.random.default_rng(0)
    # Clustered points, many per voxel, a scene-sized offset from the origin.
    centres = rng.uniform(-0.1, 0.1, (30, 3))
    points = (centres[rng.integers(0, 30, 2000)] + rng.normal(0, 0.01, (2000, 3)) + [0.4, -0.2, 0.9])
    mask = rng.random(2000) < 0.8
    cloud = _run(points, mask, 1024, None if origin is None else jnp.asarray(origin))
    expected = numpy_voxel_filter(points[mask], VOXEL, origin)
    assert int(cloud.count) == len(expected)
    assert not bool(cloud.overflow)
    got = np.asarray(cloud.points)[np.asarray(cloud.mask)]
    np.testing.assert_allclose(_as_sorted(got), _as_sorted(list(expected.values())), atol=CENTROID_ATOL)
    # Output voxels are compact (mask is a prefix) and padding is zero.
    m = np.asarray(cloud.mask)
    assert m[: m.sum()].all() and (np.asarray(cloud.points)[~m] == 0).all()


def test_open3d_grid_corner_is_half_a_voxel_below_the_minimum():
    # Two points 0.9 voxel apart along x, the lower one the minimum: Open3D's corner at
    # min - voxel / 2 puts them in different voxels; a corner at min would merge them.
    points = np.array([[0.0, 0.0, 0.0], [0.9 * VOXEL, 0.0, 0.0]], np.float32)
    cloud = _run(points, np.ones(2, bool), 4)
    assert int(cloud.count) == 2
    merged = _run(points, np.ones(2, bool), 4, jnp.asarray([-0.01 * VOXEL, -0.5 * VOXEL, -0.5 * VOXEL]))
    assert int(merged.count) == 1


def test_exactly_full_capacity_and_one_over():
    rng = np.random.default_rng(1)
    # 5 well separated voxels, 3 points each.
    centres = np.arange(5)[:, None] * np.array([5 * VOXEL, 0, 0]) + 0.3
    points = np.repeat(centres, 3, axis=0) + rng.uniform(-0.2, 0.2, (15, 3)) * VOXEL
    full = _run(points, np.ones(15, bool), 5)
    assert int(full.count) == 5 and not bool(full.overflow) and bool(full.mask.all())
    check_voxel_cloud(full)
    np.testing.assert_allclose(_as_sorted(full.points), _as_sorted(points.reshape(5, 3, 3).mean(1)),
                               atol=CENTROID_ATOL)
    over = _run(points, np.ones(15, bool), 4)
    assert int(over.count) == 5 and bool(over.overflow) and bool(over.mask.all())
    with pytest.raises(CapacityError, match=r"5 occupied voxels exceed the capacity of 4"):
        check_voxel_cloud(over, "cloth cloud")
    # Thinning is deterministic: ranks 0, 1, 2, 3, 4 go to slots floor(r * 4 / 5) = 0, 0, 1, 2,
    # 3, the first of each slot is kept: voxels 0, 2, 3, 4 in (ix, iy, iz) order.
    np.testing.assert_allclose(_as_sorted(over.points), _as_sorted(full.points)[[0, 2, 3, 4]], atol=1e-7)


def test_an_overflowing_cloud_is_thinned_evenly_not_cut_at_one_side():
    """Ten times the capacity: the kept voxels are true voxel centroids spread over the cloud."""
    rng = np.random.default_rng(7)
    points = rng.uniform(0.0, 1.0, (4000, 3)).astype(np.float32)
    capacity = 64
    cloud = _run(points, np.ones(len(points), bool), capacity)
    reference = _run(points, np.ones(len(points), bool), 4096)
    assert bool(cloud.overflow) and int(cloud.count) == int(reference.count) > 10 * capacity
    kept = np.asarray(cloud.points)[np.asarray(cloud.mask)]
    assert len(kept) == capacity
    true = np.asarray(reference.points)[np.asarray(reference.mask)]
    d = np.min(np.linalg.norm(kept[:, None] - true[None], axis=-1), axis=1)
    assert d.max() < 1e-6  # every kept point is one of the true centroids
    # Spread: the kept x cover the cloud's range (a cut would keep only the lowest x).
    assert kept[:, 0].min() < 0.1 and kept[:, 0].max() > 0.9


def test_non_finite_points_are_dropped_not_propagated():
    rng = np.random.default_rng(2)
    points = rng.uniform(0, 0.2, (300, 3)).astype(np.float32)
    mask = np.ones(300, bool)
    dirty = points.copy()
    bad = rng.choice(300, 20, replace=False)
    dirty[bad[:7], 0] = np.nan
    dirty[bad[7:14], 1] = np.inf
    dirty[bad[14:], 2] = -np.inf
    keep = np.ones(300, bool)
    keep[bad] = False
    clean = _run(points[keep], mask[keep], 512)
    noisy = _run(dirty, mask, 512)
    assert np.isfinite(np.asarray(noisy.points)).all()
    assert int(noisy.count) == int(clean.count)
    np.testing.assert_array_equal(np.asarray(noisy.points), np.asarray(clean.points))


@pytest.mark.parametrize("valid", [0, 1])
def test_empty_and_single_point_clouds(valid):
    points = np.full((16, 3), 0.5, np.float32)
    mask = np.arange(16) < valid
    cloud = _run(points, mask, 8)
    assert int(cloud.count) == valid and int(cloud.mask.sum()) == valid
    assert np.isfinite(np.asarray(cloud.points)).all()
    if valid:
        np.testing.assert_allclose(np.asarray(cloud.points)[0], [0.5, 0.5, 0.5], atol=1e-7)


def test_batch_compiles_once_and_matches_single_calls():
    rng = np.random.default_rng(3)
    fn = jax.jit(jax.vmap(lambda p, m: voxel_filter(p, m, voxel_size=VOXEL, capacity=128)))
    for _ in range(3):
        points = rng.uniform(0, 0.1, (4, 200, 3)).astype(np.float32)
        mask = rng.random((4, 200)) < 0.5
        batched = fn(jnp.asarray(points), jnp.asarray(mask))
        for i in range(4):
            expected = numpy_voxel_filter(points[i][mask[i]], VOXEL)
            got = np.asarray(batched.points[i])[np.asarray(batched.mask[i])]
            np.testing.assert_allclose(_as_sorted(got), _as_sorted(list(expected.values())),
                                       atol=CENTROID_ATOL)
    assert fn._cache_size() == 1


def test_centroid_gradients_are_finite_and_exact():
    rng = np.random.default_rng(4)
    points = jnp.asarray(rng.uniform(0, 0.1, (200, 3)), jnp.float32)
    mask = jnp.asarray(rng.random(200) < 0.5)

    def total(p):
        return jnp.sum(voxel_filter(p, mask, voxel_size=VOXEL, capacity=256).points)

    count = int(jax.jit(lambda p: voxel_filter(p, mask, voxel_size=VOXEL, capacity=256).count)(points))
    grad = np.asarray(jax.jit(jax.grad(total))(points))
    assert np.isfinite(grad).all() and (grad[~np.asarray(mask)] == 0).all()
    # Each point weighs 1 / (points in its voxel) in its centroid: per coordinate the
    # gradients sum to the number of voxels.
    np.testing.assert_allclose(grad.sum(axis=0), count, rtol=1e-5)


def test_compacting_first_gives_the_same_bits_and_overflow_is_counted():
    rng = np.random.default_rng(11)
    points = jnp.asarray(rng.uniform(0.0, 0.1, (600, 3)).astype(np.float32))
    mask = jnp.asarray(rng.random(600) < 0.3)
    count = int(mask.sum())
    filt = lambda p, m: voxel.voxel_filter(p, m, voxel_size=0.0156, capacity=256)
    full = jax.jit(filt)(points, mask)
    for capacity in (count, count + 7):  # exactly full, and room to spare
        packed, packed_mask, n, over = jax.jit(
            lambda p, m, c=capacity: voxel.compact_points(p, m, c))(points, mask)
        assert int(n) == count and not bool(over)
        np.testing.assert_array_equal(np.asarray(packed)[np.asarray(packed_mask)],
                                      np.asarray(points)[np.asarray(mask)])
        again = jax.jit(filt)(packed, packed_mask)
        np.testing.assert_array_equal(np.asarray(again.points), np.asarray(full.points))
        np.testing.assert_array_equal(np.asarray(again.mask), np.asarray(full.mask))
    packed, packed_mask, n, over = jax.jit(lambda p, m: voxel.compact_points(p, m, count - 1))(points, mask)
    assert int(n) == count and bool(over) and int(packed_mask.sum()) == count - 1
