"""GNS: the architecture against a NumPy reference, the invariances, jraph batching, overflow, overfitting."""

import dataclasses

import jax
import jax.numpy as jnp
import jraph
import numpy as np
import pytest
from model_fixtures import init_params, overfit, padded_observation, random_cloud, random_force, small_gns, stack

from vhr_jax.models import common, count_params, gns, graph
from vhr_jax.models.common import Target

#: The PyTorch peer's and learning_to_simulate's count at latent 128, 2 hidden layers, 10 steps.
PAPER_GNS_PARAMS = 1_588_609


@pytest.fixture(scope="module")
def cloud():
    points, kind = random_cloud(np.random.default_rng(0), 60, 30)
    return points, kind


@pytest.fixture(scope="module")
def model_and_params(cloud):
    model = gns.make_gns(small_gns())
    params = init_params(model)
    return model, params, jax.jit(model.apply)


def test_default_parameter_count():
    obs = padded_observation(*random_cloud(np.random.default_rng(1), 20, 10))
    shapes = jax.eval_shape(gns.make_gns().init, jax.random.key(0), obs)
    assert count_params(shapes) == PAPER_GNS_PARAMS


def _step_reference(xp, p, v, ef, senders, receivers):
    """One interaction step as written in the paper's terms: the first edge layer on the concatenation
    [e, v_sender, v_receiver] with its bias on every edge, plain ops of `xp` (NumPy or jax.numpy)."""
    def mlp(x, q):
        layers = sorted(k for k in q if k.startswith("dense_"))
        for i, name in enumerate(layers):
            x = x @ q[name]["kernel"] + q[name]["bias"]
            if i < len(layers) - 1:
                x = xp.maximum(x, 0.0)
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) / xp.sqrt(var + 1e-6) * q["layer_norm"]["scale"] + q["layer_norm"]["bias"]

    kernel = xp.concatenate([p["edge_in_edge"]["kernel"], p["edge_in_sender"]["kernel"], p["edge_in_receiver"]["kernel"]])
    h = xp.maximum(xp.concatenate([ef, v[senders], v[receivers]], -1) @ kernel + p["edge_in_edge"]["bias"], 0.0)
    edge_update = mlp(h, p["edge_mlp"])
    if xp is np:
        aggregated = np.zeros((v.shape[0], edge_update.shape[-1]))
        np.add.at(aggregated, receivers, edge_update)
    else:
        aggregated = jax.ops.segment_sum(edge_update, receivers, v.shape[0])
    return v + mlp(xp.concatenate([v, aggregated], -1), p["node_mlp"]), ef + edge_update


def test_interaction_step_equals_concatenated_numpy_reference():
    """The split first edge layer (node blocks applied per node before the gather) computes
    MLP([e, v_s, v_r]) of the concatenated layer: outputs against NumPy in
    float64, parameter gradients against plain autodiff of the concatenated layer. Every parameter,
    biases included, is random (initialised biases are zero and would hide a misplaced bias)."""
    rng = np.random.default_rng(2)
    n, e, latent = 9, 20, 8
    senders = rng.integers(0, n, e).astype(np.int32)
    receivers = rng.integers(0, n, e).astype(np.int32)
    v = rng.normal(size=(n, latent)).astype(np.float32)
    ef = rng.normal(size=(e, latent)).astype(np.float32)
    g = jraph.GraphsTuple(nodes=v, edges=ef, senders=senders, receivers=receivers,
                          n_node=np.array([n]), n_edge=np.array([e]), globals=None)
    step = gns.InteractionStep(latent_size=latent, hidden_size=16, hidden_layers=2, layer_norm=True)
    params = jax.jit(step.init)(jax.random.key(1), g)["params"]
    params = jax.tree_util.tree_map(lambda a: a + 0.3 * rng.normal(size=a.shape).astype(np.float32), params)
    out = jax.jit(step.apply)({"params": params}, g)
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    nodes, edges = _step_reference(np, p, v.astype(np.float64), ef.astype(np.float64), senders, receivers)
    np.testing.assert_allclose(np.asarray(out.edges), edges, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out.nodes), nodes, rtol=1e-4, atol=1e-4)

    def loss_step(q):
        o = step.apply({"params": q}, g)
        return jnp.sum(o.nodes ** 2) + jnp.sum(jnp.sin(o.edges))

    def loss_reference(q):
        nodes_, edges_ = _step_reference(jnp, q, v, ef, senders, receivers)
        return jnp.sum(nodes_ ** 2) + jnp.sum(jnp.sin(edges_))

    got, want = jax.jit(jax.grad(loss_step))(params), jax.jit(jax.grad(loss_reference))(params)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-4, err_msg=jax.tree_util.keystr(path))


def test_translation_invariance_is_exact(model_and_params):
    """Points on a 2^-10 m grid shifted by a grid multiple: differences are exact in float32."""
    model, params, apply = model_and_params
    rng = np.random.default_rng(3)
    points, kind = random_cloud(rng, 60, 30)
    points = (np.round(points * 1024) / 1024).astype(np.float32)
    shift = np.array([0.25, -0.5, 0.125], np.float32)
    a = apply(params, padded_observation(points, kind))
    b = apply(params, padded_observation(points + shift, kind))
    assert np.any(np.asarray(a.value) != 0)
    np.testing.assert_array_equal(np.asarray(a.value), np.asarray(b.value))


def test_permutation_equivariance(model_and_params, cloud):
    model, params, apply = model_and_params
    points, kind = cloud
    perm = np.random.default_rng(4).permutation(len(points))
    a = apply(params, padded_observation(points, kind))
    b = apply(params, padded_observation(points[perm], kind[perm]))
    np.testing.assert_allclose(np.asarray(b.value), np.asarray(a.value)[perm], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(b.valid), np.asarray(a.valid)[perm])


def test_padding_invariance(model_and_params, cloud):
    """Extra masked points (holding garbage, inserted between real ones) change no valid output."""
    model, params, apply = model_and_params
    points, kind = cloud
    n = len(points)
    a = apply(params, padded_observation(points, kind))
    padded = padded_observation(points, kind, capacity=n + 17, pad_value=0.01)
    order = np.random.default_rng(5).permutation(n + 17)
    shuffled = jax.tree_util.tree_map(lambda x: x[order] if x.ndim and x.shape[0] == n + 17 else x, padded)
    b = jax.jit(model.apply)(params, shuffled)
    inverse = np.argsort(order)
    np.testing.assert_allclose(np.asarray(b.value)[inverse][:n], np.asarray(a.value), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(b.value)[inverse][n:], 0.0)


def test_jraph_batched_graph_matches_per_frame(model_and_params):
    """Two frames batched on the host with jraph's padding give each frame's own outputs."""
    model, params, _ = model_and_params
    config = model.config
    rng = np.random.default_rng(6)
    net = gns.EncodeProcessDecode(config)
    inputs = [common.point_inputs(padded_observation(*random_cloud(rng, n, 12), capacity=60), Target.FORCE) for n in (30, 45)]
    graphs, _ = jax.jit(jax.vmap(lambda i: gns.frame_graph(config, i)))(stack(inputs))
    singles = np.asarray(jax.jit(jax.vmap(lambda g: net.apply({"params": params}, g)))(graphs))[:, :-1, 0]
    frames = [jax.tree_util.tree_map(lambda x, b=b: np.asarray(x[b]), graphs) for b in range(2)]
    batch = graph.pad_graphs(frames, node_capacity=160, edge_capacity=2 * config.edge_capacity + 64, graph_capacity=6)
    out = np.asarray(jax.jit(lambda g: net.apply({"params": params}, g))(batch))[:, 0]
    np.testing.assert_allclose(out[:60], singles[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out[61:121], singles[1], rtol=1e-5, atol=1e-5)


def test_edge_overflow_sets_the_prediction_flag(model_and_params, cloud):
    """RELIABILITY row 3: a graph over its edge budget is flagged in jit and named on the host."""
    _, params, _ = model_and_params  # parameter shapes do not depend on the edge capacity
    obs = padded_observation(*cloud)
    config = small_gns(edge_capacity=16)
    model = gns.make_gns(config)
    pred, edges = jax.jit(lambda o: (model.apply(params, o), gns.count_edges(config, o)))(obs)
    assert bool(pred.overflow) and bool(np.all(np.isfinite(np.asarray(pred.value))))
    with pytest.raises(ValueError, match=f"{int(edges.count)} edges but edge_capacity is 16"):
        graph.check_edge_capacity(edges)


def test_config_validation():
    with pytest.raises(ValueError, match="latent_size"):
        gns.GNSConfig(latent_size=0)
    with pytest.raises(ValueError, match="edge_capacity"):
        gns.GNSConfig(edge_capacity=-3)
    with pytest.raises(ValueError, match="cell_candidates"):
        gns.GNSConfig(cell_candidates=0)
    assert gns.GNSConfig(target="contact").target is Target.CONTACT
    assert gns.GNSConfig().edge_capacity_for(100) == gns.EDGES_PER_POINT * 100


@pytest.mark.parametrize("dtype", sorted(gns.DTYPES))
def test_overfits_a_small_batch(dtype):
    target = Target.FORCE
    rng = np.random.default_rng(7)
    clouds = [random_cloud(rng, 30, 14) for _ in range(2)]
    obs = stack([padded_observation(p, k, capacity=48) for p, k in clouds])
    force = np.stack([np.pad(random_force(rng, p, k), (0, 48 - len(k))) for p, k in clouds])
    model = gns.make_gns(dataclasses.replace(small_gns(target), dtype=dtype))
    first, last = overfit(model, target, obs, force, steps=300)
    assert last < first / 100, (first, last)


def test_bfloat16_computes_in_bfloat16_with_float32_parameters(cloud):
    """``dtype="bfloat16"``: same parameters (float32, one checkpoint for both), bf16 matmuls,
    and outputs within bf16's rounding of the float32 model's (8-bit mantissa: ~0.4 % per op)."""
    obs = padded_observation(*cloud)
    f32 = gns.make_gns(small_gns())
    bf16 = gns.make_gns(dataclasses.replace(small_gns(), dtype="bfloat16"))
    params = init_params(f32)
    params_bf16 = jax.jit(bf16.init)(jax.random.key(0), obs)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(params_bf16)
    assert {x.dtype for x in jax.tree_util.tree_leaves(params_bf16)} == {jnp.dtype(jnp.float32)}

    def dot_dtypes(model):
        text = jax.jit(model.apply).lower(params, obs).as_text()
        return [line.rsplit("->", 1)[-1].strip() for line in text.splitlines() if "dot_general" in line]

    assert dot_dtypes(f32) and all("f32" in d for d in dot_dtypes(f32))
    bf16_dots = dot_dtypes(bf16)
    # Every processor and encoder matmul in bf16; only the decoder's three in f32.
    assert sum("bf16" in d for d in bf16_dots) == len(bf16_dots) - 3, bf16_dots

    ref = np.asarray(jax.jit(f32.apply)(params, obs).value)
    out = jax.jit(bf16.apply)(params, obs)
    assert out.value.dtype == jnp.float32
    valid = np.asarray(out.valid)
    err = np.linalg.norm(np.asarray(out.value)[valid] - ref[valid]) / np.linalg.norm(ref[valid])
    assert 1e-5 < err < 3e-2, err  # differs (it really is bf16), but only by rounding

    grad = jax.grad(lambda p: jnp.sum(bf16.apply(params, obs.replace(points=p)).value))(obs.points)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
    with pytest.raises(ValueError, match="dtype"):
        gns.GNSConfig(dtype="float16")



@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_gather_rows_cotangent_is_a_float32_row_sum(dtype):
    """gns.gather_rows is x[index] forward; its cotangent equals the NumPy float64 sum of the edges'
    cotangents per row (np.add.at), rounded once to the dtype: no per-addition bfloat16 rounding."""
    rng = np.random.default_rng(3)
    n, e, h = 37, 900, 16
    x = jnp.asarray(rng.normal(size=(n, h)), dtype)
    index = jnp.asarray(rng.integers(0, n, size=e), jnp.int32)
    cot = rng.normal(size=(e, h)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(gns.gather_rows(x, index)), np.asarray(x[index]))
    _, vjp = jax.vjp(lambda v: gns.gather_rows(v, index), x)
    (got,) = vjp(jnp.asarray(cot, dtype))
    want = np.zeros((n, h))
    np.add.at(want, np.asarray(index), np.asarray(jnp.asarray(cot, dtype), np.float64))
    assert got.dtype == dtype
    # float32: sums of ~24 terms in float32; bfloat16: one rounding of the float32 sum (half an ulp, 2^-9)
    rtol = 1e-5 if dtype == jnp.float32 else 2.0**-8
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=rtol, atol=1e-5)
    if dtype == jnp.bfloat16:  # plain indexing's bfloat16 scatter-add rounds at every addition: worse
        (plain,) = jax.vjp(lambda v: v[index], x)[1](jnp.asarray(cot, dtype))
        err = lambda a: np.abs(np.asarray(a, np.float64) - want).max()
        assert err(got) < err(plain)
    batched = jax.vmap(lambda v: jax.vjp(lambda w: gns.gather_rows(w, index), v)[1](jnp.asarray(cot, dtype))[0])
    np.testing.assert_array_equal(np.asarray(batched(jnp.stack([x, x]))[1]), np.asarray(got))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_layer_norm_equals_a_float64_reference_and_keeps_no_float32_copy(dtype):
    """common.layer_norm (the GNS's LayerNorm): NumPy float64 values, flax's nn.LayerNorm gradients (plain
    autodiff) to rounding, numerical gradients in float64; its backward keeps no float32 array of the input's size."""
    import contextlib
    import io

    import flax.linen as nn
    from jax.ad_checkpoint import print_saved_residuals
    from jax.test_util import check_grads

    def float32_residuals(f, x):  # the saved float32 arrays of at least x's size, from JAX's own listing
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            print_saved_residuals(f, x)
        shapes = [line.split()[0] for line in out.getvalue().splitlines()  # not the loss's captured weights
                  if line.startswith("f32[") and "constant" not in line]
        return [s for s in shapes if np.prod([int(d) for d in s[4:-1].split(",") if d]) >= x.size]

    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(3, 7, 32)) * 2.0 + 0.5, dtype).at[0, 0].set(1.25)  # one constant row: var 0
    scale = jnp.asarray(1.0 + 0.3 * rng.normal(size=32), jnp.float32)
    bias = jnp.asarray(0.2 * rng.normal(size=32), jnp.float32)
    eps = common.LAYER_NORM_EPSILON
    xd = np.asarray(x, np.float64)
    mean, var = xd.mean(-1, keepdims=True), xd.var(-1, keepdims=True)
    want = (xd - mean) / np.sqrt(var + eps) * np.asarray(scale, np.float64) + np.asarray(bias, np.float64)
    got = common.layer_norm(x, scale, bias)
    assert got.dtype == dtype
    rtol = 1e-5 if dtype == jnp.float32 else 2.0**-8
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=rtol, atol=rtol)

    weights = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    flax_norm = nn.LayerNorm(dtype=dtype)
    flax_params = {"params": {"scale": scale, "bias": bias}}
    ours = jax.grad(lambda x, s, b: jnp.sum(common.layer_norm(x, s, b).astype(jnp.float32) * weights), (0, 1, 2))
    theirs = jax.grad(lambda x, s, b: jnp.sum(flax_norm.apply({"params": {"scale": s, "bias": b}}, x)
                                              .astype(jnp.float32) * weights), (0, 1, 2))
    assert flax_norm.apply(flax_params, x).dtype == dtype
    for a, b in zip(ours(x, scale, bias), theirs(x, scale, bias)):
        assert a.dtype == b.dtype
        scale_ab = float(np.abs(np.asarray(b, np.float64)).max())
        tol = 1e-5 if dtype == jnp.float32 else 2.0**-7
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=tol * scale_ab)

    with jax.enable_x64(True):
        x64 = jnp.asarray(xd[1:])  # non-constant rows (the variance clip has no derivative at 0)
        check_grads(lambda x, s, b: common.layer_norm(x, s, b), (x64, jnp.asarray(scale, jnp.float64),
                    jnp.asarray(bias, jnp.float64)), order=1, modes=("rev",), atol=1e-6, rtol=1e-6)

    kept = float32_residuals(lambda x: jnp.sum(common.layer_norm(x, scale, bias).astype(jnp.float32) * weights), x)
    assert len(kept) == (0 if dtype == jnp.bfloat16 else 1), kept  # float32: x itself
    plain = float32_residuals(lambda x: jnp.sum(flax_norm.apply(flax_params, x).astype(jnp.float32) * weights), x)
    assert len(plain) >= 3, plain  # what it replaces: the square, the centred and the normalised input


def _budget_batch(rng, sizes, capacity=60):
    obs = stack([padded_observation(*random_cloud(rng, n, n // 2), capacity=capacity) for n in sizes])
    return obs


def test_batch_edge_budget_equals_per_frame_capacity_when_the_edges_fit(model_and_params):
    """GNSConfig.batch_edges_per_frame: frames sharing a batch budget give the same predictions and
    gradients as frames with their own capacity, when the batch's edges fit; nothing is flagged."""
    _, params, _ = model_and_params
    rng = np.random.default_rng(11)
    obs = _budget_batch(rng, (30, 8, 38, 20))
    base_config = small_gns(edge_capacity=1024)
    counts = np.asarray(jax.vmap(lambda o: gns.count_edges(base_config, o).count)(obs))
    budget = int(np.ceil(counts.sum() / 4)) + 3  # per frame on average; far below the 1,024 slots per frame
    assert counts.max() > budget  # one frame alone holds more than the average: a per-frame capacity this small would cut it
    base = gns.make_gns(base_config)
    shared = gns.make_gns(dataclasses.replace(base_config, batch_edges_per_frame=budget))
    want, got = (jax.jit(m.apply_batch)(params, obs) for m in (base, shared))
    assert not np.any(np.asarray(got.overflow)) and not np.any(np.asarray(want.overflow))
    np.testing.assert_allclose(np.asarray(got.value), np.asarray(want.value), rtol=1e-5, atol=1e-6)

    def loss(m):
        return lambda p: jnp.sum(m.apply_batch(p, obs).value ** 2)

    g_want, g_got = (jax.jit(jax.grad(loss(m)))(params) for m in (base, shared))
    for a, b in zip(jax.tree_util.tree_leaves(g_want), jax.tree_util.tree_leaves(g_got)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6)
    # Every node's raw output (cloth points too, whose predictions are masked to zero), not only the
    # object points': no padding edge of the compacted graph reaches a real node.
    net = gns.EncodeProcessDecode(base_config)
    inputs = jax.vmap(lambda o: common.point_inputs(o, Target.FORCE))(obs)
    graphs, edges = jax.vmap(lambda i: gns.frame_graph(base_config, i))(inputs)
    flat = graph.concatenate_frames(graphs)
    compact, _, lost = graph.compact_batch_edges(flat, edges.mask.reshape(-1), 4, 4 * budget)
    raw = [np.asarray(net.apply({"params": params}, g))[:, 0].reshape(4, -1)[:, :-1] for g in (flat, compact)]
    assert not np.any(np.asarray(lost))
    np.testing.assert_allclose(raw[1], raw[0], rtol=1e-5, atol=1e-6)


def test_batch_edge_budget_flags_the_frames_that_lost_edges(model_and_params):
    """Over budget: the frames whose edges all fit (in batch order) keep their predictions, the first
    frame cut and every later frame with edges are flagged overflow; a later frame without edges is not."""
    _, params, _ = model_and_params
    rng = np.random.default_rng(12)
    cloth_free = padded_observation(*random_cloud(rng, 0, 20), capacity=60)  # no cloth point: no edge
    obs = stack([padded_observation(*random_cloud(rng, n, n // 2), capacity=60) for n in (30, 38, 35)] + [cloth_free])
    base_config = small_gns(edge_capacity=1024)
    counts = np.asarray(jax.vmap(lambda o: gns.count_edges(base_config, o).count)(obs))
    assert counts[3] == 0 and np.all(counts[:3] > 0)
    budget = int(counts[0] + counts[1] // 2) // 4 + 1  # frame 0 fits, frame 1 is cut, frame 2 gets nothing
    assert counts[0] <= 4 * budget < counts[0] + counts[1]
    want = jax.jit(gns.make_gns(base_config).apply_batch)(params, obs)
    got = jax.jit(gns.make_gns(dataclasses.replace(base_config, batch_edges_per_frame=budget)).apply_batch)(params, obs)
    np.testing.assert_array_equal(np.asarray(got.overflow), [False, True, True, False])
    np.testing.assert_allclose(np.asarray(got.value)[[0, 3]], np.asarray(want.value)[[0, 3]], rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(got.value)))


def test_compact_batch_edges_keeps_the_live_edges_in_order():
    """graph.compact_batch_edges against a NumPy reference: the live edges of the flat batch, in
    order, in the first slots; padding slots at the last node with zero features; n_edge sums to
    the capacity."""
    rng = np.random.default_rng(13)
    frames, slots, nodes = 3, 10, 7
    live = rng.uniform(size=frames * slots) < 0.45
    senders = rng.integers(0, nodes, size=frames * slots).astype(np.int32) + np.repeat(np.arange(frames), slots) * nodes
    receivers = rng.integers(0, nodes, size=frames * slots).astype(np.int32) + np.repeat(np.arange(frames), slots) * nodes
    feats = rng.normal(size=(frames * slots, 4)).astype(np.float32)
    flat = jraph.GraphsTuple(nodes=np.zeros((frames * nodes, 2), np.float32), edges=feats, senders=senders,
                             receivers=receivers, n_node=np.full(2 * frames, 1, np.int32),
                             n_edge=np.full(2 * frames, 5, np.int32), globals=None)
    for capacity in (int(live.sum()) + 4, int(live.sum()) - 2):
        out, kept, lost = jax.jit(graph.compact_batch_edges, static_argnums=(2, 3))(flat, live, frames, capacity)
        order = np.flatnonzero(live)[:capacity]
        k = len(order)
        np.testing.assert_array_equal(np.asarray(kept), np.arange(capacity) < k)
        np.testing.assert_array_equal(np.asarray(out.senders)[:k], senders[order])
        np.testing.assert_array_equal(np.asarray(out.receivers)[:k], receivers[order])
        np.testing.assert_array_equal(np.asarray(out.edges)[:k], feats[order])
        assert np.all(np.asarray(out.senders)[k:] == frames * nodes - 1) and np.all(np.asarray(out.edges)[k:] == 0)
        assert int(np.asarray(out.n_edge).sum()) == capacity
        per_frame = live.reshape(frames, slots).sum(1)
        np.testing.assert_array_equal(np.asarray(lost), (np.cumsum(per_frame) > capacity) & (per_frame > 0))


@pytest.mark.parametrize("edge_block", ["xla", "kernel"])
def test_sorted_receivers_is_the_same_function_with_sorted_scatters(model_and_params, cloud, edge_block):
    """EncodeProcessDecode(sorted_receivers=True) on the radius graph's layout equals the network without
    the promise on the same edges in a random order (outputs and parameter gradients); its sums over
    receivers lower to scatters that may assume sorted indices (two a processor step: the aggregation
    and the receiver rows' cotangent), and only those."""
    _, params, _ = model_and_params
    config = dataclasses.replace(small_gns(), edge_block=edge_block, edge_block_rows=64)
    g, edges = gns.frame_graph(config, common.point_inputs(padded_observation(*cloud), Target.FORCE))
    order = np.random.default_rng(14).permutation(g.senders.shape[0])
    shuffled = g._replace(edges=g.edges[order], senders=g.senders[order], receivers=g.receivers[order])
    assert np.any(np.diff(np.asarray(shuffled.receivers)) < 0)

    def loss(net, graph_, live):
        return lambda p: jnp.sum(net.apply({"params": p}, graph_, live)[:-1] ** 2)  # the padding node's output aside

    nets = [gns.EncodeProcessDecode(config, sorted_receivers=True),
            gns.EncodeProcessDecode(config)]
    runs = [(nets[0], g, edges.mask), (nets[1], shuffled, edges.mask[order])]
    outs = [np.asarray(jax.jit(lambda p, n=n, h=h, m=m: n.apply({"params": p}, h, m)[:-1])(params)) for n, h, m in runs]
    np.testing.assert_allclose(outs[0], outs[1], rtol=1e-5, atol=1e-6)
    grads = [jax.jit(jax.grad(loss(*run)))(params) for run in runs]
    for a, b in zip(jax.tree_util.tree_leaves(grads[0]), jax.tree_util.tree_leaves(grads[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
    for (net, graph_, live), want in zip(runs, (2 * config.message_passing_steps, 0)):
        text = jax.jit(jax.grad(loss(net, graph_, live))).lower(params).as_text()
        assert text.count("indices_are_sorted = true") == want


def test_cell_candidates_give_the_same_predictions_and_flag_a_short_budget(model_and_params, cloud):
    """GNSConfig.cell_candidates: a cell-list graph reading only the occupied candidate slots predicts what
    the full read does; a budget below a point's candidates flags the frame (never a silent cut)."""
    _, params, _ = model_and_params
    obs = padded_observation(*cloud, capacity=120)
    base = small_gns()
    cells = dataclasses.replace(base, graph_method=graph.GraphMethod.CELL_LIST)
    most = int(gns.count_edges(cells, obs).max_candidates)
    assert 0 < most < 27 * cells.cell_capacity
    want = jax.jit(gns.make_gns(cells).apply)(params, obs)
    got = jax.jit(gns.make_gns(dataclasses.replace(cells, cell_candidates=most)).apply)(params, obs)
    assert not bool(want.overflow) and not bool(got.overflow)
    np.testing.assert_allclose(np.asarray(got.value), np.asarray(want.value), rtol=1e-5, atol=1e-6)
    short = jax.jit(gns.make_gns(dataclasses.replace(cells, cell_candidates=most - 1)).apply)(params, obs)
    assert bool(short.overflow)
