"""Fixed-capacity particle neighbour lists (cell grid + spatial hash) for cloth self-collision.

Shape glossary: P particles (padded; ``mask`` marks the real ones), K neighbour ``capacity``,
C ``cell_capacity`` (particles read per hash bucket), T ``table_size`` (hash buckets), L
``candidate_capacity`` (candidates read per particle, at most 27 C).

In the style of jax-md's neighbour lists: every shape is fixed by the static arguments, and
nothing is truncated silently; ``NeighborList.overflow`` says when a list or a bucket was cut,
and ``count`` / ``max_cell_count`` say by how much, so the caller can grow the capacities
(recompiling) and rebuild. :func:`check_overflow` is the host-side check.

A list is meant to be built once per frame and reused over that frame's substeps, so build it
with ``radius`` = contact distance + a skin margin that covers the motion within a frame.

Construction (:func:`neighbor_list`):
  1. Cells of edge ``radius * (1 + CELL_PAD)`` (so that any pair closer than ``radius`` lies in
     adjacent cells even after float rounding); integer cell coordinates, taken relative to the
     smallest valid corner so that they stay small.
  2. Each cell is hashed into one of T buckets; masked particles go to an extra bucket T that
     is never read. A collision only puts more particles into a bucket (extra candidates that
     the distance test rejects), never loses any.
  3. Particles are sorted by bucket and bucket starts found with ``searchsorted``.
  4. A per-particle kernel (lifted with ``vmap``) reads the first C particles of each of its 27
     neighbour cells' buckets, dropping repeated buckets (27 cells may hash to one bucket),
     keeps those within ``radius`` (and not excluded at rest), and packs them (a running sum
     over the candidates places each, so only K keys are sorted), in increasing order, padded
     with the sentinel P. Positions, rest positions and indices are read as one 8-float row per
     candidate from a table in bucket order.

Cost per particle: 27 * C candidate slots (gathered, tested and sorted), of which a cloth fills
few: C must cover the fullest bucket (a gown bunched at the elbow put 23 particles in one), but
a particle's 27 buckets hold a few dozen in all. With ``candidate_capacity`` L < 27 C the
kernel instead reads only the occupied slots, packed into L: a running sum of the 27 bucket
occupancies maps candidate t to its bucket and slot (a binary search over 27 sums), so the
gathers, distance tests and the final sort run over L slots, not 27 C. A particle whose buckets
hold more than L sets the overflow (``max_candidates`` says how many), like a full bucket.
On a CPU, paper-sized gown states from a rollout (K = 64, C = 32: 864 slots; at most 171
candidates) took 1.35x less time at L = 416 and 2.3x less at L = 256 (RESULTS.md).

Memory O(P * L) at peak (vmap materialises the candidates of all particles at once), so the
time grows linearly in L (or C): keep them near the real occupancy (``max_candidates``,
``max_cell_count``). Measured on one H100 (jit + vmap, K = 32, C = 8, T = 2 P, no L, a wavy
noisy sheet): 256 scenes x 2500 particles in 7.3 ms, 64 x 5000 in 3.7 ms (C = 16 doubles both);
the brute-force path took 93 ms / 144 ms.

Distances are compared squared (``d^2 < radius^2``): no square root, hence no norm to guard.
The outputs are integers; positions go through ``stop_gradient``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax import packing
from vhr_jax.packing import pack_slots

#: Relative enlargement of the cell edge over ``radius`` [-]. It absorbs the rounding of
#: ``x / cell`` (relative error ~1e-7 per cell coordinate, with coordinates taken from the
#: cloud's corner), so a pair with ``|x_i - x_j| < radius`` never lands two cells apart.
CELL_PAD = 1e-3

#: The 27 integer cell offsets {-1, 0, 1}^3, (27, 3).
_OFFSETS = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)

#: Large primes of the classic spatial hash (Teschner et al. 2003), as uint32.
_PRIMES = np.array([73856093, 19349663, 83492791], dtype=np.uint32)


@struct.dataclass
class NeighborList:
    """Neighbours of every particle, at most K each.

    Under ``vmap`` over scenes every field gains a leading batch axis.

    Attributes:
      idx: (P, K) int32 neighbour indices, in increasing order, padded with the sentinel P
        (so ``x_padded = concat([x, far_point])`` can be gathered without a mask). When a
        particle has more than K neighbours (an overflow), the K kept are the first found
        (``selection="compact"``, the default) or those of smallest index (``"sort"``).
      count: (P,) int32 true number of neighbours within ``radius`` (may exceed K); 0 for
        masked particles. Exact unless ``cell_overflow`` (then a lower bound).
      overflow: () bool, some particle had more than K neighbours or some bucket more than C
        particles: the list is incomplete, rebuild with larger capacities.
      cell_overflow: () bool, some hash bucket held more than C particles (C too small, or
        ``table_size`` too small so that many cells collide).
      max_cell_count: () int32 largest bucket occupancy (0 for the brute-force path).
      max_candidates: () int32 most candidates one particle read: the particles, at most C
        per bucket, of its distinct neighbour buckets (0 for the brute-force path). Above
        ``candidate_capacity`` the list is incomplete (``overflow``).
    """

    idx: jax.Array
    count: jax.Array
    overflow: jax.Array
    cell_overflow: jax.Array
    max_cell_count: jax.Array
    max_candidates: jax.Array

    @property
    def capacity(self) -> int:
        return self.idx.shape[-1]

    @property
    def neighbor_mask(self) -> jax.Array:
        """(P, K) bool, which slots of ``idx`` hold a real neighbour."""
        return self.idx < self.idx.shape[-2]


def _first_k(key: jax.Array, k: int, sentinel: int) -> jax.Array:
    """The k smallest entries of an int32 vector, ascending; unused slots hold ``sentinel``.

    A plain sort of the row: on an H100 it timed the same as ``lax.top_k`` and as a
    threshold-search + compaction (the candidate gathers dominate), and on CPU it beat
    ``lax.top_k`` by up to 4x.
    """
    n = key.shape[-1]
    if k > n:
        key = jnp.concatenate([key, jnp.full((k - n,), sentinel, key.dtype)])
    return jnp.sort(key)[:k]


def _compact_k(hit: jax.Array, j: jax.Array, k: int, sentinel: int) -> jax.Array:
    """The entries of j where hit, at most k of them in the order found, then sorted ascending;
    unused slots hold ``sentinel``. The same as ``_first_k`` of ``where(hit, j, sentinel)``
    whenever at most k entries hit (distinct j); with more (an overflow) it keeps the first k
    found. A running sum places each hit and a dropped scatter packs them, so the sort runs over
    k keys instead of all candidates."""
    slot = pack_slots(hit, k)
    out = jnp.full((k,), sentinel, jnp.int32).at[slot].set(j.astype(jnp.int32), mode="drop")
    return jnp.sort(out)


def _excluded(rest_i, rest_j, exclusion_radius):
    """Whether candidate pairs are mesh neighbours at rest (closer than ``exclusion_radius``)."""
    d = rest_j - rest_i
    return jnp.sum(d * d, axis=-1) < exclusion_radius * exclusion_radius


def _cell_hash(cell: jax.Array, table_size: int) -> jax.Array:
    """Bucket in [0, table_size) of integer cell coordinates (..., 3), int32."""
    c = cell.astype(jnp.uint32) * _PRIMES
    h = c[..., 0] ^ c[..., 1] ^ c[..., 2]
    return (h % np.uint32(table_size)).astype(jnp.int32)


def _check_args(x, mask, capacity, rest_positions):
    if x.ndim != 2 or x.shape[-1] != 3:
        raise ValueError(f"x must be (P, 3), got {x.shape}")
    if mask.shape != x.shape[:1]:
        raise ValueError(f"mask must be ({x.shape[0]},), got {mask.shape}")
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if rest_positions is not None and rest_positions.shape != x.shape:
        raise ValueError(f"rest_positions must be {x.shape}, got {rest_positions.shape}")


#: How a particle's neighbours are picked from its candidates: "compact" packs the hits with a
#: running sum and sorts K keys (``_compact_k``); "sort" sorts all its candidate keys
#: (``_first_k``). The same list unless a particle has more than K neighbours (an overflow).
SELECTIONS = ("compact", "sort")


@functools.partial(jax.jit, static_argnames=("capacity", "cell_capacity", "table_size", "candidate_capacity",
                                             "selection"))
def neighbor_list(
    x: jax.Array,
    mask: jax.Array,
    *,
    radius,
    capacity: int,
    cell_capacity: int,
    table_size: int,
    rest_positions: jax.Array | None = None,
    exclusion_radius=0.0,
    candidate_capacity: int | None = None,
    selection: str = "compact",
) -> NeighborList:
    """Neighbour lists of all particles from a hashed cell grid.

    Pairs (i, j), i != j, both valid, with ``|x_i - x_j| < radius`` and (when ``rest_positions``
    is given) ``|rest_i - rest_j| >= exclusion_radius``; listed in both directions.

    Static (changing them recompiles): ``capacity``, ``cell_capacity``, ``table_size``,
    ``candidate_capacity``, the shapes, and whether ``rest_positions`` is given. Dynamic (may
    be traced, batched under vmap): ``x``, ``mask``, ``radius`` (the cell edge follows it, so
    the grid is rebuilt from it each call), ``rest_positions``, ``exclusion_radius``.

    Args:
      x: (P, 3) positions [m].
      mask: (P,) bool, valid particles; the others never appear as query or neighbour and
        their positions are ignored (may be anything, NaN included).
      radius: neighbour distance [m], > 0.
      capacity: K, neighbours stored per particle.
      cell_capacity: C, particles read per hash bucket; a bucket with more sets the overflow.
        A flat sheet of spacing h has about (radius / h)^2 particles per cell per layer.
      table_size: T, number of hash buckets; about 2 P (a power of two or not) keeps
        collisions rare. Collisions never lose neighbours but fill buckets (C).
      rest_positions: optional (P, 3) rest positions [m] for the exclusion test.
      exclusion_radius: pairs closer than this at rest are dropped [m]; ignored without
        ``rest_positions``.
      candidate_capacity: L, candidates read per particle (module docstring, step 4); None
        (or >= 27 C) reads all 27 C slots. The same list either way unless a particle has more
        than L candidates, which sets ``overflow``.
      selection: ``SELECTIONS``; which K neighbours a particle with more than K keeps (an
        overflow): "compact" the first K found, "sort" the K of smallest index.

    Returns:
      the :class:`NeighborList`.
    """
    _check_args(x, mask, capacity, rest_positions)
    if cell_capacity < 1 or table_size < 1:
        raise ValueError(
            f"cell_capacity and table_size must be >= 1, got {cell_capacity}, {table_size}"
        )
    if candidate_capacity is not None and candidate_capacity < 1:
        raise ValueError(f"candidate_capacity must be >= 1 or None, got {candidate_capacity}")
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    slots = 27 * cell_capacity
    packed = candidate_capacity is not None and candidate_capacity < slots
    grid = _grid(x, mask, radius, table_size, rest_positions)
    n, x, cell, mask = grid.n, grid.x, grid.cell, grid.mask
    offsets = jnp.asarray(_OFFSETS, jnp.int32)
    read_candidates = _candidate_reader(grid, 27, cell_capacity, candidate_capacity if packed else None)

    def kernel(i, xi, cell_i, valid_i, rest_i):
        """Neighbours of one particle: (K,) indices, the true count and its candidate count."""
        b = _cell_hash(cell_i + offsets, table_size)  # (27,)
        s, read, read_count = read_candidates(b)
        row = grid.table[s]  # (S, 8)
        j = jax.lax.bitcast_convert_type(row[:, grid.index_column], jnp.int32)
        d = row[:, :3] - xi
        hit = read & (jnp.sum(d * d, axis=-1) < grid.r2) & (j != i) & valid_i
        if rest_positions is not None:
            hit = hit & ~_excluded(rest_i, row[:, 3:6], exclusion_radius)
        count = jnp.sum(hit, dtype=jnp.int32)
        if selection == "compact":
            picked = _compact_k(hit, j, capacity, n)
        else:
            picked = _first_k(jnp.where(hit, j, n), capacity, n)
        return picked, count, jnp.where(valid_i, read_count, 0)

    rest_q = jnp.zeros_like(x) if rest_positions is None else grid.rest
    idx, count, read_count = jax.vmap(kernel)(jnp.arange(n, dtype=jnp.int32), x, cell, mask, rest_q)
    max_cell_count = jnp.max(grid.occupancy)
    max_candidates = jnp.max(read_count).astype(jnp.int32)
    cell_overflow = max_cell_count > cell_capacity
    overflow = jnp.any(count > capacity) | cell_overflow
    if packed:
        overflow = overflow | (max_candidates > candidate_capacity)
    return NeighborList(
        idx=idx,
        count=count,
        overflow=overflow,
        cell_overflow=cell_overflow,
        max_cell_count=max_cell_count.astype(jnp.int32),
        max_candidates=max_candidates,
    )


class _Grid(NamedTuple):
    """A cloud hashed into cell buckets (``neighbor_list``, steps 1-3), shared by both searches."""

    n: int
    x: jax.Array  # (P, 3) positions, masked ones at 0, no gradient
    mask: jax.Array  # (P,) bool
    rest: jax.Array | None  # (P, 3) rest positions, no gradient
    r2: jax.Array  # () radius^2
    corner: jax.Array  # (3,) the cells' origin
    inv_cell: jax.Array  # () 1 / cell edge
    cell: jax.Array  # (P, 3) int32 cell coordinates
    start: jax.Array  # (T + 1,) int32 first slot of each bucket in bucket order
    occupancy: jax.Array  # (T,) int32 particles per bucket
    table: jax.Array  # (P, 8) rows in bucket order: position, rest position (if any), index bits
    index_column: int  # the table column holding the index


def _cells(x, corner, inv_cell):
    """Integer cell coordinates (..., 3) of positions x: one formula for queries and candidates."""
    return jnp.floor((x - corner) * inv_cell).astype(jnp.int32)


def _grid(x, mask, radius, table_size: int, rest_positions) -> _Grid:
    n = x.shape[0]
    mask = mask.astype(bool)
    x = jnp.where(mask[:, None], jax.lax.stop_gradient(x), 0.0)
    radius = jnp.asarray(radius, x.dtype)

    # Integer cells relative to the cloud's smallest valid corner (keeps x / cell small).
    corner = jnp.min(jnp.where(mask[:, None], x, jnp.inf), axis=0)
    corner = jnp.where(jnp.isfinite(corner), corner, 0.0)
    inv_cell = 1.0 / (radius * (1.0 + CELL_PAD))
    cell = _cells(x, corner, inv_cell)  # (P, 3)
    bucket = jnp.where(mask, _cell_hash(cell, table_size), table_size)  # masked -> bucket T

    # Sort by bucket (stable, for reproducible slots: the table's final per-particle sort fixes
    # its order alone, the pairs keep the order found).
    sorted_bucket, order = jax.lax.sort(
        (bucket, jnp.arange(n, dtype=jnp.int32)), num_keys=1, is_stable=True
    )
    start = packing.searchsorted(sorted_bucket, jnp.arange(table_size + 1, dtype=jnp.int32))
    start = start.astype(jnp.int32)
    occupancy = start[1:] - start[:-1]  # (T,) particles per bucket (masked bucket excluded)
    # One gather table in bucket order, a row per particle: position, rest position (if any) and
    # the particle's index (its int32 bits), padded to 8 floats: a candidate is one 32-byte load.
    columns = [x, jax.lax.bitcast_convert_type(jnp.arange(n, dtype=jnp.int32), x.dtype)[:, None]]
    rest = None
    if rest_positions is not None:
        rest = jax.lax.stop_gradient(rest_positions).astype(x.dtype)
        columns.insert(1, rest)
    width = sum(c.shape[1] for c in columns)
    columns.append(jnp.zeros((n, -width % 8), x.dtype))
    table = jnp.concatenate(columns, axis=1)[order]  # (P, 8)
    return _Grid(n=n, x=x, mask=mask, rest=rest, r2=radius * radius, corner=corner, inv_cell=inv_cell,
                 cell=cell, start=start, occupancy=occupancy, table=table,
                 index_column=6 if rest_positions is not None else 3)


def _candidate_reader(grid: _Grid, cells: int, cell_capacity: int, candidate_capacity: int | None):
    """``read(b)`` for a particle's `cells` buckets b (cells,): its candidates' table slots (S,),
    which of them to read (S,) and their count; buckets repeated in b are read once. S = cells
    x C, or L = `candidate_capacity` packed slots."""
    slot = jnp.arange(cell_capacity, dtype=jnp.int32)
    earlier = jnp.tril(jnp.ones((cells, cells), bool), k=-1)  # earlier[o, p]: p < o
    last = max(grid.n - 1, 0)

    def read(b):
        repeated = jnp.any((b[:, None] == b[None, :]) & earlier, axis=1)  # bucket seen before
        held = jnp.where(repeated, 0, jnp.minimum(grid.occupancy[b], cell_capacity))  # (cells,)
        if candidate_capacity is None:
            s = (grid.start[b][:, None] + slot).reshape(-1)  # (cells C,)
            return jnp.minimum(s, last), (slot < held[:, None]).reshape(-1), jnp.sum(held)
        ends = jnp.cumsum(held)  # candidate t lies in bucket o with ends[o-1] <= t < ends[o]
        t = jnp.arange(candidate_capacity, dtype=jnp.int32)
        # Slot t of bucket o is table slot start[b[o]] + t - (ends[o] - held[o]).
        s = packing.select_run(grid.start[b] - (ends - held), ends, t) + t
        return jnp.minimum(s, last), t < ends[-1], ends[-1]

    return read


#: The cell itself and the 13 offsets of a half shell (first nonzero component +1), (14, 3):
#: for two adjacent cells exactly one holds the other at an offset in this set.
_HALF_OFFSETS = np.concatenate([np.zeros((1, 3), np.int64), [o for o in _OFFSETS if tuple(o) > (0, 0, 0)]])


@struct.dataclass
class NeighborPairs:
    """The distinct pairs (i < j) within ``radius``, packed into M slots (``neighbor_pairs``).

    Under ``vmap`` over scenes every field gains a leading batch axis.

    Attributes:
      i, j: (M,) int32 pair ends, i < j, the first ``min(count, M)`` real and the rest the
        sentinel P, grouped by the end that found the pair (in index order).
      count: () int32 true number of pairs (may exceed M). Exact unless a capacity overflowed.
      overflow: () bool, a capacity was too small (pairs, per-particle pairs, a bucket, the
        candidates): some pairs are missing.
      max_pairs: () int32 most pairs one particle found (its half-shell neighbours).
      max_cell_count: () int32 largest bucket occupancy.
      max_candidates: () int32 most candidates one particle read from its 14 buckets.
    """

    i: jax.Array
    j: jax.Array
    count: jax.Array
    overflow: jax.Array
    max_pairs: jax.Array
    max_cell_count: jax.Array
    max_candidates: jax.Array


@functools.partial(jax.jit, static_argnames=("capacity", "per_particle", "cell_capacity", "table_size",
                                             "candidate_capacity"))
def neighbor_pairs(
    x: jax.Array,
    mask: jax.Array,
    *,
    radius,
    capacity: int,
    per_particle: int,
    cell_capacity: int,
    table_size: int,
    rest_positions: jax.Array | None = None,
    exclusion_radius=0.0,
    candidate_capacity: int | None = None,
) -> NeighborPairs:
    """The pairs of ``neighbor_list`` (i < j, each once) found over a half shell of cells.

    The same grid as ``neighbor_list``, but each particle reads only its own cell's bucket and
    those of 13 of its 26 neighbour cells (a half shell: for two adjacent cells, exactly one
    holds the other at one of these offsets), and keeps a candidate only if its own cell is
    one of these 13 offsets away (a bucket holds every cell hashed to it) or, in the same cell,
    if its index is larger. So every pair is found once, by one of its ends, from 14
    of 27 buckets: about half the candidates of the table and none of its mirrored entries.
    (Buckets hashed to by several of the 14 cells are read once; a candidate is judged by its
    own cell, so hash collisions neither lose nor repeat a pair.)

    Static: ``capacity`` (M, pairs kept), ``per_particle`` (pairs one particle may find),
    ``cell_capacity`` (C), ``table_size`` (T), ``candidate_capacity`` (L, candidates read per
    particle over its 14 buckets; None or >= 14 C reads every slot), the shapes, and whether
    ``rest_positions`` is given. Dynamic: as ``neighbor_list``.

    Returns:
      the :class:`NeighborPairs`, its ``overflow`` set when any capacity was short.
    """
    _check_args(x, mask, per_particle, rest_positions)
    if capacity < 1 or cell_capacity < 1 or table_size < 1:
        raise ValueError(f"capacity, cell_capacity and table_size must be >= 1, got {capacity}, "
                         f"{cell_capacity}, {table_size}")
    if candidate_capacity is not None and candidate_capacity < 1:
        raise ValueError(f"candidate_capacity must be >= 1 or None, got {candidate_capacity}")
    cells = len(_HALF_OFFSETS)
    packed = candidate_capacity is not None and candidate_capacity < cells * cell_capacity
    grid = _grid(x, mask, radius, table_size, rest_positions)
    n, x, cell, mask = grid.n, grid.x, grid.cell, grid.mask
    offsets = jnp.asarray(_HALF_OFFSETS, jnp.int32)
    read_candidates = _candidate_reader(grid, cells, cell_capacity, candidate_capacity if packed else None)

    def kernel(i, xi, cell_i, valid_i, rest_i):
        """Pairs one particle finds: (per_particle,) partners, their true count, its candidates."""
        s, read, read_count = read_candidates(_cell_hash(cell_i + offsets, table_size))
        row = grid.table[s]  # (S, 8)
        j = jax.lax.bitcast_convert_type(row[:, grid.index_column], jnp.int32)
        d = row[:, :3] - xi
        # The candidate's cell relative to this one: kept if it is in the half shell (or the
        # cell itself and j > i). Its bucket was read once whichever offset hashed to it.
        rel = _cells(row[:, :3], grid.corner, grid.inv_cell) - cell_i
        order = 9 * rel[:, 0] + 3 * rel[:, 1] + rel[:, 2]  # lexicographic sign for rel in {-1, 0, 1}^3
        ahead = jnp.all(jnp.abs(rel) <= 1, axis=-1) & ((order > 0) | ((order == 0) & (j > i)))
        hit = read & ahead & (jnp.sum(d * d, axis=-1) < grid.r2) & valid_i
        if rest_positions is not None:
            hit = hit & ~_excluded(rest_i, row[:, 3:6], exclusion_radius)
        count = jnp.sum(hit, dtype=jnp.int32)
        partner = jnp.full((per_particle,), n, jnp.int32).at[pack_slots(hit, per_particle)].set(j, mode="drop")
        return partner, count, jnp.where(valid_i, read_count, 0)

    rest_q = jnp.zeros_like(x) if rest_positions is None else grid.rest
    ids = jnp.arange(n, dtype=jnp.int32)
    partner, count, read_count = jax.vmap(kernel)(ids, x, cell, mask, rest_q)
    first = jnp.broadcast_to(ids[:, None], partner.shape).reshape(-1)
    second = partner.reshape(-1)
    keep = second < n
    slot = pack_slots(keep, capacity)
    put = lambda v: jnp.full((capacity,), n, jnp.int32).at[slot].set(v, mode="drop")  # noqa: E731
    total = jnp.sum(count, dtype=jnp.int32)
    max_pairs = jnp.max(count).astype(jnp.int32)
    max_cell_count = jnp.max(grid.occupancy).astype(jnp.int32)
    max_candidates = jnp.max(read_count).astype(jnp.int32)
    overflow = (total > capacity) | (max_pairs > per_particle) | (max_cell_count > cell_capacity)
    if packed:
        overflow = overflow | (max_candidates > candidate_capacity)
    return NeighborPairs(i=put(jnp.minimum(first, second)), j=put(jnp.maximum(first, second)), count=total,
                         overflow=overflow, max_pairs=max_pairs, max_cell_count=max_cell_count,
                         max_candidates=max_candidates)


@functools.partial(jax.jit, static_argnames=("capacity",))
def neighbor_list_brute_force(
    x: jax.Array,
    mask: jax.Array,
    radius,
    capacity: int,
    rest_positions: jax.Array | None = None,
    exclusion_radius=0.0,
) -> NeighborList:
    """Same result as :func:`neighbor_list` by testing all P^2 pairs; for small P (a few hundred).

    Static: ``capacity``, shapes, whether ``rest_positions`` is given. Memory O(P^2).
    ``cell_overflow`` is always False, ``max_cell_count`` and ``max_candidates`` 0.
    """
    _check_args(x, mask, capacity, rest_positions)
    n = x.shape[0]
    mask = mask.astype(bool)
    x = jnp.where(mask[:, None], jax.lax.stop_gradient(x), 0.0)
    radius = jnp.asarray(radius, x.dtype)
    r2 = radius * radius
    j = jnp.arange(n, dtype=jnp.int32)

    def kernel(i, xi, valid_i, rest_i):
        d = x - xi
        hit = (jnp.sum(d * d, axis=-1) < r2) & (j != i) & valid_i & mask
        if rest_positions is not None:
            hit = hit & ~_excluded(rest_i, rest_positions, exclusion_radius)
        return _first_k(jnp.where(hit, j, n), capacity, n), jnp.sum(hit, dtype=jnp.int32)

    rest_q = jnp.zeros_like(x) if rest_positions is None else rest_positions
    idx, count = jax.vmap(kernel)(j, x, mask, rest_q)
    return NeighborList(
        idx=idx,
        count=count,
        overflow=jnp.any(count > capacity),
        cell_overflow=jnp.zeros((), bool),
        max_cell_count=jnp.zeros((), jnp.int32),
        max_candidates=jnp.zeros((), jnp.int32),
    )


def check_overflow(nl: NeighborList, capacity: int, candidate_capacity: int | None = None) -> None:
    """Host check: raise ``ValueError`` if the list (or any list of a batch) was truncated.

    The message names the largest neighbour count against ``capacity`` and, when a bucket
    overflowed, the largest bucket occupancy, and when a particle read more candidates than
    ``candidate_capacity`` (pass the one the list was built with), their largest number.
    Forces a device-to-host transfer; call it outside jit (e.g. once per frame or per rollout).
    """
    overflow = bool(np.any(np.asarray(nl.overflow)))
    if not overflow:
        return
    max_count = int(np.max(np.asarray(nl.count))) if np.size(nl.count) else 0
    msg = f"neighbour list overflow: largest neighbour count {max_count} > capacity {capacity}"
    if max_count <= capacity:
        msg = f"neighbour list overflow: largest neighbour count {max_count} (capacity {capacity})"
    if bool(np.any(np.asarray(nl.cell_overflow))):
        max_cell = int(np.max(np.asarray(nl.max_cell_count)))
        msg += (
            f"; a hash bucket held {max_cell} particles > cell_capacity (raise cell_capacity "
            "or table_size; counts may then be underestimated)"
        )
    max_candidates = int(np.max(np.asarray(nl.max_candidates)))
    if candidate_capacity is not None and max_candidates > candidate_capacity:
        msg += (
            f"; a particle had {max_candidates} candidates > candidate_capacity {candidate_capacity} "
            "(raise candidate_capacity; counts may then be underestimated)"
        )
    raise ValueError(msg)
