"""Graph Network-based Simulator (Sanchez-Gonzalez et al. 2020) on jraph: encode, process, decode.

The VHR paper's GNN (Sec. IV-B): nodes are all points of the observation (object, cloth and,
for force models, the gripper point), edges the radius graph of :mod:`vhr_jax.models.graph`
(alpha = 3.75 cm, at least one cloth end). Node inputs are the per-point features of
:func:`vhr_jax.models.common.point_inputs`; edge inputs the displacement sender - receiver
and its norm, over alpha; no absolute positions, so the model is exactly translation
invariant and, with sum aggregation, permutation equivariant.

Architecture, as in Sanchez-Gonzalez et al. 2020 (``learning_to_simulate``):

- encode: node MLP and edge MLP to the latent size, each followed by LayerNorm;
- process: ``message_passing_steps`` interaction networks with unshared weights,
  ``latent_graph_k = latent_graph_{k-1} + InteractionNetwork_k(latent_graph_{k-1})`` on nodes
  and edges (sum aggregation over incoming edges of the edge updates);
- decode: a node MLP without LayerNorm to one output per node.
Every MLP has ``hidden_layers`` ReLU layers of ``hidden_size`` and a linear output layer.

Implementation note (same function, fewer operations): the first layer of each edge MLP acts
on ``[e, v_sender, v_receiver]``; its kernel is split into three blocks, and the two node
blocks are applied once per node before the gather instead of once per edge. With E about 13 N
at dressing size this removes a third of the processor's multiply-adds. Parameter shapes and
counts are those of the concatenated layer (1,588,609 at the defaults).

Precision: ``GNSConfig.dtype="bfloat16"`` runs the encoder and processor (matmuls, latents,
residual stream) in bfloat16 with float32 parameters, float32 LayerNorm statistics, float32
message sums and a float32 decoder: half the bytes of every edge-sized tensor, which dominate a
frame's memory traffic (E x 128 per tensor, E about 13.5 N). Off by default. The processor's
per-edge gathers of node rows (:func:`gather_rows`) sum their cotangents in float32 too: a
bfloat16 scatter-add took 40 % of a bfloat16 training step on an H100.

Sorted receivers: :mod:`vhr_jax.models.graph` lays a graph's edge slots out by receiver
(non-decreasing, through batching too), and the networks :func:`make_gns` builds are told so
(``EncodeProcessDecode.sorted_receivers``): the sums over receivers (the aggregation, and the
cotangent of the receiver rows' gather) are then scatters over sorted indices, which XLA's GPU
scatter emitter accumulates run by run in registers, one atomic add per run of equal indices
instead of one per edge (about 14 edges per node at dressing size): on an H200 the bfloat16
dressing training step at batch 8 took 18.9 ms instead of 20.5. The sums over senders stay
unsorted scatters (summing them in sender order through an argsort of the senders cost 0.7 ms
more there). The same function either way, to float32 summation order.

Batches: ``jax.vmap(model.apply)`` works; ``model.apply_batch`` gives the same values from one
flat graph of all frames (:func:`vhr_jax.models.graph.concatenate_frames`), whose plain
gathers and scatters ran about 2x faster than vmapped ones on CPU (bathing size, B = 8).

Static (recompiles): everything in :class:`GNSConfig`. Dynamic: parameters and observations.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import jraph
import numpy as np

from vhr_jax.models import common, edge_kernel
from vhr_jax.models import graph as graph_lib
from vhr_jax.models.common import MLP, Model, Target
from vhr_jax.sense.observation import Observation

#: Default edge slots per point of the capacity N (``GNSConfig.edges_per_point``). The synthetic
#: dressing scene of the benchmark has about 13.5 edges per point and a smoke frame fills
#: little of its capacity, but full-size dressing frames have 21 to 23 per observed point
#: (55,464 edges for 2,388 points), which at the paper's 2,630 points would overflow
#: 16 x 4,096 slots: the ``paper`` preset uses ``PAPER_EDGES_PER_POINT``.
EDGES_PER_POINT = 16
PAPER_EDGES_PER_POINT = 24

#: ``GNSConfig.dtype`` names and the JAX dtypes they compute in.
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class GNSConfig:
    """Static GNS settings (hashable; a change recompiles).

    Attributes:
      target: ``Target.FORCE`` or ``Target.CONTACT``.
      latent_size: width of the node and edge latents.
      hidden_size: width of every hidden MLP layer.
      hidden_layers: hidden layers per MLP (>= 1).
      message_passing_steps: processor steps (unshared weights).
      layer_norm: LayerNorm after the encoder and processor MLPs.
      radius: alpha, the connectivity radius [m].
      edge_capacity: E, edge slots per frame; None means ``edges_per_point * N``. The cost
        of message passing grows with E (padding edges are computed too): set it from the
        data with :func:`vhr_jax.models.graph.edge_capacity_for`.
      edges_per_point: edge slots per point of the capacity N when `edge_capacity` is None.
      graph_method: how the radius graph is built (``GraphMethod``).
      cell_capacity: points read per hash bucket (cell-list graphs only). A 3.75 cm cell of
        1.56 cm voxels holds about 6 points per surface layer; a full-size primitive-shapes
        frame (a cube corner under the towel) overflowed 16, so the default reads 32.
      cell_candidates: L, the candidates a point reads (cell-list graphs only): None, all 27 C slots of
        its buckets (864 at C = 32, most empty); an int, only the occupied ones, packed into L
        (``graph.radius_edges(candidate_capacity=...)``; a point whose buckets hold more is flagged
        overflow, never cut).
      dtype: ``"float32"`` or ``"bfloat16"``, the encoder's and processor's computation
        dtype (module docstring: Precision). Parameters are float32 either way, so one
        checkpoint serves both.
      gripper_offset: force models also see each point's offset from the gripper point
        (``common.point_inputs``; not in the paper, off by default).
      edge_block: how a processor step's edge update runs: ``"xla"`` (XLA ops, the default)
        or ``"kernel"`` (one Pallas kernel per block of edges, :mod:`vhr_jax.models.edge_kernel`;
        the same function and parameters, float32 rounding apart; needs ``layer_norm`` and
        power-of-two widths). A GPU option: elsewhere the kernel runs in Pallas' interpret mode,
        several times slower than the XLA ops. Measured (``experiments/RESULTS.md``, dressing,
        batch 8): with ``dtype="bfloat16"`` it makes model-only inference 18-33 % faster (H200,
        H100); training with ``edge_block_backward="kernel"`` is 1.5x faster on an H200 against
        the XLA path before :func:`gather_rows`, as fast as it on an H100 since; in float32 it
        is slower than XLA. Blocks holding only padding edges are skipped
        (``edge_kernel.edge_block(live=...)``).
      edge_block_rows: edges per kernel program (``edge_block="kernel"``; 32 was the fastest
        measured, 16-128 tried).
      edge_block_warps: GPU warps per kernel program (``edge_block="kernel"``; 2 warps spill
        registers in float32, ten times slower).
      edge_block_backward: with ``edge_block="kernel"``, the backward pass's per-edge chain in
        XLA ops (``"xla"``) or as one more kernel (``"kernel"``); the same gradients.
      edge_block_programs: 0 (one kernel program per block of edges), or that many persistent
        programs of the forward kernel, each reading the weights once and looping over its blocks
        (``edge_kernel.edge_block(programs=...)``; on an H100 no faster than 0).
      edge_block_stages: Triton pipeline stages of that loop.
      batch_edges_per_frame: None (each frame of ``apply_batch`` keeps its own edge capacity),
        or the frames of a batch share ``B * batch_edges_per_frame`` edge slots
        (:func:`vhr_jax.models.graph.compact_batch_edges`): the per-frame capacity must hold the
        densest frame, a batch's average is far lower, and padding edges cost as much as real ones.
        A frame whose edges did not fit is flagged ``overflow`` (training leaves it out of the
        loss; the trainer evaluates without the budget). ``apply`` (one frame) ignores it.
    """

    target: Target = Target.FORCE
    latent_size: int = 128
    hidden_size: int = 128
    hidden_layers: int = 2
    message_passing_steps: int = 10
    layer_norm: bool = True
    radius: float = graph_lib.CONNECTIVITY_RADIUS
    edge_capacity: int | None = None
    edges_per_point: int = EDGES_PER_POINT
    graph_method: graph_lib.GraphMethod = graph_lib.GraphMethod.AUTO
    cell_capacity: int = 32
    cell_candidates: int | None = None
    dtype: str = "float32"
    gripper_offset: bool = False
    edge_block: str = "xla"
    edge_block_rows: int = edge_kernel.ROWS
    edge_block_warps: int = edge_kernel.WARPS
    edge_block_backward: str = "xla"
    edge_block_programs: int = 0
    edge_block_stages: int = 1
    batch_edges_per_frame: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {self.dtype!r}")
        object.__setattr__(self, "graph_method", graph_lib.GraphMethod(self.graph_method))
        if self.edge_block not in edge_kernel.EDGE_BLOCKS:
            raise ValueError(f"edge_block must be one of {list(edge_kernel.EDGE_BLOCKS)}, got {self.edge_block!r}")
        if self.edge_block_backward not in edge_kernel.EDGE_BACKWARDS:
            raise ValueError(f"edge_block_backward must be one of {list(edge_kernel.EDGE_BACKWARDS)}, "
                             f"got {self.edge_block_backward!r}")
        if self.edge_block == "kernel":
            if not self.layer_norm:
                raise ValueError("edge_block='kernel' needs layer_norm=True (the kernel ends in the LayerNorm)")
            edge_kernel.check_widths(self.latent_size, self.hidden_size)
            edge_kernel.check_rows(self.edge_block_rows)
        for name in ("latent_size", "hidden_size", "hidden_layers", "radius", "cell_capacity", "edges_per_point",
                     "edge_block_warps", "edge_block_stages"):
            common.check_positive(name, getattr(self, name))
        common.check_positive("edge_block_programs", self.edge_block_programs, allow_zero=True)
        common.check_positive("message_passing_steps", self.message_passing_steps, allow_zero=True)
        if self.edge_capacity is not None:
            common.check_positive("edge_capacity", self.edge_capacity)
        if self.batch_edges_per_frame is not None:
            common.check_positive("batch_edges_per_frame", self.batch_edges_per_frame)
        if self.cell_candidates is not None:
            common.check_positive("cell_candidates", self.cell_candidates)

    def edge_capacity_for(self, point_count: int) -> int:
        """E for observations of capacity N."""
        return self.edge_capacity if self.edge_capacity is not None else self.edges_per_point * point_count

    def edge_block_options(self) -> tuple[tuple[str, object], ...]:
        """The ``edge_block_*`` fields as :func:`edge_kernel.edge_block`'s keyword arguments."""
        return (("rows", self.edge_block_rows), ("num_warps", self.edge_block_warps),
                ("backward", self.edge_block_backward), ("programs", self.edge_block_programs),
                ("stages", self.edge_block_stages))


class _Kernel(nn.Module):
    """A bias-free Dense layer's kernel alone (same name, shape and initialiser as ``nn.Dense``'s)."""

    shape: tuple[int, int]

    @nn.compact
    def __call__(self) -> jax.Array:
        return self.param("kernel", nn.initializers.lecun_normal(), self.shape, jnp.float32)


class _DenseParams(nn.Module):
    """``nn.Dense``'s parameters alone (same names, shapes and initialisers), for the kernel path."""

    shape: tuple[int, int]

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), self.shape, jnp.float32)
        return kernel, self.param("bias", nn.initializers.zeros_init(), self.shape[1:], jnp.float32)


class _EdgeMLPParams(nn.Module):
    """The parameters of ``MLP(widths, layer_norm=True)`` alone (same tree), for the kernel path."""

    shapes: tuple[tuple[int, int], ...]

    @nn.compact
    def __call__(self):
        layers = [_DenseParams(shape, name=f"dense_{i}")() for i, shape in enumerate(self.shapes)]
        norm = _LayerNormParams(self.shapes[-1][1], name="layer_norm")()
        return layers, norm


class _LayerNormParams(nn.Module):
    """``nn.LayerNorm``'s parameters alone (``scale``, ``bias``)."""

    width: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        scale = self.param("scale", nn.initializers.ones_init(), (self.width,), jnp.float32)
        return scale, self.param("bias", nn.initializers.zeros_init(), (self.width,), jnp.float32)


def gather_rows(x: jax.Array, index: jax.Array, indices_are_sorted: bool = False) -> jax.Array:
    """``x[index]`` (rows of a node array per edge) whose cotangent, a sum over the edges of each row,
    is accumulated in float32 whatever `x`'s dtype, then cast back. Plain indexing transposes to a
    scatter-add in `x`'s dtype: in bfloat16 slower on a GPU (0.7-1.0 ms per processor step at dressing
    size, batch 8, on an H100) and rounded at every one of the ~20 additions per row. Indices must lie
    in [0, len(x)) (the graphs' padding edges point at a padding node). `indices_are_sorted`: `index`
    is non-decreasing (a promise, not checked), so the cotangent's segment sum may assume it."""
    return _gather_rows(x.shape[0], bool(indices_are_sorted), x, index)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _gather_rows(n: int, is_sorted: bool, x: jax.Array, index: jax.Array) -> jax.Array:
    return x[index]


def _gather_rows_fwd(n, is_sorted, x, index):
    return x[index], (index, jnp.zeros((0,), x.dtype))


def _gather_rows_bwd(n, is_sorted, res, g):
    index, like = res
    d_x = jax.ops.segment_sum(g.astype(jnp.float32), index, n, indices_are_sorted=is_sorted).astype(like.dtype)
    return d_x, np.zeros(index.shape, dtype=jax.dtypes.float0)


_gather_rows.defvjp(_gather_rows_fwd, _gather_rows_bwd)


class InteractionStep(nn.Module):
    """One processor step: an interaction network with residual node and edge updates."""

    latent_size: int
    hidden_size: int
    hidden_layers: int
    layer_norm: bool
    dtype: object = jnp.float32
    edge_block: str = "xla"
    #: ``edge_kernel.edge_block`` keyword arguments as (name, value) pairs (``GNSConfig.edge_block_options``).
    edge_block_options: tuple[tuple[str, object], ...] = ()
    #: The graph's receivers are non-decreasing (:mod:`vhr_jax.models.graph`'s layout): the sums over
    #: them (aggregation, the receiver rows' cotangents) are scatters over sorted indices.
    sorted_receivers: bool = False

    @nn.compact
    def __call__(self, graph: jraph.GraphsTuple, edge_live: jax.Array | None = None) -> jraph.GraphsTuple:
        """One step; `edge_live` ((E,) bool, the kernel path only): blocks of edges without a live edge are
        skipped (``edge_kernel.edge_block(live=...)``); the XLA path computes every edge."""
        if self.edge_block == "kernel":
            return self._kernel_step(graph, edge_live)
        dtype = self.dtype
        # First edge layer split into edge / sender / receiver blocks (module docstring).
        edge_in = nn.Dense(self.hidden_size, dtype=dtype, name="edge_in_edge")
        # The sender and receiver blocks as one (N, 2 H) matmul (one kernel instead of two).
        width = graph.nodes.shape[-1]
        blocks = [_Kernel((width, self.hidden_size), name=name)() for name in ("edge_in_sender", "edge_in_receiver")]
        projected = jnp.dot(graph.nodes.astype(dtype), jnp.concatenate(blocks, axis=1).astype(dtype))
        from_sender, from_receiver = jnp.split(projected, 2, axis=-1)
        edge_rest = MLP(
            (self.hidden_size,) * (self.hidden_layers - 1) + (self.latent_size,),
            layer_norm=self.layer_norm,
            dtype=dtype,
            name="edge_mlp",
        )
        node_mlp = MLP(
            (self.hidden_size,) * self.hidden_layers + (self.latent_size,),
            layer_norm=self.layer_norm,
            dtype=dtype,
            name="node_mlp",
        )

        # The projected rows are gathered here rather than by jraph: gather_rows sums their cotangents in
        # float32 (a bfloat16 scatter-add was 40 % of a bfloat16 training step on an H100).
        gathered = (gather_rows(from_sender, graph.senders)
                    + gather_rows(from_receiver, graph.receivers, indices_are_sorted=self.sorted_receivers))

        def update_edge_fn(edges, sent, received):
            del sent, received  # the node latents' rows are unused; the projections are in edges["gathered"]
            return edge_rest(nn.relu(edge_in(edges["latent"]) + edges["gathered"]))

        def update_node_fn(nodes, received_edges):
            received_edges = received_edges.astype(dtype)
            return node_mlp(jnp.concatenate([nodes, received_edges], axis=-1))

        def aggregate(messages, segment_ids, num_segments):
            # Sums of up to ~50 messages per node in float32, whatever the latents' dtype.
            return jax.ops.segment_sum(messages.astype(jnp.float32), segment_ids, num_segments,
                                       indices_are_sorted=self.sorted_receivers)

        network = jraph.InteractionNetwork(update_edge_fn, update_node_fn, aggregate_edges_for_nodes_fn=aggregate)
        split = graph._replace(edges={"latent": graph.edges, "gathered": gathered})
        update = network(split)
        nodes = graph.nodes + update.nodes.astype(graph.nodes.dtype)
        edges = graph.edges + update.edges.astype(graph.edges.dtype)
        return graph._replace(nodes=nodes, edges=edges)

    def _kernel_step(self, graph: jraph.GraphsTuple, edge_live: jax.Array | None) -> jraph.GraphsTuple:
        """The same step with the edge update in one kernel (``edge_block="kernel"``); same parameter tree."""
        dtype = self.dtype
        width = graph.nodes.shape[-1]
        h, latent = self.hidden_size, self.latent_size
        first_kernel, first_bias = _DenseParams((graph.edges.shape[-1], h), name="edge_in_edge")()
        blocks = [_Kernel((width, h), name=name)() for name in ("edge_in_sender", "edge_in_receiver")]
        shapes = ((h, h),) * (self.hidden_layers - 1) + ((h, latent),)
        layers, (scale, offset) = _EdgeMLPParams(shapes, name="edge_mlp")()
        node_mlp = MLP((h,) * self.hidden_layers + (latent,), layer_norm=self.layer_norm, dtype=dtype, name="node_mlp")
        weights = edge_kernel.EdgeWeights(
            kernels=tuple(k.astype(dtype) for k in (first_kernel, *(k for k, _ in layers))),
            biases=tuple(b.astype(dtype) for b in (first_bias, *(b for _, b in layers))),
            scale=scale,
            offset=offset,
        )
        projected = jnp.dot(graph.nodes.astype(dtype), jnp.concatenate(blocks, axis=1).astype(dtype))
        messages, edges = edge_kernel.edge_block(
            graph.edges.astype(dtype), projected, graph.senders, graph.receivers, weights, live=edge_live,
            sorted_receivers=self.sorted_receivers, **dict(self.edge_block_options),
        )
        received = jax.ops.segment_sum(messages.astype(jnp.float32), graph.receivers, graph.nodes.shape[0],
                                       indices_are_sorted=self.sorted_receivers)
        update = node_mlp(jnp.concatenate([graph.nodes.astype(dtype), received.astype(dtype)], axis=-1))
        nodes = graph.nodes + update.astype(graph.nodes.dtype)
        return graph._replace(nodes=nodes, edges=edges.astype(graph.edges.dtype))


class EncodeProcessDecode(nn.Module):
    """graph (N nodes x F, E edges x 4) -> (N, 1) per-node output (Sanchez-Gonzalez et al. 2020).

    Works on one padded frame (:func:`vhr_jax.models.graph.graph_from_edges`) or on a
    jraph-batched graph (:func:`vhr_jax.models.graph.pad_graphs`) alike.
    """

    config: GNSConfig
    #: The graphs' receivers are non-decreasing, as :mod:`vhr_jax.models.graph` lays them out (every graph
    #: this module builds; a promise, not checked): the sums over receivers may assume sorted indices.
    #: Leave False for graphs of other origin. The same function either way.
    sorted_receivers: bool = False

    @nn.compact
    def __call__(self, graph: jraph.GraphsTuple, edge_live: jax.Array | None = None) -> jax.Array:
        """`edge_live`: optional (E,) bool, the edges whose outputs matter (the real edges of
        :mod:`vhr_jax.models.graph`'s layout, whose padding edges feed only padding nodes); with
        ``edge_block="kernel"`` blocks of edges without one are skipped. Valid outputs are the same."""
        c = self.config
        dtype = DTYPES[c.dtype]
        widths = (c.hidden_size,) * c.hidden_layers
        encode = jraph.GraphMapFeatures(
            embed_edge_fn=MLP(widths + (c.latent_size,), layer_norm=c.layer_norm, dtype=dtype, name="edge_encoder"),
            embed_node_fn=MLP(widths + (c.latent_size,), layer_norm=c.layer_norm, dtype=dtype, name="node_encoder"),
        )
        with jax.named_scope("encode"):
            latent_graph = encode(graph)
            # LayerNorm returns float32 statistics' dtype; the latents live in `dtype`.
            latent_graph = latent_graph._replace(
                nodes=latent_graph.nodes.astype(dtype), edges=latent_graph.edges.astype(dtype)
            )
        with jax.named_scope("process"):
            for k in range(c.message_passing_steps):
                latent_graph = InteractionStep(
                    c.latent_size, c.hidden_size, c.hidden_layers, c.layer_norm, dtype=dtype,
                    edge_block=c.edge_block, edge_block_options=c.edge_block_options(),
                    sorted_receivers=self.sorted_receivers, name=f"processor_{k}",
                )(latent_graph, edge_live)
        with jax.named_scope("decode"):
            return MLP(widths + (1,), dtype=jnp.float32, name="decoder")(latent_graph.nodes.astype(jnp.float32))


def frame_graph(config: GNSConfig, inputs: common.PointInputs) -> tuple[jraph.GraphsTuple, graph_lib.RadiusEdges]:
    """The padded graph of one frame and its edges (for counting / overflow checks)."""
    n = inputs.points.shape[0]
    with jax.named_scope("radius_graph"):
        edges = graph_lib.radius_edges(
            inputs.points,
            inputs.kind,
            inputs.mask,
            edge_capacity=config.edge_capacity_for(n),
            radius=config.radius,
            method=config.graph_method,
            cell_capacity=config.cell_capacity,
            candidate_capacity=config.cell_candidates,
        )
    return graph_lib.graph_from_edges(inputs.points, inputs.features, edges, config.radius), edges


def make_gns(config: GNSConfig = GNSConfig(), *, sorted_receivers: bool = True) -> Model:
    """The GNS as a :class:`~vhr_jax.models.common.Model` (``init`` / ``apply``).

    `sorted_receivers` (default True: :func:`frame_graph` lays the receivers out sorted):
    :class:`EncodeProcessDecode`'s field; the same function either way.
    """
    network = EncodeProcessDecode(config, sorted_receivers=sorted_receivers)

    def init(key: jax.Array, example: Observation) -> common.Params:
        common.check_single_frame(example, "gns")
        graph, _ = frame_graph(config, common.point_inputs(example, config.target, config.gripper_offset))
        return network.init(key, graph)["params"]

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        common.check_single_frame(obs, "gns")
        inputs = common.point_inputs(obs, config.target, config.gripper_offset)
        graph, edges = frame_graph(config, inputs)
        out = network.apply({"params": params}, graph, edges.mask)[:-1, 0]  # drop the padding node
        return common.make_prediction(out, inputs, obs.overflow | edges.overflow)

    def apply_batch(params: common.Params, obs: Observation) -> common.Prediction:
        common.check_batch(obs, "gns")
        inputs = jax.vmap(lambda o: common.point_inputs(o, config.target, config.gripper_offset))(obs)
        graphs, edges = jax.vmap(lambda i: frame_graph(config, i))(inputs)
        b, n = inputs.mask.shape
        flat, live, lost = graph_lib.concatenate_frames(graphs), edges.mask.reshape(-1), False
        budget = None if config.batch_edges_per_frame is None else b * config.batch_edges_per_frame
        if budget is not None and budget < live.shape[0]:
            with jax.named_scope("compact_batch_edges"):
                flat, live, lost = graph_lib.compact_batch_edges(flat, live, b, budget)
        out = network.apply({"params": params}, flat, live)
        out = out[:, 0].reshape(b, n + 1)[:, :-1]  # drop each frame's padding node
        return common.make_prediction(out, inputs, obs.overflow | edges.overflow | lost)

    return Model(name="gns", config=config, init=init, apply=apply, apply_batch=apply_batch)


def count_edges(config: GNSConfig, obs: Observation) -> graph_lib.RadiusEdges:
    """The radius-graph edges the GNS would build for ``obs`` (one frame; ``vmap`` for more).

    Pass the result to :func:`vhr_jax.models.graph.check_edge_capacity` on the host.
    """
    common.check_single_frame(obs, "gns")
    return frame_graph(config, common.point_inputs(obs, config.target, config.gripper_offset))[1]
