"""Speed of the models (GNS, PointNet++, MLP) on CPU or GPU, unchanged, beside the PyTorch peer.

Rows (one JSON line each on stdout, a readable table on stderr), for every model, scene size
(the paper's mean point counts: dressing 2361 cloth + 267 object + 1 gripper, bathing
79 + 114 + 1, primitive 353 + 370 + 1) and batch B:

- ``params``: parameter count (once per model).
- ``infer``: ``jax.jit(model.apply_batch)`` end to end from the observations (GNS: radius
  graphs inside; PointNet++: FPS, ball query and interpolation inside). ``median_ms`` per call;
  ``frames_per_s`` = B / median. Batch 1 is the latency of one frame.
- ``infer_vmap`` (GNS, B > 1): the same through ``jax.vmap(model.apply)``.
- ``infer_model`` (GNS): message passing and decoder on prebuilt graphs (the peer's row).
- ``graph_build`` (GNS): the radius graph alone, for each ``GraphMethod``.
- ``fps`` (PointNet++): farthest point sampling alone (the sequential part), for each
  ``--fps-unroll`` factor (``PointNet2Config.fps_unroll``; the loop overhead per pick is what
  an accelerator pays for at batch 1).
- ``train``: one Adam step (lr 1e-4) on masked MSE, forward and backward, with the graph or
  FPS built inside the step; ``samples_per_s`` = B / median.
- ``train_model`` (GNS): the same step on prebuilt graphs, as the peer's GNS ``train`` row times
  it (its ratio rows pair the peer's ``train`` with this row as well as with ``train``).

Compile time (``lower().compile()``) is reported apart (``compile_s``); steady state is the
median (and p10 / p90 / min) of ``--iters`` calls after ``--warmup`` calls, each ended with
``block_until_ready``. GNS edge capacity: the largest edge count of the inputs rounded up to
a multiple of 256 (padding edges are computed too, so the capacity is part of the cost).

The PyTorch peer (``torch_models/bench.py``, plain PyTorch versions of the same architectures)
runs in the same invocation with ``--peer DIR``: this script first asks it to write its
synthetic inputs (``--dump-inputs``) and runs the JAX models on exactly those (its ptype
0 cloth / 1 object / 2 gripper is mapped to ``PointKind``), then runs its benchmark with the
same sizes and batches (``--peer-batches``, default 1,8) and prints one ``ratio`` row per
matching (model, size, batch, mode): ``speedup`` = peer median / JAX median. Batches the peer
did not dump are built by tiling its largest one. Without ``--peer``, inputs come from this
script's own generator of the same synthetic scenes.

Examples, from the repository root:
  python experiments/bench_models.py --sizes bathing --batches 1,8 --iters 5       # small CPU run
  python experiments/bench_models.py --peer .peers/torch_models                    # GPU, with the peer

The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import gzip
import importlib.util
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

if importlib.util.find_spec("vhr_jax") is None:  # run from a checkout without installing; an installed or
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # PYTHONPATH package wins

from vhr_jax.models import count_params, fps_kernel, gns, graph, losses, make_model, pointnet2  # noqa: E402
from vhr_jax.models.common import point_inputs  # noqa: E402
from vhr_jax.sense.observation import Observation, PointKind  # noqa: E402

#: Scene sizes of the paper (mean points after filtering and cropping) and the synthetic
#: object under the cloth: (cloth points, object points, object, object radius [m]).
SIZES = {
    "dressing": (2361, 267, "cylinder", 0.045),
    "bathing": (79, 114, "cylinder", 0.05),
    "primitive": (353, 370, "sphere", 0.08),
}
#: Synthetic cloth grid spacing [m] (the peer's default) and gap over the object [m].
CLOTH_SPACING = 0.0175
CLOTH_GAP = 0.01
#: Per-scene perturbation: shift range [m] and position noise [m].
SHIFT_RANGE = 0.2
NOISE = 0.002
#: Gripper height over the first cloth point [m] and velocity scale [m/s].
GRIPPER_LIFT = 0.005
VELOCITY_SCALE = 0.05
#: Largest synthetic force label [N].
MAX_FORCE = 5.0
#: Peer point types -> PointKind.
PEER_KIND = np.array([int(PointKind.CLOTH), int(PointKind.OBJECT), int(PointKind.GRIPPER)], np.int32)
#: Edge capacities are rounded up to this multiple.
EDGE_MULTIPLE = 256
LEARNING_RATE = 1e-4
#: ``--optimizers`` names: Adam over the parameter tree (one update per leaf), or over the parameters raveled
#: into one vector (``optax.flatten``: the same arithmetic in a few large kernels, as PyTorch's multi-tensor Adam
#: does it; ``vhr_jax.train``'s default, ``train.flat_optimizer``).
#: ``flat_params``: the parameters themselves live raveled between steps (as ``vhr_jax.train``'s chunk keeps them over
#: its steps), so a step takes the gradient of one vector (the leaves' cotangents written into it by one concatenate)
#: and updates it in place, where ``optax.flatten`` ravels the gradients, then unravels and applies the updates leaf
#: by leaf. The same updates as ``flat_adam``.
OPTIMIZERS = {"adam": lambda: optax.adam(LEARNING_RATE), "flat_adam": lambda: optax.flatten(optax.adam(LEARNING_RATE)),
              "flat_params": lambda: optax.adam(LEARNING_RATE)}


def start_params(optimizer: str, params):
    """(the step's parameter argument, the map from it to the tree) for an ``--optimizers`` name: a copy (the
    step donates it) of the tree, or of the raveled vector."""
    if optimizer == "flat_params":
        vector, unravel = jax.flatten_util.ravel_pytree(params)
        return jnp.copy(vector), unravel
    return jax.tree_util.tree_map(jnp.copy, params), (lambda p: p)


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------
def _cloth_sheet(n: int, spacing: float):
    side = math.ceil(math.sqrt(n))
    rows = math.ceil(n / side)
    u = (np.arange(side) - (side - 1) / 2) * spacing
    w = (np.arange(rows) - (rows - 1) / 2) * spacing
    uu, ww = np.meshgrid(u, w, indexing="ij")
    return uu.reshape(-1)[:n], ww.reshape(-1)[:n]


def synthetic_scene(size: str, rng: np.random.Generator):
    """One scene: a cloth sheet laid isometrically over a cylinder or sphere, points (N, 3), kinds (N,)."""
    n_cloth, n_object, shape, radius = SIZES[size]
    rc = radius + CLOTH_GAP
    u, w = _cloth_sheet(n_cloth, CLOTH_SPACING)
    quarter = math.pi / 2 * rc
    if shape == "cylinder":  # axis along x; the sheet wraps the top and hangs down the sides
        theta = np.clip(w / rc, -math.pi / 2, math.pi / 2)
        hang = np.clip(np.abs(w) - quarter, 0.0, None)
        cloth = np.stack([u, rc * np.sin(theta), rc * np.cos(theta) - hang], -1)
        length = u.max() - u.min() + CLOTH_SPACING
        around = max(4, round(math.sqrt(n_object * 2 * math.pi * radius / length)))
        along = math.ceil(n_object / around)
        a, x = np.meshgrid(np.arange(around) * 2 * math.pi / around, (np.arange(along) / max(along - 1, 1) - 0.5) * length, indexing="ij")
        obj = np.stack([x.ravel(), radius * np.sin(a.ravel()), radius * np.cos(a.ravel())], -1)[:n_object]
    else:  # sphere: azimuthal equidistant drape, a skirt below the equator
        r = np.hypot(u, w)
        phi = np.arctan2(w, u)
        theta = np.clip(r / rc, None, math.pi / 2)
        hang = np.clip(r - quarter, 0.0, None)
        rho = rc * np.sin(theta) + 0.5 * hang
        cloth = np.stack([rho * np.cos(phi), rho * np.sin(phi), rc * np.cos(theta) - 0.866 * hang], -1)
        k = np.arange(n_object) + 0.5  # Fibonacci sphere
        polar = np.arccos(1 - 2 * k / n_object)
        azimuth = math.pi * (1 + 5**0.5) * k
        obj = radius * np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], -1)
    gripper = cloth[:1] + np.array([0.0, 0.0, GRIPPER_LIFT])
    points = np.concatenate([cloth, obj, gripper])
    kind = np.concatenate([np.full(n_cloth, int(PointKind.CLOTH)), np.full(n_object, int(PointKind.OBJECT)), [int(PointKind.GRIPPER)]])
    angle = rng.uniform(0, 2 * math.pi)
    rot = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    points = points @ rot.T + rng.uniform(-SHIFT_RANGE / 2, SHIFT_RANGE / 2, 3) + NOISE * rng.standard_normal(points.shape)
    return points.astype(np.float32), kind.astype(np.int32)


def synthetic_batch(size: str, batch: int, seed: int):
    """Dict of pos (B, N, 3), kind (B, N), grip_vel (B, 3), target (B, N)."""
    rng = np.random.default_rng(seed)
    scenes = [synthetic_scene(size, rng) for _ in range(batch)]
    kind = np.stack([s[1] for s in scenes])
    target = np.where(kind == int(PointKind.OBJECT), rng.uniform(0, MAX_FORCE, kind.shape), 0.0)
    return dict(
        pos=np.stack([s[0] for s in scenes]),
        kind=kind,
        grip_vel=(VELOCITY_SCALE * rng.standard_normal((batch, 3))).astype(np.float32),
        target=target.astype(np.float32),
        source="synthetic",
    )


def peer_batch(inputs_dir: str, size: str, batch: int):
    """The peer's dumped inputs for (size, batch), tiled from its largest dump if needed."""
    path = os.path.join(inputs_dir, f"{size}_b{batch}.npz")
    source = "peer"
    if not os.path.exists(path):
        dumps = sorted(glob.glob(os.path.join(inputs_dir, f"{size}_b*.npz")), key=lambda p: int(p.rsplit("_b", 1)[1][:-4]))
        if not dumps:
            return None
        path, source = dumps[-1], "peer_tiled"
    z = np.load(path)
    reps = math.ceil(batch / z["pos"].shape[0])

    def tile(a):
        return np.concatenate([a] * reps)[:batch]

    return dict(
        pos=tile(z["pos"]).astype(np.float32),
        kind=PEER_KIND[tile(z["ptype"])],
        grip_vel=tile(z["grip_vel"]).astype(np.float32),
        target=tile(z["target"]).astype(np.float32),
        source=source,
    )


def observations(data) -> Observation:
    b, n, _ = data["pos"].shape
    return Observation(
        points=jnp.asarray(data["pos"]),
        kind=jnp.asarray(data["kind"], jnp.int32),
        mask=jnp.ones((b, n), bool),
        gripper_velocity=jnp.asarray(data["grip_vel"]),
        overflow=jnp.zeros((b,), bool),
    )


# --------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------
#: Set by ``--fps-method``: the FPS of the PointNet++ model rows.
FPS_METHOD = "loop"
#: Set by ``--profile``: every timed program also gets its top ops (``kernel_profile.py``) and its op
#: time summed per model scope below, per phase (forward / backward) and per op kind.
PROFILE = False
PROFILE_TOP = 30
#: A folder for each compiled program's optimised HLO (``--dump-hlo``), or None.
DUMP_HLO = None
#: The imported package's ``EncodeProcessDecode`` fields among these (a BASE package may predate them).
GNS_NETWORK_FIELDS = {"sorted_receivers"} & {f.name for f in dataclasses.fields(gns.EncodeProcessDecode)}
#: The imported package's ``GNSConfig`` fields (a row's unset newer fields are dropped for an older package).
GNS_CONFIG_FIELDS = {f.name for f in dataclasses.fields(gns.GNSConfig)}
PROFILE_SCOPES = ("radius_graph", "compact_batch_edges", "encode", "process", "decode", "ball_query",
                  "interpolate", "farthest_point_sampling")


def compile_and_time(fn, args, warmup, iters, donate=None):
    """Compile (timed apart) then time ``iters`` calls; returns (stats dict, last output)."""
    t0 = time.perf_counter()
    jitted = jax.jit(fn, donate_argnums=donate or ())
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = None
    state = list(args)

    def call():
        nonlocal out
        out = compiled(*state)
        if donate:  # the step returns the donated arguments' successors first
            for i, k in enumerate(donate):
                state[k] = out[i]
        jax.block_until_ready(out)

    for _ in range(max(warmup, 1)):
        call()
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        call()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()

    def q(p):
        return times[min(len(times) - 1, int(round(p * (len(times) - 1))))]

    stats = dict(compile_s=compile_s, median_ms=statistics.median(times), min_ms=times[0], p10_ms=q(0.1), p90_ms=q(0.9), iters=iters)
    if DUMP_HLO:  # for experiments/hlo_fusions.py: what each kernel writes, how many a call launches
        os.makedirs(DUMP_HLO, exist_ok=True)
        stats["hlo"] = os.path.join(DUMP_HLO, f"program_{len(os.listdir(DUMP_HLO)):03d}.hlo.txt.gz")
        with gzip.open(stats["hlo"], "wt") as f:
            f.write(compiled.as_text())
    if PROFILE:
        import kernel_profile  # experiments/, beside this script

        def one():
            call()
            return out

        found = kernel_profile.profile(one, compiled.as_text(), PROFILE_SCOPES, repeats=2, top=PROFILE_TOP)
        stats.update(found)
        print(kernel_profile.format_rows(found["top_ops"]), file=sys.stderr, flush=True)
        for key in ("scope", "phase", "kind"):
            print(f"  by {key}:\n" + kernel_profile.format_view(found[f"{key}s"], key), file=sys.stderr, flush=True)
    return stats, out


def env_info():
    dev = jax.devices()[0]
    return dict(
        source="vhr_jax",
        jax=jax.__version__,
        python=platform.python_version(),
        platform=dev.platform,
        device_name=getattr(dev, "device_kind", str(dev)),
        device_count=jax.device_count(),
    )


# --------------------------------------------------------------------------------------------
# rows
# --------------------------------------------------------------------------------------------
def model_config(name: str, obs_batch: Observation, graph_method, gns_fields=None, edges_per_point: int = 0):
    """The model's config; `gns_fields`: GNSConfig fields of the row (dtype, edge_block, ...). The GNS's
    edge capacity fits the inputs' largest edge count, or with `edges_per_point` is that many slots per
    point of the capacity N (as a preset's ``GNSConfig.edges_per_point``: the padding a stream carries)."""
    if name == "gns":
        counting = gns.GNSConfig(edge_capacity=1, graph_method=graph.GraphMethod.BRUTE_FORCE)
        count = jax.jit(lambda o: jax.lax.map(lambda f: gns.count_edges(counting, f).count, o))(obs_batch)
        capacity = graph.edge_capacity_for(np.asarray(count), multiple=EDGE_MULTIPLE)
        if edges_per_point:
            if edges_per_point * obs_batch.points.shape[1] < capacity:
                raise ValueError(f"--gns-edges-per-point {edges_per_point}: {edges_per_point * obs_batch.points.shape[1]} "
                                 f"slots hold fewer than the inputs' {int(np.max(np.asarray(count)))} edges")
            capacity = edges_per_point * obs_batch.points.shape[1]
        config = gns.GNSConfig(edge_capacity=capacity, graph_method=graph_method, **(gns_fields or {}))
        return config, int(np.max(np.asarray(count)))
    if name == "pointnet2":
        return pointnet2.PointNet2Config(fps_method=FPS_METHOD), None
    return None, None


def gns_variants(args) -> list[dict]:
    """The GNSConfig fields of each GNS row set: every dtype, with the XLA edge update and with the
    kernel at every rows / warps / backward asked for."""
    out = []
    for dtype in args.gns_dtype:
        for block in args.gns_edge_block:
            if block != "kernel":
                out.append(dict(dtype=dtype, edge_block=block))
                continue
            out += [dict(dtype=dtype, edge_block=block, edge_block_rows=r, edge_block_warps=w, edge_block_backward=bw,
                         edge_block_programs=pr)
                    for r in args.gns_edge_rows for w in args.gns_edge_warps for bw in args.gns_edge_backward
                    for pr in args.gns_edge_programs]
    return [dict(fields, batch_edges_per_frame=b or None, sorted_receivers=bool(s), cell_candidates=c or None)
            for fields in out for b in args.gns_batch_edges for s in args.gns_sorted_receivers
            for c in args.gns_cell_candidates]


def train_step_fn(model, tx, unravel=lambda p: p):
    def step(params, opt_state, obs, target):
        def loss_fn(p):
            pred = model.apply_batch(unravel(p), obs)
            return losses.force_loss(pred.value, target, pred.valid)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


def bench_model(name, size, batch, data, args, base, emit, gns_fields=None):
    obs = observations(data)
    n = obs.points.shape[1]
    gns_fields = dict(gns_fields or {})
    # EncodeProcessDecode fields, not GNSConfig ones; None: a package from before them (a BASE baseline).
    network_fields = {k: gns_fields.pop(k) for k in ("sorted_receivers",) if k in gns_fields}
    network_fields = {k: v for k, v in network_fields.items() if k in GNS_NETWORK_FIELDS}
    sorted_receivers = network_fields.get("sorted_receivers")
    gns_fields = {k: v for k, v in gns_fields.items() if k in GNS_CONFIG_FIELDS or v is not None}
    config, max_edges = model_config(name, obs, graph.GraphMethod(args.graph_method), gns_fields,
                                     args.gns_edges_per_point)
    model = gns.make_gns(config, **network_fields) if name == "gns" else make_model(name, config)
    first = jax.tree_util.tree_map(lambda x: x[0], obs)
    params = jax.jit(model.init)(jax.random.key(args.seed), first)
    rec = dict(base, model=name, size=size, batch=batch, n_points=n, params=count_params(params), inputs=data["source"])
    if name == "gns":
        rec.update(edge_capacity=config.edge_capacity, max_edges=max_edges, graph_method=config.graph_method.value,
                   dtype=config.dtype, edge_block=config.edge_block, batch_edges_per_frame=config.batch_edges_per_frame,
                   sorted_receivers=sorted_receivers,
                   cell_candidates=getattr(config, "cell_candidates", None))
        if config.edge_block == "kernel":
            rec.update(edge_block_rows=config.edge_block_rows, edge_block_warps=config.edge_block_warps,
                       edge_block_backward=config.edge_block_backward, edge_block_programs=config.edge_block_programs)
    modes = args.modes
    if name == "gns" and config.edge_block_backward == "kernel":
        modes = modes & {"train", "train_model"}  # the backward is all that differs: inference is the other kernel row's
    if "infer" in modes:
        stats, out = compile_and_time(model.apply_batch, (params, obs), args.warmup, args.iters)
        finite = bool(np.all(np.isfinite(np.asarray(out.value))))
        emit(dict(rec, mode="infer", frames_per_s=batch / (stats["median_ms"] / 1e3), finite=finite, overflow=bool(np.any(np.asarray(out.overflow))), **stats))
    if name == "gns" and "infer_vmap" in modes and batch > 1:
        stats, _ = compile_and_time(jax.vmap(model.apply, in_axes=(None, 0)), (params, obs), args.warmup, args.iters)
        emit(dict(rec, mode="infer_vmap", frames_per_s=batch / (stats["median_ms"] / 1e3), **stats))
    if name == "gns" and "infer_model" in modes:
        net = gns.EncodeProcessDecode(config, **network_fields)
        def graph_and_real_edges(o):  # the edge kernel skips blocks of padding edges
            g, edges = gns.frame_graph(config, point_inputs(o, config.target))
            return g, edges.mask

        graphs, live = jax.jit(jax.vmap(graph_and_real_edges))(obs)
        stats, _ = compile_and_time(jax.vmap(lambda p, g, m: net.apply({"params": p}, g, m), in_axes=(None, 0, 0)),
                                    (params, graphs, live), args.warmup, args.iters)
        emit(dict(rec, mode="infer_model", frames_per_s=batch / (stats["median_ms"] / 1e3), **stats))
    if name == "gns" and "graph_build" in modes:
        for method in (graph.GraphMethod.BRUTE_FORCE, graph.GraphMethod.CELL_LIST):
            def build(o, method=method):
                inputs = point_inputs(o, config.target)
                candidates = getattr(config, "cell_candidates", None)  # None: a package from before it too
                packed = {} if candidates is None else dict(candidate_capacity=candidates)
                return graph.radius_edges(inputs.points, inputs.kind, inputs.mask, edge_capacity=config.edge_capacity,
                                          method=method, cell_capacity=config.cell_capacity, **packed)

            stats, out = compile_and_time(jax.vmap(build), (obs,), args.warmup, args.iters)
            emit(dict(rec, mode="graph_build", graph_method=method.value, overflow=bool(np.any(np.asarray(out.overflow))),
                      max_candidates=int(np.max(np.asarray(getattr(out, "max_candidates", 0)))), **stats))
    if name == "pointnet2" and "fps" in modes:
        k = config.level_sizes(n)[0]
        for unroll in args.fps_unroll:
            def sample(p, m, unroll=unroll):
                return pointnet2.farthest_point_sampling(p, m, k, unroll=unroll)

            stats, _ = compile_and_time(jax.vmap(sample), (obs.points, obs.mask), args.warmup, args.iters)
            emit(dict(rec, mode="fps", fps_points=k, fps_unroll=unroll, fps_method="loop", **stats))

        def sample_kernel(p, m):
            return pointnet2.farthest_point_sampling(p, m, k, method="kernel")

        stats, _ = compile_and_time(jax.vmap(sample_kernel), (obs.points, obs.mask), args.warmup, args.iters)
        emit(dict(rec, mode="fps", fps_points=k, fps_unroll=0, fps_method="kernel", fps_reduction="argmax",
                  fps_warps=0, **stats))
        # The kernel's variants: the per-pick reduction and the warps of its program (0: its default).
        for reduction, warps in [(r, w) for r in fps_kernel.REDUCTIONS for w in args.fps_warps]:
            if (reduction, warps) == ("argmax", 0):
                continue

            def sample_variant(p, m, reduction=reduction, warps=warps):
                return fps_kernel.sample(p.T, m, jnp.int32(0), k, num_warps=warps or None, reduction=reduction)

            stats, _ = compile_and_time(jax.vmap(sample_variant), (obs.points, obs.mask), args.warmup, args.iters)
            emit(dict(rec, mode="fps", fps_points=k, fps_unroll=0, fps_method="kernel", fps_reduction=reduction,
                      fps_warps=warps, **stats))
    if name == "gns" and "train_model" in modes:
        # The peer's training row: the graphs come prebuilt (as its data loader would supply them), one Adam step
        # of message passing, decoder, loss and backward on them; the batch budget applies as in apply_batch.
        net = gns.EncodeProcessDecode(config, **network_fields)

        def batch_graph(o):
            inputs = jax.vmap(lambda f: point_inputs(f, config.target))(o)
            graphs, edges = jax.vmap(lambda i: gns.frame_graph(config, i))(inputs)
            flat, live = graph.concatenate_frames(graphs), edges.mask.reshape(-1)
            budget = None if config.batch_edges_per_frame is None else batch * config.batch_edges_per_frame
            if budget is not None and budget < live.shape[0]:
                flat, live, _ = graph.compact_batch_edges(flat, live, batch, budget)
            return flat, live, inputs.output_mask

        flat, live, valid = jax.jit(batch_graph)(obs)

        def model_step_fn(unravel):
            def model_step(params, opt_state, flat, live, valid, target):
                def loss_fn(p):
                    out = net.apply({"params": unravel(p)}, flat, live)[:, 0].reshape(batch, n + 1)[:, :-1]
                    return losses.force_loss(jnp.where(valid, out.astype(jnp.float32), 0.0), target, valid)

                loss, grads = jax.value_and_grad(loss_fn)(params)
                updates, opt_state = tx.update(grads, opt_state, params)
                return optax.apply_updates(params, updates), opt_state, loss

            return model_step

        target = jnp.asarray(data["target"])
        for optimizer in args.optimizers:
            tx = OPTIMIZERS[optimizer]()
            own, unravel = start_params(optimizer, params)  # donated to the step; the rows below need params
            stats, _ = compile_and_time(model_step_fn(unravel), (own, tx.init(own), flat, live, valid, target),
                                        args.warmup, args.train_iters, donate=(0, 1))
            emit(dict(rec, mode="train_model", optimizer=optimizer,
                      samples_per_s=batch / (stats["median_ms"] / 1e3), **stats))
    if "train" in modes:
        target = jnp.asarray(data["target"])
        for optimizer in args.optimizers:
            tx = OPTIMIZERS[optimizer]()
            own, unravel = start_params(optimizer, params)
            stats, _ = compile_and_time(train_step_fn(model, tx, unravel), (own, tx.init(own), obs, target),
                                        args.warmup, args.train_iters, donate=(0, 1))
            emit(dict(rec, mode="train", optimizer=optimizer, samples_per_s=batch / (stats["median_ms"] / 1e3), **stats))


# --------------------------------------------------------------------------------------------
# the peer
# --------------------------------------------------------------------------------------------
def run_peer(args, sizes, inputs_dir):
    """Dump the peer's inputs, run its benchmark; returns its JSON rows."""
    script = os.path.join(args.peer, "bench.py")
    common = ["--sizes", ",".join(sizes), "--seed", str(args.seed)]
    dump = [args.peer_python, script, "--dump-inputs", inputs_dir, "--batches", args.peer_batches] + common
    subprocess.run(dump, check=True)
    if args.peer_dump_only:
        return []
    models = ",".join(m for m in args.models if m in ("gns", "pointnet2"))
    cmd = [args.peer_python, script, "--models", models, "--batches", args.peer_batches, "--warmup", str(args.warmup),
           "--iters", str(args.iters), "--train-iters", str(args.train_iters)] + common + args.peer_args.split()
    print("peer: " + " ".join(cmd), file=sys.stderr, flush=True)
    proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
    sys.stderr.write(proc.stderr[-4000:])
    rows = []
    for line in proc.stdout.splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def ratios(ours, peer):
    """Speedup rows for matching (model, size, batch, mode), per peer variant (eager / compiled)."""
    name_map = {"pointnet2_msg": "pointnet2", "gns": "gns"}
    index = {}
    for r in ours:
        if r.get("source") == "vhr_jax" and "median_ms" in r and r.get("mode") not in ("graph_build", "fps"):
            index.setdefault((r["model"], r["size"], r["batch"], r["mode"]), []).append(r)
    out = []
    for p in peer:
        if "median_ms" not in p:
            continue
        key = (name_map.get(p.get("model"), p.get("model")), p.get("size"), p.get("batch"), p.get("mode"))
        mine_rows = list(index.get(key, []))
        if key[0] == "gns" and key[3] == "train":  # the peer trains on prebuilt graphs: train_model is the like row
            mine_rows += index.get(key[:3] + ("train_model",), [])
        for mine in mine_rows:  # one ratio per GNS dtype (and JAX mode)
            out.append(dict(source="ratio", model=key[0], size=key[1], batch=key[2], mode=key[3], jax_mode=mine["mode"],
                            peer_compiled=p.get("compiled", False),
                            peer_median_ms=p["median_ms"], jax_median_ms=mine["median_ms"], speedup=p["median_ms"] / mine["median_ms"],
                            jax_dtype=mine.get("dtype", "float32"), jax_edge_block=mine.get("edge_block"),
                            jax_sorted_receivers=mine.get("sorted_receivers"),
                            jax_device=mine["device_name"],
                            peer_device=p.get("device_name"), peer_tf32=p.get("matmul_tf32")))
    return out


# --------------------------------------------------------------------------------------------
def table_line(r):
    if r.get("source") == "ratio":
        tag = "compiled" if r["peer_compiled"] else "eager"
        return (f"ratio  {r['model']:9s} {r['size']:9s} B={r['batch']:<4d} {r['mode']:11s} peer({tag}) {r['peer_median_ms']:10.2f} ms"
                f" / jax {r.get('jax_mode', r['mode'])} {r['jax_dtype']} {r.get('jax_edge_block') or ''}"
                f"{' unsorted' if r.get('jax_sorted_receivers') is False else ''}"
                f" {r['jax_median_ms']:10.2f} ms"
                f" = {r['speedup']:7.2f}x")
    if r.get("mode") == "error":
        return f"{r.get('source', ''):8s} {r.get('model', ''):9s} {r.get('size', ''):9s} B={r.get('batch', '')} ERROR {r.get('error', '')[:120]}"
    rate = r.get("frames_per_s") or r.get("samples_per_s")
    rate_s = f"{rate:10.1f}/s" if rate else " " * 12
    extra = r.get("graph_method", "") if r.get("mode") == "graph_build" else (
        r.get("dtype", "") + (f" kernel{r.get('edge_block_rows')}w{r.get('edge_block_warps')}"
                              + (f"p{r['edge_block_programs']}" if r.get("edge_block_programs") else "")
                              + ("+bwd" if r.get("edge_block_backward") == "kernel" else "")
                              if r.get("edge_block") == "kernel" else "")
        + (f" budget{r['batch_edges_per_frame']}" if r.get("batch_edges_per_frame") else "")
        + (f" L{r['cell_candidates']}" if r.get("cell_candidates") else "")
        + (" unsorted" if r.get("sorted_receivers") is False else "")
        + (f" {r['optimizer']}" if r.get("optimizer") not in (None, "adam") else ""))
    if r.get("mode") == "fps":
        extra = (f"kernel {r.get('fps_reduction')} warps {r.get('fps_warps') or 'auto'}" if r.get("fps_method") == "kernel"
                 else f"unroll {r['fps_unroll']}")
    src = r.get("source", "torch")
    model = r.get("model", "")
    return (f"{src:8s} {model:13s} {r.get('size', ''):9s} B={r.get('batch', 0):<4d} {r.get('mode', ''):11s} {extra:11s} "
            f"compile {r.get('compile_s', r.get('first_call_s', 0.0)) or 0.0:7.2f}s  median {r['median_ms']:10.3f} ms  {rate_s}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", default="gns,pointnet2", help="comma list of gns, pointnet2, mlp")
    p.add_argument("--sizes", default="dressing,bathing,primitive")
    p.add_argument("--batches", default="1,8,256")
    p.add_argument("--modes", default="infer,infer_vmap,infer_model,graph_build,fps,train,train_model")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--train-iters", type=int, default=10)
    p.add_argument("--graph-method", default=gns.GNSConfig().graph_method.value, choices=[m.value for m in graph.GraphMethod])
    p.add_argument("--fps-unroll", default="1,8", help="FPS loop unroll factors timed in the fps rows")
    p.add_argument("--fps-warps", default="0,4,8",
                   help="warps of the FPS kernel timed in the fps rows (0: the kernel's default)")
    p.add_argument("--fps-method", choices=["loop", "kernel"], default="loop",
                   help="FPS of the PointNet++ model rows (PointNet2Config.fps_method; the fps rows time both)")
    p.add_argument("--gns-dtype", default="float32",
                   help="comma list of the GNS computation dtypes timed, each a row set (float32, bfloat16)")
    p.add_argument("--gns-edge-block", default="xla",
                   help="comma list of the GNS edge updates timed (GNSConfig.edge_block: xla, kernel), each a row set")
    p.add_argument("--gns-edge-rows", default=str(gns.edge_kernel.ROWS),
                   help="comma list of edges per kernel program timed with --gns-edge-block kernel (GNSConfig.edge_block_rows)")
    p.add_argument("--gns-edge-warps", default=str(gns.edge_kernel.WARPS),
                   help="comma list of GPU warps per kernel program timed with --gns-edge-block kernel")
    p.add_argument("--gns-edge-backward", default="xla",
                   help="comma list of the kernel rows' backward chains (GNSConfig.edge_block_backward: xla, kernel); "
                        "the backward kernel's rows time training only")
    p.add_argument("--gns-edge-programs", default="0",
                   help="comma list of persistent forward-kernel programs timed with --gns-edge-block kernel "
                        "(GNSConfig.edge_block_programs; 0: one program per block)")
    p.add_argument("--gns-edges-per-point", type=int, default=0,
                   help="GNS edge slots per point of the capacity N (0: fitted to the inputs; the paper preset "
                        "has 24, about twice what dressing frames fill)")
    p.add_argument("--gns-batch-edges", default="0",
                   help="comma list of GNSConfig.batch_edges_per_frame values timed for each GNS variant (0: none, each "
                        "frame its own capacity; N: a batch shares B x N edge slots, in the infer and train rows)")
    p.add_argument("--gns-sorted-receivers", default="1",
                   help="comma list of 1 / 0: the GNS's sums over receivers assume them sorted, as the radius graph "
                        "lays them out (EncodeProcessDecode.sorted_receivers), or not (the same function; a baseline)")
    p.add_argument("--gns-cell-candidates", default="0",
                   help="comma list of GNSConfig.cell_candidates values timed for each GNS variant (0: none, every "
                        "point reads all 27 C slots of its buckets; L: the occupied ones packed into L)")
    p.add_argument("--optimizers", default="flat_params",
                   help=f"comma list of {sorted(OPTIMIZERS)} timed in the train and train_model rows: Adam per "
                        "parameter leaf, over the raveled parameters (optax.flatten), or on parameters kept raveled "
                        "between steps (flat_params, as vhr_jax.train's chunk runs them); the same updates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--peer", default=None, help="folder holding the PyTorch peer's bench.py (run in the same invocation)")
    p.add_argument("--peer-python", default=sys.executable, help="Python with torch for the peer")
    p.add_argument("--peer-batches", default="1,8", help="batches the peer dumps and runs")
    p.add_argument("--peer-args", default="", help="extra arguments for the peer, e.g. '--compile on --tf32 on'")
    p.add_argument("--peer-dump-only", action="store_true", help="use the peer's inputs but do not run its benchmark")
    p.add_argument("--profile", action="store_true", help="add each program's top ops (kernel_profile.py)")
    p.add_argument("--dump-hlo", default=None, metavar="DIR",
                   help="write each timed program's optimised HLO (gzipped) into DIR; its row names the file")
    p.add_argument("--inputs", default=None, help="folder of peer-dumped npz inputs (default: experiments/out/peer_inputs with --peer)")
    args = p.parse_args()
    global PROFILE, FPS_METHOD, DUMP_HLO
    PROFILE = args.profile
    DUMP_HLO = args.dump_hlo
    FPS_METHOD = args.fps_method
    args.models = args.models.split(",")
    args.fps_unroll = [int(u) for u in args.fps_unroll.split(",")]
    args.fps_warps = [int(w) for w in args.fps_warps.split(",")]
    args.modes = set(args.modes.split(","))
    args.gns_dtype = args.gns_dtype.split(",")
    for dtype in args.gns_dtype:
        if dtype not in gns.DTYPES:
            p.error(f"--gns-dtype: {dtype!r} is not one of {sorted(gns.DTYPES)}")
    args.gns_edge_block = args.gns_edge_block.split(",")
    for block in args.gns_edge_block:
        if block not in gns.edge_kernel.EDGE_BLOCKS:
            p.error(f"--gns-edge-block: {block!r} is not one of {list(gns.edge_kernel.EDGE_BLOCKS)}")
    args.gns_edge_rows = [int(r) for r in args.gns_edge_rows.split(",")]
    args.gns_edge_warps = [int(w) for w in args.gns_edge_warps.split(",")]
    args.gns_edge_programs = [int(x) for x in args.gns_edge_programs.split(",")]
    args.gns_batch_edges = [int(x) for x in args.gns_batch_edges.split(",")]
    args.gns_sorted_receivers = [int(x) for x in args.gns_sorted_receivers.split(",")]
    args.optimizers = args.optimizers.split(",")
    if unknown := sorted(set(args.optimizers) - set(OPTIMIZERS)):
        p.error(f"--optimizers: unknown {unknown}; choose from {sorted(OPTIMIZERS)}")
    args.gns_cell_candidates = [int(x) for x in args.gns_cell_candidates.split(",")]
    if not set(args.gns_sorted_receivers) <= {0, 1}:
        p.error(f"--gns-sorted-receivers: each value must be 1 or 0, got {args.gns_sorted_receivers}")
    args.gns_edge_backward = args.gns_edge_backward.split(",")
    for backward in args.gns_edge_backward:
        if backward not in gns.edge_kernel.EDGE_BACKWARDS:
            p.error(f"--gns-edge-backward: {backward!r} is not one of {list(gns.edge_kernel.EDGE_BACKWARDS)}")
    sizes = args.sizes.split(",")
    batches = [int(b) for b in args.batches.split(",")]
    base = env_info()
    rows = []

    def emit(rec):
        rows.append(rec)
        print(json.dumps(rec), flush=True)
        print(table_line(rec), file=sys.stderr, flush=True)

    inputs_dir = args.inputs
    peer_rows = []
    if args.peer:
        inputs_dir = inputs_dir or os.path.join(os.path.dirname(os.path.abspath(__file__)), "out", "peer_inputs")
        os.makedirs(inputs_dir, exist_ok=True)
        peer_rows = run_peer(args, sizes, inputs_dir)
        for r in peer_rows:  # printed now: a time limit later must not lose them
            r.setdefault("source", "torch_peer")
            emit(r)
    for name in args.models:
        for size in sizes:
            for batch in batches:
                data = peer_batch(inputs_dir, size, batch) if inputs_dir else None
                data = data or synthetic_batch(size, batch, args.seed)
                for fields in (gns_variants(args) if name == "gns" else [{}]):
                    try:
                        bench_model(name, size, batch, data, args, base, emit, fields)
                    except Exception as exc:  # report and go on (e.g. out of memory at large batch)
                        emit(dict(base, model=name, size=size, batch=batch, mode="error", **fields,
                                  error=f"{type(exc).__name__}: {exc}"[:2000]))
    for r in ratios(rows, peer_rows):
        emit(r)


if __name__ == "__main__":
    main()
