"""Neighbour lists against an independent scipy.spatial.cKDTree reference (float64).

The JAX side works in float32, so a pair whose distance lies within a relative ``EPS`` of
``radius`` (or of ``exclusion_radius`` at rest) may go either way: the reference gives, per
particle, the set it must contain (``certain``) and the set it may contain (``possible``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from vhr_jax.sim import xpbd
from vhr_jax.sim.neighbors import (
    NeighborList,
    check_overflow,
    neighbor_list,
    neighbor_list_brute_force,
    neighbor_pairs,
)

EPS = 1e-5


def _pairs_within(points, r):
    """Set of ordered pairs (i, j), i != j, with |p_i - p_j| <= r (float64 cKDTree)."""
    pairs = cKDTree(points).query_pairs(r, output_type="ndarray")
    return {(int(a), int(b)) for a, b in pairs} | {(int(b), int(a)) for a, b in pairs}


def reference(x, mask, radius, rest=None, exclusion_radius=0.0):
    """Per-particle (certain, possible) neighbour sets, original indices."""
    x = np.asarray(x, np.float64)
    valid = np.flatnonzero(np.asarray(mask))
    sub = x[valid]
    certain = _pairs_within(sub, radius * (1 - EPS))
    possible = _pairs_within(sub, radius * (1 + EPS))
    if rest is not None and exclusion_radius > 0:
        rest_sub = np.asarray(rest, np.float64)[valid]
        drop_sure = _pairs_within(rest_sub, exclusion_radius * (1 - EPS))
        drop_maybe = _pairs_within(rest_sub, exclusion_radius * (1 + EPS))
        certain -= drop_maybe
        possible -= drop_sure
    n = x.shape[0]
    cert = [set() for _ in range(n)]
    poss = [set() for _ in range(n)]
    for a, b in certain:
        cert[valid[a]].add(int(valid[b]))
    for a, b in possible:
        poss[valid[a]].add(int(valid[b]))
    return cert, poss


def check_structure(nl: NeighborList, n, capacity):
    """idx ascending, unique, padded with n after the real entries; min(count, K) real entries."""
    idx = np.asarray(nl.idx)
    count = np.asarray(nl.count)
    assert idx.shape == (n, capacity) and idx.dtype == np.int32
    assert count.shape == (n,) and count.dtype == np.int32
    real = idx < n
    np.testing.assert_array_equal(real.sum(1), np.minimum(count, capacity))
    # real entries first, then padding
    assert not np.any(~real[:, :-1] & real[:, 1:])
    assert np.all(idx[real] >= 0) and np.all(idx[~real] == n)
    d = np.diff(idx, axis=1)
    assert np.all((d > 0) | ~real[:, 1:])


def assert_matches(nl, x, mask, radius, capacity, rest=None, exclusion_radius=0.0):
    """Exact set agreement with the reference (up to the EPS band); returns the sets."""
    n = x.shape[0]
    check_structure(nl, n, capacity)
    cert, poss = reference(x, mask, radius, rest, exclusion_radius)
    idx = np.asarray(nl.idx)
    count = np.asarray(nl.count)
    assert not bool(nl.overflow)
    band = 0
    for i in range(n):
        got = set(idx[i][idx[i] < n].tolist())
        assert cert[i] <= got <= poss[i], f"particle {i}: {cert[i] ^ got}"
        assert count[i] == len(got)
        band += len(poss[i] - cert[i])
    total = sum(len(c) for c in cert)
    assert total > 0 and band <= 1e-3 * total + 2  # the band must not make the test vacuous
    return cert


def clustered_cloud(rng, n, clusters=12, spread=0.02, box=0.5):
    centers = rng.uniform(0, box, (clusters, 3))
    return (centers[rng.integers(0, clusters, n)] + rng.normal(0, spread, (n, 3))).astype(
        np.float32
    )


# ----------------------------------------------------------------------------- grid vs reference


@pytest.mark.parametrize("kind", ["uniform", "clustered"])
def test_matches_kdtree(kind):
    rng = np.random.default_rng(1 if kind == "uniform" else 2)
    n = 2000
    if kind == "uniform":
        # Offset far from the origin and negative: cells are taken from the cloud's corner.
        x = (rng.uniform(-0.5, 0.5, (n, 3)) + np.array([-30.0, 7.0, 100.0])).astype(np.float32)
        radius = 0.06
    else:
        x = clustered_cloud(rng, n)
        radius = 0.012
    mask = np.ones(n, bool)
    nl = neighbor_list(
        jnp.asarray(x), jnp.asarray(mask), radius=radius, capacity=64, cell_capacity=96,
        table_size=4096,
    )
    assert int(nl.max_cell_count) <= 96
    cert = assert_matches(nl, x, mask, radius, 64)
    assert max(len(c) for c in cert) >= 5  # dense enough to exercise neighbouring cells


def test_masked_particles_excluded():
    rng = np.random.default_rng(3)
    n = 600
    x = clustered_cloud(rng, n, clusters=6, spread=0.03)
    mask = rng.uniform(size=n) < 0.6
    # valid particles around the origin, where masked particles' positions are zeroed internally
    x[np.flatnonzero(mask)[-10:]] = rng.normal(0, 0.005, (10, 3))
    x_in = x.copy()
    x_in[~mask] = np.nan  # masked positions must be ignored entirely
    x_in[np.flatnonzero(~mask)[:5]] = x[np.flatnonzero(mask)[:5]]  # and may sit on valid ones
    nl = neighbor_list(
        jnp.asarray(x_in), jnp.asarray(mask), radius=0.02, capacity=64, cell_capacity=64,
        table_size=1024,
    )
    assert_matches(nl, np.where(mask[:, None], x, 0.0), mask, 0.02, 64)
    idx = np.asarray(nl.idx)
    assert np.all(idx[~mask] == n) and np.all(np.asarray(nl.count)[~mask] == 0)
    assert not np.isin(np.flatnonzero(~mask), idx).any()


def _folded_sheet(rng, h=0.01, side=30):
    """A side x side cloth of spacing h folded over itself (rest, folded positions)."""
    u, v = np.meshgrid(np.arange(side) * h, np.arange(side) * h, indexing="ij")
    rest = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], -1)
    x = rest.copy()
    fold = x[:, 0] > 0.145
    x[fold, 0] = 0.29 - x[fold, 0]
    x[fold, 2] = 0.006
    return rest.astype(np.float32), (x + rng.normal(0, 0.0007, x.shape)).astype(np.float32)


def test_rest_exclusion():
    # A 30x30 cloth of spacing h folded over itself: mesh neighbours (rest distance < 1.5 h)
    # are close now but must not be listed; the other layer must be.
    h = 0.01
    rest, x = _folded_sheet(np.random.default_rng(4), h)
    n = x.shape[0]
    mask = np.ones(n, bool)
    radius, excl = 1.6 * h, 1.5 * h
    nl = neighbor_list(
        jnp.asarray(x), jnp.asarray(mask), radius=radius, capacity=32, cell_capacity=32,
        table_size=2048, rest_positions=jnp.asarray(rest), exclusion_radius=excl,
    )
    cert = assert_matches(nl, x, mask, radius, 32, rest, excl)
    idx = np.asarray(nl.idx)
    rest_d = np.linalg.norm(rest[:, None] - rest[np.minimum(idx, n - 1)], axis=-1)
    assert np.all(rest_d[idx < n] >= excl * (1 - EPS))
    assert sum(len(c) for c in cert) > n  # the layers do see each other
    # without the exclusion the mesh neighbours come back
    nl_all = neighbor_list(
        jnp.asarray(x), jnp.asarray(mask), radius=radius, capacity=32, cell_capacity=32,
        table_size=2048,
    )
    assert int(nl_all.count.sum()) > int(nl.count.sum()) + 2 * n


# ----------------------------------------------------------------------------- capacity limits


def _star(k_neighbors, n=300, seed=5):
    """Cloud where particle `hub` has exactly k_neighbors within radius 1 (spread over many
    cells and with shuffled indices); everybody else is isolated. Returns x, hub, neighbours."""
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(k_neighbors, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = [np.zeros(3)] + list(dirs * rng.uniform(0.3, 0.9, (k_neighbors, 1)))
    far = 10.0 + 5.0 * np.arange(n - len(pts))[:, None] * np.array([[1.0, 0.3, 0.7]])
    pts = np.concatenate([np.array(pts), far])
    perm = rng.permutation(n)
    x = np.empty_like(pts)
    x[perm] = pts
    hub = int(perm[0])
    nbrs = np.sort(perm[1 : k_neighbors + 1])
    return x.astype(np.float32), hub, nbrs


@pytest.mark.parametrize("selection", ["compact", "sort"])
@pytest.mark.parametrize("extra", [0, 1, 5])
def test_exact_capacity_and_overflow(extra, selection):
    """A hub with exactly K neighbours fills its row; with more, the row is flagged and holds K
    of them, ascending: the K of smallest index ("sort", as the brute force) or K true
    neighbours ("compact"); every row that is not full equals the brute force's."""
    k = 12
    x, hub, nbrs = _star(k + extra)
    n = x.shape[0]
    mask = jnp.ones(n, bool)
    kw = dict(radius=1.0, capacity=k, cell_capacity=32, table_size=512, selection=selection)
    nl = neighbor_list(jnp.asarray(x), mask, **kw)
    bf = neighbor_list_brute_force(jnp.asarray(x), mask, 1.0, k)
    check_structure(nl, n, k)
    for out in (nl, bf):
        assert int(out.count[hub]) == k + extra
        assert bool(out.overflow) == bool(extra)
        row = np.asarray(out.idx[hub])
        if out is bf or selection == "sort" or not extra:
            np.testing.assert_array_equal(row, nbrs[:k])  # K smallest indices
        else:
            assert np.all(np.diff(row) > 0) and set(row.tolist()) <= set(nbrs.tolist())
        unfull = nbrs[np.asarray(out.count)[nbrs] <= k]
        assert np.all(np.any(np.asarray(out.idx)[unfull] == hub, axis=1))  # they see the hub
    assert not bool(nl.cell_overflow)
    others = np.asarray(bf.count) <= k
    assert others.sum() >= n - (k + extra + 1)  # at least the far, isolated particles
    np.testing.assert_array_equal(np.asarray(nl.idx)[others], np.asarray(bf.idx)[others])
    np.testing.assert_array_equal(np.asarray(nl.count), np.asarray(bf.count))
    if extra:
        with pytest.raises(ValueError, match=rf"\b{k + extra}\b.*capacity {k}\b"):
            check_overflow(nl, k)
    else:
        check_overflow(nl, k)


def test_cell_overflow_flagged():
    rng = np.random.default_rng(6)
    n = 200
    x = rng.uniform(0, 1.0, (n, 3)).astype(np.float32)
    x[:20] = rng.uniform(0.0, 0.01, (20, 3))  # 20 particles in one cell of edge 0.05
    nl = neighbor_list(
        jnp.asarray(x), jnp.ones(n, bool), radius=0.05, capacity=32, cell_capacity=8,
        table_size=4096,
    )
    assert bool(nl.overflow) and bool(nl.cell_overflow)
    assert int(nl.max_cell_count) >= 20
    assert np.all(np.asarray(nl.count) <= 32)  # no list overflow: only the bucket is at fault
    with pytest.raises(ValueError, match="cell_capacity"):
        check_overflow(nl, 32)


@pytest.mark.parametrize("kind", ["clustered", "folded"])
def test_packed_candidates_equal_all_slots_up_to_exact_capacity(kind):
    """Reading only the occupied slots (candidate_capacity L) gives the list of all 27 C slots,
    bit for bit, down to L = the largest candidate count; one less is an overflow, whose rows
    are still true neighbours only."""
    rng = np.random.default_rng(12)
    if kind == "clustered":
        x, rest, excl = clustered_cloud(rng, 1500), None, 0.0
        radius, k, c = 0.012, 64, 96
    else:
        rest, x = _folded_sheet(rng)
        radius, excl, k, c = 0.016, 0.015, 32, 32
    n = x.shape[0]
    mask = np.ones(n, bool)
    kw = dict(radius=radius, capacity=k, cell_capacity=c, table_size=2048,
              rest_positions=None if rest is None else jnp.asarray(rest), exclusion_radius=excl)
    build = lambda cap: neighbor_list(jnp.asarray(x), jnp.asarray(mask), candidate_capacity=cap, **kw)  # noqa: E731
    full = build(None)
    most = int(full.max_candidates)
    assert int(full.count.max()) + 1 <= most < 27 * c / 4  # a cloud fills few of the 27 C slots
    assert_matches(full, x, mask, radius, k, rest, excl)
    for cap in (most, most + 7, 27 * c):
        packed = build(cap)
        for field in ("idx", "count", "overflow", "cell_overflow", "max_cell_count", "max_candidates"):
            np.testing.assert_array_equal(np.asarray(getattr(packed, field)), np.asarray(getattr(full, field)), err_msg=field)
        check_overflow(packed, k, cap)
    short = build(most - 1)
    assert bool(short.overflow) and not bool(short.cell_overflow)
    assert int(short.max_candidates) == most
    cert, poss = reference(x, mask, radius, rest, excl)
    idx = np.asarray(short.idx)
    assert all(set(idx[i][idx[i] < n].tolist()) <= poss[i] for i in range(n))
    with pytest.raises(ValueError, match=rf"{most} candidates > candidate_capacity {most - 1}\b"):
        check_overflow(short, k, most - 1)


def test_packed_candidates_under_vmap_and_masks():
    """Batched, with masked particles (NaN positions) and per-scene radii, the packed path
    equals the full one scene by scene."""
    rng = np.random.default_rng(13)
    b, n = 4, 400
    xs = np.stack([clustered_cloud(rng, n, clusters=5, spread=0.04) for _ in range(b)])
    masks = rng.uniform(size=(b, n)) < 0.85
    xs[~masks] = np.nan
    radii = np.linspace(0.01, 0.02, b).astype(np.float32)
    build = lambda cap: jax.jit(jax.vmap(lambda x, m, r: neighbor_list(  # noqa: E731
        x, m, radius=r, capacity=32, cell_capacity=32, table_size=1024, candidate_capacity=cap)))
    full = build(None)(jnp.asarray(xs), jnp.asarray(masks), jnp.asarray(radii))
    cap = int(np.max(np.asarray(full.max_candidates)))
    packed = build(cap)(jnp.asarray(xs), jnp.asarray(masks), jnp.asarray(radii))
    assert not np.any(np.asarray(full.overflow))
    for a, p in zip(jax.tree.leaves(full), jax.tree.leaves(packed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(p))
    k = 2
    assert_matches(jax.tree.map(lambda a: a[k], packed), np.where(masks[k][:, None], xs[k], 0.0),
                   masks[k], float(radii[k]), 32)


# ----------------------------------------------------------------------------- hashing, batching


@pytest.mark.parametrize("table_size", [1, 3, 7])
def test_hash_collisions_exact(table_size):
    rng = np.random.default_rng(7)
    n = 300
    x = rng.uniform(0, 1.0, (n, 3)).astype(np.float32)
    mask = np.ones(n, bool)
    nl = neighbor_list(
        jnp.asarray(x), jnp.asarray(mask), radius=0.15, capacity=48, cell_capacity=n,
        table_size=table_size,
    )
    assert_matches(nl, x, mask, 0.15, 48)
    bf = neighbor_list_brute_force(jnp.asarray(x), jnp.asarray(mask), 0.15, 48)
    np.testing.assert_array_equal(np.asarray(nl.idx), np.asarray(bf.idx))


def test_brute_force_matches_reference():
    rng = np.random.default_rng(8)
    n = 400
    x = clustered_cloud(rng, n, clusters=4, spread=0.05)
    mask = rng.uniform(size=n) < 0.8
    rest = rng.uniform(0, 0.5, (n, 3)).astype(np.float32)
    nl = neighbor_list_brute_force(
        jnp.asarray(x), jnp.asarray(mask), 0.03, 64, rest_positions=jnp.asarray(rest),
        exclusion_radius=0.1,
    )
    assert_matches(nl, x, mask, 0.03, 64, rest, 0.1)


_batched = jax.jit(
    jax.vmap(
        lambda x, m, r: neighbor_list(
            x, m, radius=r, capacity=24, cell_capacity=32, table_size=1024
        )
    )
)


def test_jit_vmap_batch_equals_loop():
    rng = np.random.default_rng(9)
    b, n = 8, 500
    xs = np.stack([clustered_cloud(rng, n, clusters=5, spread=0.04) for _ in range(b)])
    masks = rng.uniform(size=(b, n)) < 0.9
    radii = np.linspace(0.01, 0.025, b).astype(np.float32)  # radius is dynamic
    out = jax.block_until_ready(_batched(jnp.asarray(xs), jnp.asarray(masks), jnp.asarray(radii)))
    assert out.idx.shape == (b, n, 24) and out.overflow.shape == (b,)
    for k in range(b):
        one = neighbor_list(
            jnp.asarray(xs[k]), jnp.asarray(masks[k]), radius=float(radii[k]), capacity=24,
            cell_capacity=32, table_size=1024,
        )
        for field in ("idx", "count", "overflow", "cell_overflow", "max_cell_count", "max_candidates"):
            np.testing.assert_array_equal(
                np.asarray(getattr(out, field))[k], np.asarray(getattr(one, field))
            )
    if not np.any(np.asarray(out.overflow)):
        check_overflow(out, 24)
    k = 3
    assert_matches(
        jax.tree.map(lambda a: a[k], out), xs[k], masks[k], float(radii[k]), 24
    )


def test_deterministic_bits():
    rng = np.random.default_rng(10)
    n = 1000
    x = jnp.asarray(clustered_cloud(rng, n))
    mask = jnp.asarray(rng.uniform(size=n) < 0.95)
    kw = dict(radius=0.015, capacity=8, cell_capacity=16, table_size=256)  # some overflow
    a = neighbor_list(x, mask, **kw)
    b = neighbor_list(x + 0.0, jnp.array(mask), **kw)
    c = jax.jit(lambda x, m: neighbor_list(x, m, **kw))(x, mask)
    for other in (b, c):
        for la, lb in zip(jax.tree.leaves(a), jax.tree.leaves(other)):
            assert la.dtype == lb.dtype
            np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    assert bool(a.overflow)


def test_check_overflow_batched_message():
    nl = NeighborList(
        idx=jnp.zeros((2, 3, 4), jnp.int32),
        count=jnp.array([[1, 9, 0], [4, 2, 3]], jnp.int32),
        overflow=jnp.array([False, True]),
        cell_overflow=jnp.array([False, False]),
        max_cell_count=jnp.array([2, 3], jnp.int32),
        max_candidates=jnp.array([5, 12], jnp.int32),
    )
    with pytest.raises(ValueError, match="largest neighbour count 9 > capacity 4"):
        check_overflow(nl, 4)
    check_overflow(nl.replace(overflow=jnp.array([False, False])), 4)


# ----------------------------------------------------------------------------- pairs over a half shell


def _pair_set(pairs, n):
    """The pairs of a ``NeighborPairs`` as a list of (i, j) (duplicates kept), checking the layout:
    i < j, the real ones first, the rest the sentinel n in both ends."""
    i, j = np.asarray(pairs.i), np.asarray(pairs.j)
    real = j < n
    assert np.all(real[:real.sum()]) and np.all(i[~real] == n) and np.all(j[~real] == n)
    assert np.all(i[real] < j[real])
    return list(zip(i[real].tolist(), j[real].tolist()))


def _pair_cases():
    rng = np.random.default_rng(21)
    rest, folded = _folded_sheet(rng)
    far = (rng.uniform(-0.5, 0.5, (1500, 3)) + np.array([-30.0, 7.0, 100.0])).astype(np.float32)
    return {
        "clustered": (clustered_cloud(rng, 1500), None, 0.0, dict(radius=0.012, cell_capacity=96, table_size=2048)),
        "folded": (folded, rest, 0.015, dict(radius=0.016, cell_capacity=32, table_size=2048)),
        "far": (far, None, 0.0, dict(radius=0.06, cell_capacity=64, table_size=4096)),
        # Three buckets for hundreds of cells: every bucket is read for several offsets.
        "collisions": (rng.uniform(0, 1.0, (300, 3)).astype(np.float32), None, 0.0,
                       dict(radius=0.15, cell_capacity=300, table_size=3)),
    }


@pytest.mark.parametrize("kind", ["clustered", "folded", "far", "collisions"])
def test_pairs_equal_the_tables_pairs_each_once(kind):
    """The half-shell search finds exactly the distinct pairs of the neighbour table (and of the
    float64 k-d tree up to rounding at the radius), each once, reading fewer candidates."""
    x, rest, excl, kw = _pair_cases()[kind]
    n = x.shape[0]
    mask = np.ones(n, bool)
    rest_j = None if rest is None else jnp.asarray(rest)
    table = neighbor_list(jnp.asarray(x), jnp.asarray(mask), capacity=64, rest_positions=rest_j,
                          exclusion_radius=excl, **kw)
    assert not bool(table.overflow)
    pi, pj, count, _ = xpbd.pair_list(table, 100_000)
    want = {(a, b) for a, b in zip(np.asarray(pi).tolist(), np.asarray(pj).tolist()) if b < n}
    pairs = neighbor_pairs(jnp.asarray(x), jnp.asarray(mask), capacity=100_000, per_particle=64,
                           rest_positions=rest_j, exclusion_radius=excl, **kw)
    got = _pair_set(pairs, n)
    assert len(got) == len(set(got)) == int(pairs.count) == int(count) > 100
    assert set(got) == want
    cert, poss = reference(x, mask, kw["radius"], rest, excl)
    sure = {(a, b) for a in range(n) for b in cert[a] if a < b}
    maybe = {(a, b) for a in range(n) for b in poss[a] if a < b}
    assert sure <= set(got) <= maybe
    assert not bool(pairs.overflow)
    if kind != "collisions":  # with three buckets every particle reads them all either way
        assert int(pairs.max_candidates) < 0.75 * int(table.max_candidates)


def test_pairs_capacities_exact_and_one_short():
    """Each budget at the largest value it must hold gives the full pairs and no overflow; one
    less is an overflow whose pairs are still true pairs (fewer, where a pair budget was cut)."""
    x, rest, excl, kw = _pair_cases()["folded"]
    n = x.shape[0]
    args = (jnp.asarray(x), jnp.ones(n, bool))
    kw = dict(kw, rest_positions=jnp.asarray(rest), exclusion_radius=excl)
    full = neighbor_pairs(*args, capacity=100_000, per_particle=64, **kw)
    everything = set(_pair_set(full, n))
    m, k, c, most = (int(full.count), int(full.max_pairs), int(full.max_cell_count), int(full.max_candidates))
    exact = neighbor_pairs(*args, capacity=m, per_particle=k, candidate_capacity=most,
                           **dict(kw, cell_capacity=c))
    assert not bool(exact.overflow) and set(_pair_set(exact, n)) == everything
    for field in ("count", "max_pairs", "max_cell_count", "max_candidates"):
        assert int(getattr(exact, field)) == int(getattr(full, field)), field
    short = {
        "pairs": dict(capacity=m - 1, per_particle=k),
        "per_particle": dict(capacity=m, per_particle=k - 1),
        "candidates": dict(capacity=m, per_particle=k, candidate_capacity=most - 1),
        "cell": dict(capacity=m, per_particle=k, cell_capacity=c - 1),
    }
    for name, budget in short.items():
        cut = neighbor_pairs(*args, **{**kw, **budget})
        kept = set(_pair_set(cut, n))
        assert bool(cut.overflow), name
        # A pair past a pair budget is dropped; a candidate past a read budget may be no pair.
        assert kept < everything if name in ("pairs", "per_particle") else kept <= everything, name


def test_pairs_under_vmap_with_masks_and_radii():
    """Batched, with masked particles (NaN positions) and per-scene radii: each scene equals its
    own call, and masked particles are in no pair."""
    rng = np.random.default_rng(23)
    b, n = 4, 400
    xs = np.stack([clustered_cloud(rng, n, clusters=5, spread=0.04) for _ in range(b)])
    masks = rng.uniform(size=(b, n)) < 0.85
    xs[~masks] = np.nan
    radii = np.linspace(0.02, 0.035, b).astype(np.float32)
    build = lambda x, m, r: neighbor_pairs(x, m, radius=r, capacity=4096, per_particle=32,  # noqa: E731
                                           cell_capacity=32, table_size=1024, candidate_capacity=96)
    batched = jax.jit(jax.vmap(build))(jnp.asarray(xs), jnp.asarray(masks), jnp.asarray(radii))
    assert not np.any(np.asarray(batched.overflow))
    for k in range(b):
        one = build(jnp.asarray(xs[k]), jnp.asarray(masks[k]), radii[k])
        for a, o in zip(jax.tree.leaves(jax.tree.map(lambda v: v[k], batched)), jax.tree.leaves(one)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(o))
        got = _pair_set(one, n)
        assert len(got) > 100 and not np.isin(np.flatnonzero(~masks[k]), np.asarray(got)).any()
        cert, poss = reference(np.where(masks[k][:, None], xs[k], 0.0), masks[k], float(radii[k]))
        assert {(a, c) for a in range(n) for c in cert[a] if a < c} <= set(got)
        assert set(got) <= {(a, c) for a in range(n) for c in poss[a] if a < c}
