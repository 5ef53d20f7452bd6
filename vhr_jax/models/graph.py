"""Padded radius graphs over an observed point cloud, as ``jraph.GraphsTuple`` (VHR paper Sec. IV-B).

The paper's graph: an edge j -> k wherever ``|x_j - x_k| < alpha`` (alpha = 3.75 cm) and at
least one end is a cloth point, in both directions, no self loops. Shape glossary: N points,
E edge capacity, C points read per hash bucket, T hash buckets.

Layout (the jraph padding convention, built inside jit): the graph has N + 1 nodes, the last
one a padding node in its own padding graph (``n_node = [N, 1]``); the first
``min(count, E)`` edge slots hold real edges, the rest are padding edges from and to node N
(``n_edge = [real, E - real]``), so sum aggregation sends their messages to the padding node,
which is dropped. Masked points stay nodes of the real graph but get no edge. The slots are in
receiver order: ``receivers`` is non-decreasing (real edges grouped by receiver, then the padding
edges at node N), and stays so through :func:`concatenate_frames` and :func:`compact_batch_edges`.
Sum aggregation over the receivers is then a scatter over sorted indices
(``jax.ops.segment_sum(..., indices_are_sorted=True)``), which XLA's GPU scatter emitter sums run
by run in registers, one atomic add per run, instead of one per edge (``vhr_jax.models.gns``).

Construction (both give the same edge set; :class:`GraphMethod`):

- ``BRUTE_FORCE``: all N^2 pairs in one fused comparison, then ``packing.nonzero(size=E)``.
- ``CELL_LIST``: points sorted by hashed cell (edge >= alpha), each point reads the first C
  points of the 27 neighbouring cells' buckets, then the hits are compacted the same way.
  A bucket holding more than C points sets ``cell_overflow``. With a candidate capacity L
  (``radius_edges(candidate_capacity=L)``, ``GNSConfig.cell_candidates``) a point reads only the
  occupied slots of its buckets, packed into L, instead of all 27 C (864 at C = 32, most of
  them empty); a point whose buckets hold more than L sets ``cell_overflow`` too.

Measured on a shared 2-core CPU at dressing size (the benchmark's synthetic scene: 2,629
points, 35,508 edges; jit, float32, median of 10 calls): brute force 130-230 ms, cell list
24-40 ms with C = 16 (C = 32: 60-130 ms); ``experiments/bench_models.py`` times both on the
GPU (``graph_build`` rows). A bucket over C is flagged, never silent. Either is small beside the GNS forward pass it feeds
(about 1 s per dressing frame on that CPU). The default, ``GraphMethod.AUTO``, picks by
the static capacity N (:data:`BRUTE_FORCE_MAX_POINTS`).

Positions go through ``stop_gradient`` here: the edge set is piecewise constant in them. The
edge features (:func:`graph_from_edges`) are differentiable.

Host-side helpers (:func:`check_edge_capacity`, :func:`edge_capacity_for`,
:func:`pad_graphs`) run on concrete arrays outside jit; ``pad_graphs`` uses jraph's own
``batch`` and ``pad_with_graphs``, which run on the host.
"""

from __future__ import annotations

import enum
from typing import Sequence

import jax
import jax.numpy as jnp
import jraph
import numpy as np
from flax import struct

from vhr_jax import packing, safe
from vhr_jax.sense.observation import PointKind

#: The paper's connectivity radius alpha [m].
CONNECTIVITY_RADIUS = 0.0375

#: Relative enlargement of the cell edge over the radius [-], so that float rounding of
#: ``x / cell`` never puts a pair closer than the radius two cells apart.
CELL_PAD = 1e-3

#: The 27 integer cell offsets {-1, 0, 1}^3, (27, 3).
_OFFSETS = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), -1).reshape(-1, 3)

#: Primes of the classic spatial hash (Teschner et al. 2003), as uint32.
_PRIMES = np.array([73856093, 19349663, 83492791], dtype=np.uint32)


#: ``GraphMethod.AUTO`` uses the brute force up to this many points (capacity N), the cell
#: list above. On the CPU the brute force won at bathing size (194 points: 1.2 ms against
#: 3.9 ms) and lost at primitive size (724 points: 20 ms against 13 ms) and at dressing size
#: (2,629 points: about 5x slower).
BRUTE_FORCE_MAX_POINTS = 512


class GraphMethod(enum.Enum):
    """How the candidate pairs are found (static)."""

    BRUTE_FORCE = "brute_force"
    CELL_LIST = "cell_list"
    #: Brute force for N <= ``BRUTE_FORCE_MAX_POINTS``, else the cell list.
    AUTO = "auto"


@struct.dataclass
class RadiusEdges:
    """The directed edges of one radius graph, padded to a capacity E.

    Attributes:
      senders: (E,) int32 sender node per slot; padding slots hold N (the padding node).
      receivers: (E,) int32 receiver node per slot, non-decreasing (module docstring: Layout);
        padding slots hold N.
      mask: (E,) bool, real edges.
      count: () int32 true number of edges, which may exceed E (then the first E in row-major
        order of (receiver, slot) are kept). A lower bound when ``cell_overflow``.
      cell_overflow: () bool, a hash bucket held more than C points, or a point's 27 buckets more
        than the L candidates read (cell list only), so some edges may be missing.
      max_candidates: () int32, the most candidates a valid point's buckets held (at most C each; cell
        list only, 0 for the brute force): size L from it.
    """

    senders: jax.Array
    receivers: jax.Array
    mask: jax.Array
    count: jax.Array
    cell_overflow: jax.Array
    max_candidates: jax.Array

    @property
    def capacity(self) -> int:
        return self.senders.shape[-1]

    @property
    def overflow(self) -> jax.Array:
        """() bool, some edges were dropped: grow ``edge_capacity`` (or ``cell_capacity``)."""
        return (self.count > self.capacity) | self.cell_overflow


def _edge_rule(kind_i, kind_j, valid_i, valid_j):
    """Whether a pair within the radius is an edge: both valid and at least one cloth end."""
    cloth = int(PointKind.CLOTH)
    return valid_i & valid_j & ((kind_i == cloth) | (kind_j == cloth))


def _compact(hit: jax.Array, targets: jax.Array, edge_capacity: int, n: int):
    """Row-major compaction of an (N, M) hit matrix into E (sender, receiver) slots.

    Row i's hits become the edges into point i (receiver i, sender ``targets[i, col]``), so the
    receivers come out non-decreasing. The relation is symmetric (a pair within the radius is an
    edge both ways), so this is the same edge set as reading row i as the edges out of i.
    """
    rows, cols = packing.nonzero(hit, size=edge_capacity, fill_value=(n, 0))
    real = rows < n
    receivers = rows.astype(jnp.int32)
    senders = jnp.where(real, targets[jnp.minimum(rows, n - 1), cols], n).astype(jnp.int32)
    return senders, receivers, real


def _brute_force(x, kind, mask, r2, edge_capacity):
    n = x.shape[0]
    d = x[:, None, :] - x[None, :, :]
    d2 = jnp.sum(d * d, axis=-1)  # exactly symmetric: (a - b)^2 == (b - a)^2 in IEEE
    hit = (d2 < r2) & _edge_rule(kind[:, None], kind[None, :], mask[:, None], mask[None, :])
    hit = hit & ~jnp.eye(n, dtype=bool)
    targets = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (n, n))
    senders, receivers, real = _compact(hit, targets, edge_capacity, n)
    count = jnp.sum(hit, dtype=jnp.int32)
    return senders, receivers, real, count, jnp.zeros((), bool), jnp.zeros((), jnp.int32)


def _cell_hash(cell: jax.Array, table_size: int) -> jax.Array:
    c = cell.astype(jnp.uint32) * _PRIMES
    return ((c[..., 0] ^ c[..., 1] ^ c[..., 2]) % np.uint32(table_size)).astype(jnp.int32)


def _cell_list(x, kind, mask, radius, r2, edge_capacity, cell_capacity, table_size, candidate_capacity):
    n = x.shape[0]
    corner = jnp.min(jnp.where(mask[:, None], x, jnp.inf), axis=0)
    corner = jnp.where(jnp.isfinite(corner), corner, 0.0)
    cell = jnp.floor((x - corner) / (radius * (1.0 + CELL_PAD))).astype(jnp.int32)
    bucket = jnp.where(mask, _cell_hash(cell, table_size), table_size)  # masked: never read
    sorted_bucket, order = jax.lax.sort((bucket, jnp.arange(n, dtype=jnp.int32)), num_keys=1)
    start = packing.searchsorted(sorted_bucket, jnp.arange(table_size + 1, dtype=jnp.int32)).astype(jnp.int32)
    occupancy = start[1:] - start[:-1]
    slot = jnp.arange(cell_capacity, dtype=jnp.int32)
    earlier = jnp.tril(jnp.ones((27, 27), bool), k=-1)
    offsets = jnp.asarray(_OFFSETS, jnp.int32)

    def candidates(i, cell_i):
        """(S,) candidate indices of point i, whether each slot is read, and how many its buckets hold.
        S = 27 C slots, the first C of each bucket; or the L = `candidate_capacity` occupied ones packed,
        a running sum of the 27 occupancies mapping slot t to its bucket (``packing.select_run``)."""
        b = _cell_hash(cell_i + offsets, table_size)
        repeated = jnp.any((b[:, None] == b[None, :]) & earlier, axis=1)  # same bucket twice
        held = jnp.where(repeated, 0, jnp.minimum(occupancy[b], cell_capacity))  # (27,)
        if candidate_capacity is None:
            s = jnp.minimum(start[b][:, None] + slot, max(n - 1, 0))
            return order[s].reshape(-1), (slot < held[:, None]).reshape(-1), jnp.sum(held)
        ends = jnp.cumsum(held)  # slot t lies in bucket o with ends[o - 1] <= t < ends[o]
        t = jnp.arange(candidate_capacity, dtype=jnp.int32)
        # Slot t of bucket o is start[b[o]] + t - (ends[o] - held[o]) (``packing.select_run``: no search).
        s = jnp.minimum(packing.select_run(start[b] - (ends - held), ends, t) + t, max(n - 1, 0))
        return order[s], t < ends[-1], ends[-1]

    j, read, held = jax.vmap(candidates)(jnp.arange(n, dtype=jnp.int32), cell)  # (N, S)
    d = x[j] - x[:, None, :]
    i = jnp.arange(n, dtype=jnp.int32)[:, None]
    hit = read & (jnp.sum(d * d, axis=-1) < r2) & (j != i)
    hit = hit & _edge_rule(kind[:, None], kind[j], mask[:, None], mask[j])
    senders, receivers, real = _compact(hit, j, edge_capacity, n)
    count = jnp.sum(hit, dtype=jnp.int32)
    max_candidates = jnp.max(jnp.where(mask, held, 0)).astype(jnp.int32)
    overflow = jnp.max(occupancy) > cell_capacity
    if candidate_capacity is not None:
        overflow = overflow | (max_candidates > candidate_capacity)
    return senders, receivers, real, count, overflow, max_candidates


def radius_edges(
    points: jax.Array,
    kind: jax.Array,
    mask: jax.Array,
    *,
    edge_capacity: int,
    radius=CONNECTIVITY_RADIUS,
    method: GraphMethod = GraphMethod.AUTO,
    cell_capacity: int = 16,
    table_size: int | None = None,
    candidate_capacity: int | None = None,
) -> RadiusEdges:
    """Edges of the paper's radius graph over one point cloud, padded to ``edge_capacity``.

    Static (recompiles): ``edge_capacity``, ``method``, ``cell_capacity``, ``table_size`` and
    the shapes. Dynamic: ``points``, ``kind``, ``mask``, ``radius``.

    Args:
      points: (N, 3) positions [m]; masked entries are ignored (may hold anything).
      kind: (N,) int32 ``PointKind``.
      mask: (N,) bool, points that may carry edges.
      edge_capacity: E, edge slots.
      radius: alpha [m]; a pair is connected if strictly closer.
      method: ``GraphMethod.AUTO`` (default), ``BRUTE_FORCE`` or ``CELL_LIST``.
      cell_capacity: C, points read per hash bucket (cell list only).
      table_size: T, hash buckets (cell list only; default 2 N).
      candidate_capacity: L, candidates read per point (cell list only): None reads the first C slots
        of each of the 27 buckets (27 C, most of them empty), an int the occupied slots only, packed
        into L (a point whose buckets hold more sets ``cell_overflow``; ``max_candidates`` says how many).

    Returns:
      the :class:`RadiusEdges` (``count`` > E or ``cell_overflow`` flags lost edges).
    """
    n = points.shape[0]
    if points.ndim != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if kind.shape != (n,) or mask.shape != (n,):
        raise ValueError(f"kind {tuple(kind.shape)} and mask {tuple(mask.shape)} must be ({n},)")
    if edge_capacity < 1:
        raise ValueError(f"edge_capacity must be >= 1, got {edge_capacity}")
    method = GraphMethod(method)
    if method is GraphMethod.AUTO:
        method = GraphMethod.BRUTE_FORCE if n <= BRUTE_FORCE_MAX_POINTS else GraphMethod.CELL_LIST
    mask = jnp.asarray(mask, bool)
    kind = jnp.asarray(kind, jnp.int32)
    x = jnp.where(mask[:, None], jax.lax.stop_gradient(points), 0.0)
    radius = jnp.asarray(radius, x.dtype)
    r2 = radius * radius
    if n == 0:
        fill = jnp.zeros((edge_capacity,), jnp.int32)
        zero = jnp.zeros((), jnp.int32)
        return RadiusEdges(fill, fill, fill.astype(bool), zero, jnp.zeros((), bool), zero)
    if method is GraphMethod.BRUTE_FORCE:
        out = _brute_force(x, kind, mask, r2, edge_capacity)
    else:
        if cell_capacity < 1:
            raise ValueError(f"cell_capacity must be >= 1, got {cell_capacity}")
        table_size = 2 * n if table_size is None else table_size
        if table_size < 1:
            raise ValueError(f"table_size must be >= 1, got {table_size}")
        if candidate_capacity is not None and candidate_capacity < 1:
            raise ValueError(f"candidate_capacity must be >= 1 or None, got {candidate_capacity}")
        out = _cell_list(x, kind, mask, radius, r2, edge_capacity, cell_capacity, table_size, candidate_capacity)
    senders, receivers, real, count, cell_overflow, max_candidates = out
    return RadiusEdges(senders=senders, receivers=receivers, mask=real, count=count, cell_overflow=cell_overflow,
                       max_candidates=max_candidates)


def edge_features(points: jax.Array, senders: jax.Array, receivers: jax.Array, radius) -> jax.Array:
    """GNS edge features: displacement sender - receiver over alpha, and its norm.

    No absolute positions (translation invariance, Sanchez-Gonzalez et al. 2020). The norm
    is gradient-safe at 0 (padding edges, coincident points).

    Args:
      points: (N + 1, 3) positions [m], the last row the padding node.
      senders, receivers: (E,) int32 node indices.
      radius: alpha [m], the length scale.

    Returns:
      (E, 4) float32 [dx / alpha, dy / alpha, dz / alpha, |dx| / alpha].
    """
    rel = (points[senders] - points[receivers]) / radius
    return jnp.concatenate([rel, safe.safe_norm(rel, keepdims=True)], axis=-1)


def graph_from_edges(
    points: jax.Array, node_features: jax.Array, edges: RadiusEdges, radius=CONNECTIVITY_RADIUS
) -> jraph.GraphsTuple:
    """The padded ``jraph.GraphsTuple`` of one frame (built inside jit; see the module docstring).

    Args:
      points: (N, 3) positions [m] (differentiable: edge features follow them).
      node_features: (N, F) input features.
      edges: the frame's :class:`RadiusEdges` (capacity E).
      radius: alpha [m] (edge features are scaled by it).

    Returns:
      a GraphsTuple with N + 1 nodes (F features), E edges (4 features), two graphs (real,
      padding), ``globals=None``.
    """
    n = points.shape[0]
    x = jnp.concatenate([points, jnp.zeros((1, 3), points.dtype)], axis=0)
    nodes = jnp.concatenate([node_features, jnp.zeros((1, node_features.shape[-1]), node_features.dtype)], axis=0)
    real = jnp.minimum(edges.count, edges.capacity).astype(jnp.int32)
    return jraph.GraphsTuple(
        nodes=nodes,
        edges=edge_features(x, edges.senders, edges.receivers, radius),
        senders=edges.senders,
        receivers=edges.receivers,
        n_node=jnp.array([n, 1], jnp.int32),
        n_edge=jnp.stack([real, edges.capacity - real]).astype(jnp.int32),
        globals=None,
    )


def concatenate_frames(graphs: jraph.GraphsTuple) -> jraph.GraphsTuple:
    """One flat graph from B padded frame graphs stacked by ``vmap`` (inside jit).

    jraph's ``batch`` layout without leaving the device: nodes and edges concatenated, each
    frame's sender and receiver indices offset by its first node, ``n_node`` / ``n_edge``
    listing every frame's real and padding graph. Message passing on it equals message
    passing on each frame, with plain (not batched) gathers and scatters.

    Args:
      graphs: GraphsTuple whose leaves carry a leading axis B (nodes (B, N + 1, F)).

    Returns:
      a GraphsTuple with B (N + 1) nodes, B E edges and 2 B graphs.
    """
    b, nodes_per_frame = graphs.nodes.shape[:2]
    offset = (jnp.arange(b, dtype=jnp.int32) * nodes_per_frame)[:, None]
    return jraph.GraphsTuple(
        nodes=graphs.nodes.reshape((b * nodes_per_frame,) + graphs.nodes.shape[2:]),
        edges=graphs.edges.reshape((-1,) + graphs.edges.shape[2:]),
        senders=(graphs.senders + offset).reshape(-1),
        receivers=(graphs.receivers + offset).reshape(-1),
        n_node=graphs.n_node.reshape(-1),
        n_edge=graphs.n_edge.reshape(-1),
        globals=None,
    )


def compact_batch_edges(
    flat: jraph.GraphsTuple, live: jax.Array, frames: int, capacity: int
) -> tuple[jraph.GraphsTuple, jax.Array, jax.Array]:
    """The live edges of a flat batch (:func:`concatenate_frames`) moved into `capacity` slots.

    A batch's frames are padded to one per-frame edge capacity, sized for its densest frame, so
    a batch of ordinary frames is mostly padding edges; every edge slot costs the GNS the same.
    Here the batch shares one budget instead: its live edges, in their order, fill the first slots,
    the rest are padding edges at the last node (the last frame's padding node, whose output is
    discarded). Message passing on the result equals message passing on `flat` for every frame
    whose edges all fit; a frame that lost edges is flagged.

    Args:
      flat: the flat graph of `frames` frames, each with the same number of edge slots.
      live: (E_flat,) bool, the real edges of `flat` (``RadiusEdges.mask`` of each frame, flattened).
      frames: B, the number of frames in `flat`.
      capacity: edge slots of the result (static), e.g. B times an average budget per frame.

    Returns:
      (graph with `capacity` edges, (capacity,) bool live mask of its slots, (B,) bool: frames
      that lost edges).
    """
    slots = live.shape[0]
    if slots % frames:
        raise ValueError(f"{slots} edge slots do not split into {frames} frames")
    index = packing.nonzero(live, size=capacity, fill_value=0)[0]
    per_frame = live.reshape(frames, -1).sum(axis=1)
    ends = jnp.cumsum(per_frame)
    kept_live = jnp.arange(capacity) < ends[-1]
    pad_node = flat.nodes.shape[0] - 1
    kept = jnp.clip(capacity - (ends - per_frame), 0, per_frame)  # each frame's edges that fit
    n_edge = jnp.stack([kept, jnp.zeros_like(kept)], axis=1).reshape(-1)
    n_edge = n_edge.at[-1].set(capacity - kept.sum()).astype(flat.n_edge.dtype)
    graph = flat._replace(
        edges=jnp.where(kept_live[:, None], flat.edges[index], 0).astype(flat.edges.dtype),
        senders=jnp.where(kept_live, flat.senders[index], pad_node).astype(flat.senders.dtype),
        receivers=jnp.where(kept_live, flat.receivers[index], pad_node).astype(flat.receivers.dtype),
        n_edge=n_edge,
    )
    return graph, kept_live, (ends > capacity) & (per_frame > 0)


def check_edge_capacity(edges: RadiusEdges) -> None:
    """Host check: raise ``ValueError`` if any graph (of a batch, too) lost edges.

    The message names the largest edge count and the capacity. Forces a device-to-host copy.
    """
    capacity = edges.capacity
    count = int(np.max(np.asarray(edges.count))) if np.size(edges.count) else 0
    if count > capacity:
        raise ValueError(
            f"radius graph has {count} edges but edge_capacity is {capacity}; raise edge_capacity "
            f"(e.g. edge_capacity_for(counts) = {edge_capacity_for([count])})"
        )
    if bool(np.any(np.asarray(edges.cell_overflow))):
        most = int(np.max(np.asarray(edges.max_candidates))) if np.size(edges.max_candidates) else 0
        raise ValueError(
            f"radius graph cell list: a hash bucket held more points than cell_capacity, or a point's buckets "
            f"more than candidate_capacity (the most: {most} candidates), so edges may be missing (counted "
            f"{count}); raise cell_capacity or candidate_capacity"
        )


def edge_capacity_for(counts, multiple: int = 256, margin: float = 0.0) -> int:
    """Smallest multiple of ``multiple`` holding ``max(counts) * (1 + margin)`` edges (host).

    Pick it once from representative frames: one capacity per task means one compile.
    """
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    top = float(np.max(np.asarray(counts))) if np.size(counts) else 0.0
    need = max(int(np.ceil(top * (1.0 + margin))), 1)
    return int(-(-need // multiple) * multiple)


def pad_graphs(
    graphs: Sequence[jraph.GraphsTuple], node_capacity: int, edge_capacity: int, graph_capacity: int
) -> jraph.GraphsTuple:
    """Host-side batching of concrete graphs with jraph's ``batch`` and ``pad_with_graphs``.

    For variable-size graphs gathered on the host (e.g. unpadded frames from a robot); inside
    jit, pad each frame with :func:`graph_from_edges` and ``vmap`` instead. jraph needs room
    for one padding node and one padding graph beyond the real ones.

    Args:
      graphs: concrete GraphsTuples (each may itself be padded).
      node_capacity, edge_capacity, graph_capacity: the bucket sizes (one compile per bucket).

    Returns:
      one GraphsTuple with exactly those totals.

    Raises:
      ValueError naming the totals and the bucket sizes when the graphs do not fit.
    """
    batched = jraph.batch(list(graphs))
    nodes = int(np.sum(np.asarray(batched.n_node)))
    edges = int(np.sum(np.asarray(batched.n_edge)))
    count = len(np.asarray(batched.n_node))
    try:
        return jraph.pad_with_graphs(batched, node_capacity, edge_capacity, graph_capacity)
    except RuntimeError as err:
        raise ValueError(
            f"graphs do not fit the padding bucket: {nodes} nodes, {edges} edges, {count} graphs "
            f"for capacities node {node_capacity} (needs >= {nodes + 1}), edge {edge_capacity} "
            f"(needs >= {edges}), graph {graph_capacity} (needs >= {count + 1})"
        ) from err
