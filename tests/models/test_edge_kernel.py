"""The fused GNS edge update (``edge_block="kernel"``) against a NumPy float64 reference, its
hand-written backward pass against autodiff of the XLA ops, and the GNS with it against the GNS without.

On this CPU the kernel runs in Pallas' interpret mode (the same kernel body as XLA ops); on a GPU
the same tests compare the Triton-compiled kernel (``gpu_suite.sh gpu_tests_edge``)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_fixtures import init_params, padded_observation, random_cloud, small_gns, stack

from vhr_jax.models import edge_kernel, gns


@pytest.fixture(autouse=True)
def full_precision_matmuls():
    """float32 products in float32: on a GPU both the kernel's and XLA's would be TF32 by default
    (10-bit mantissas), which the float64 reference would not match; on the CPU this changes nothing."""
    with jax.default_matmul_precision("highest"):
        yield


def _random_block(rng, e, n, latent, hidden, layers):
    widths = [latent] + [hidden] * (layers - 1) + [latent]
    kernels = tuple(jnp.asarray(rng.normal(size=(a, b)) / np.sqrt(a), jnp.float32) for a, b in zip(widths[:-1], widths[1:]))
    biases = tuple(jnp.asarray(0.1 * rng.normal(size=(b,)), jnp.float32) for b in widths[1:])
    weights = edge_kernel.EdgeWeights(kernels, biases, jnp.asarray(1 + 0.1 * rng.normal(size=latent), jnp.float32),
                                      jnp.asarray(0.1 * rng.normal(size=latent), jnp.float32))
    edges = jnp.asarray(rng.normal(size=(e, latent)), jnp.float32)
    projected = jnp.asarray(rng.normal(size=(n, 2 * widths[1])), jnp.float32)  # the first layer's width
    senders = jnp.asarray(rng.integers(0, n, e), jnp.int32)
    receivers = jnp.asarray(rng.integers(0, n, e), jnp.int32)
    return edges, projected, senders, receivers, weights


def _numpy_block(edges, projected, senders, receivers, weights, eps=1e-6):
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    e, p, s, r = f(edges), f(projected), np.asarray(senders), np.asarray(receivers)
    h = p.shape[1] // 2
    z = e @ f(weights.kernels[0]) + f(weights.biases[0]) + p[s, :h] + p[r, h:]
    for k, b in zip(weights.kernels[1:], weights.biases[1:]):
        z = np.maximum(z, 0.0) @ f(k) + f(b)
    mu = z.mean(-1, keepdims=True)
    var = ((z - mu) ** 2).mean(-1, keepdims=True)
    m = (z - mu) / np.sqrt(var + eps) * f(weights.scale) + f(weights.offset)
    return m, e + m


@pytest.mark.parametrize("layers,e,rows", [(1, 64, 16), (2, 200, 64), (3, 37, 16)])
def test_kernel_equals_numpy_reference(layers, e, rows):
    """Messages and new edge latents, E a multiple of the rows and not (the kernel pads)."""
    args = _random_block(np.random.default_rng(layers), e, 23, 32, 16, layers)
    m, new = jax.jit(lambda *a: edge_kernel.edge_block(*a, rows=rows))(*args)
    m_ref, new_ref = _numpy_block(*args)
    np.testing.assert_allclose(np.asarray(m), m_ref, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(new), new_ref, rtol=1e-5, atol=2e-5)
    m_xla, new_xla = jax.jit(edge_kernel.edge_block_reference)(*args)
    np.testing.assert_allclose(np.asarray(m_xla), m_ref, rtol=1e-5, atol=2e-5)


@pytest.mark.parametrize("layers,backward", [(1, "xla"), (2, "xla"), (3, "xla"), (2, "kernel"), (3, "kernel")])
def test_custom_backward_equals_autodiff_of_the_reference(layers, backward):
    """The hand-written backward pass (from the saved pre-activations; its per-edge chain in XLA ops or
    as a kernel) against jax.grad of the XLA ops, for a loss that mixes both outputs, with respect to
    the edges, the node projections and every weight. E = 90 is not a multiple of the 32 rows."""
    args = _random_block(np.random.default_rng(10 + layers), 90, 17, 32, 32, layers)
    edges, projected, senders, receivers, weights = args
    rng = np.random.default_rng(20 + layers)
    w_m = jnp.asarray(rng.normal(size=edges.shape), jnp.float32)
    w_n = jnp.asarray(rng.normal(size=edges.shape), jnp.float32)

    def loss(fn):
        def f(e, p, w):
            m, new = fn(e, p, senders, receivers, w)
            return jnp.sum(jnp.tanh(m) * w_m) + jnp.sum(new * new * w_n)
        return f

    fused = lambda *a: edge_kernel.edge_block(*a, rows=32, backward=backward)  # noqa: E731
    kernel = jax.jit(jax.grad(loss(fused), argnums=(0, 1, 2)))(edges, projected, weights)
    reference = jax.jit(jax.grad(loss(edge_kernel.edge_block_reference), argnums=(0, 1, 2)))(edges, projected, weights)
    assert jax.tree_util.tree_structure(kernel) == jax.tree_util.tree_structure(reference)
    for a, b in zip(jax.tree_util.tree_leaves(kernel), jax.tree_util.tree_leaves(reference)):
        b = np.asarray(b)
        assert np.any(b != 0)
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5 * np.abs(b).max())


def _live_mask(e, rows, dead_blocks):
    """(E,) bool: every edge live except the blocks in `dead_blocks`; one more dead edge inside a live block."""
    live = np.ones(e, bool)
    for b in dead_blocks:
        live[b * rows:(b + 1) * rows] = False
    live[rows + 1] = False  # block 1 stays live: computed like the others
    return live


@pytest.mark.parametrize("backward", ["xla", "kernel"])
def test_dead_blocks_are_zero_and_their_gradients_exact(backward):
    """With `live`, a block of edges without a live edge writes zeros and every other block equals the
    NumPy reference (a dead edge inside a live block too); gradients equal jax.grad of the reference
    with the dead blocks' outputs set to zero (their cotangents vanish exactly). E = 90, 16 rows: the
    last, partial block is dead."""
    rows, e = 16, 90
    args = _random_block(np.random.default_rng(50), e, 19, 32, 32, 2)
    edges, projected, senders, receivers, weights = args
    live = _live_mask(e, rows, dead_blocks=(0, 3, 5))
    assert list(np.asarray(edge_kernel.block_liveness(jnp.asarray(live), rows))) == [0, 1, 1, 0, 1, 0]
    rows_live = np.repeat(np.asarray(edge_kernel.block_liveness(jnp.asarray(live), rows)) != 0, rows)[:e]
    fused = lambda *a: edge_kernel.edge_block(*a, rows=rows, backward=backward, live=jnp.asarray(live))  # noqa: E731
    m, new = jax.jit(fused)(*args)
    m_ref, new_ref = _numpy_block(*args)
    keep = rows_live[:, None]
    np.testing.assert_array_equal(np.asarray(m)[~rows_live], 0)
    np.testing.assert_array_equal(np.asarray(new)[~rows_live], 0)
    np.testing.assert_allclose(np.asarray(m), np.where(keep, m_ref, 0), rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(new), np.where(keep, new_ref, 0), rtol=1e-5, atol=2e-5)

    rng = np.random.default_rng(51)
    w_m = jnp.asarray(rng.normal(size=edges.shape), jnp.float32)
    w_n = jnp.asarray(rng.normal(size=edges.shape), jnp.float32)

    def masked_reference(*a):
        m, new = edge_kernel.edge_block_reference(*a)
        return jnp.where(keep, m, 0), jnp.where(keep, new, 0)

    def loss(fn):
        def f(e_, p, w):
            m, new = fn(e_, p, senders, receivers, w)
            return jnp.sum(jnp.tanh(m) * w_m) + jnp.sum(new * new * w_n)
        return f

    got = jax.jit(jax.grad(loss(fused), argnums=(0, 1, 2)))(edges, projected, weights)
    want = jax.jit(jax.grad(loss(masked_reference), argnums=(0, 1, 2)))(edges, projected, weights)
    np.testing.assert_array_equal(np.asarray(got[0])[~rows_live], 0)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        b = np.asarray(b)
        assert np.any(b != 0)
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5 * np.abs(b).max())


@pytest.mark.parametrize("programs", [1, 3, 64])
def test_persistent_programs_equal_one_program_per_block(programs):
    """Persistent programs (each looping over every programs-th block, the last loop partial; more
    programs than blocks) give the NumPy reference, with dead blocks zero under `live`, under vmap, and
    the same gradients (their forward writes the pre-activations the backward reads)."""
    rows, e = 16, 90
    args = _random_block(np.random.default_rng(60), e, 19, 32, 32, 3)
    m_ref, new_ref = _numpy_block(*args)
    m, new = jax.jit(lambda *a: edge_kernel.edge_block(*a, rows=rows, programs=programs))(*args)
    np.testing.assert_allclose(np.asarray(m), m_ref, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(new), new_ref, rtol=1e-5, atol=2e-5)

    live = jnp.asarray(_live_mask(e, rows, dead_blocks=(0, 3, 5)))
    keep = np.repeat(np.asarray(edge_kernel.block_liveness(live, rows)) != 0, rows)[:e, None]
    m, new = jax.jit(lambda *a: edge_kernel.edge_block(*a, rows=rows, programs=programs, live=live))(*args)
    np.testing.assert_allclose(np.asarray(m), np.where(keep, m_ref, 0), rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(np.asarray(new), np.where(keep, new_ref, 0), rtol=1e-5, atol=2e-5)

    frames = [_random_block(np.random.default_rng(61 + b), 48, 11, 16, 16, 2) for b in range(2)]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)
    out = jax.jit(jax.vmap(lambda *a: edge_kernel.edge_block(*a, rows=16, programs=programs)))(*batched)
    for b, frame in enumerate(frames):
        np.testing.assert_allclose(np.asarray(out[1][b]), _numpy_block(*frame)[1], rtol=1e-5, atol=2e-5)

    edges, projected, senders, receivers, weights = args

    def loss(**kw):
        def f(e_, p, w):
            m, new = edge_kernel.edge_block(e_, p, senders, receivers, w, rows=rows, live=live, **kw)
            return jnp.sum(jnp.tanh(m)) + jnp.sum(new * new)
        return jax.jit(jax.grad(f, argnums=(0, 1, 2)))

    want = loss()(edges, projected, weights)
    got = loss(programs=programs)(edges, projected, weights)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6 * np.abs(np.asarray(b)).max())


def test_live_mask_shape_is_checked():
    args = _random_block(np.random.default_rng(52), 40, 9, 16, 16, 1)
    with pytest.raises(ValueError, match=r"live must be \(40,\)"):
        edge_kernel.edge_block(*args, rows=16, live=jnp.ones(39, bool))


def test_kernel_under_vmap_equals_per_frame():
    """Frames under jax.vmap (a second grid axis) give each frame's own result."""
    rng = np.random.default_rng(30)
    frames = [_random_block(rng, 48, 11, 16, 16, 2) for _ in range(3)]
    batched = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *frames)
    out = jax.jit(jax.vmap(lambda *a: edge_kernel.edge_block(*a, rows=16)))(*batched)
    for b, frame in enumerate(frames):
        m_ref, new_ref = _numpy_block(*frame)
        np.testing.assert_allclose(np.asarray(out[0][b]), m_ref, rtol=1e-5, atol=2e-5)
        np.testing.assert_allclose(np.asarray(out[1][b]), new_ref, rtol=1e-5, atol=2e-5)


def _kernel_config(**kw):
    return dataclasses.replace(small_gns(), edge_block="kernel", edge_block_rows=64, **kw)


def test_gns_with_the_kernel_equals_the_gns_without():
    """Same parameter tree, same predictions (one frame, vmapped, and the flat batch), same gradients
    with respect to the parameters and the input points, with either backward chain."""
    rng = np.random.default_rng(40)
    obs = stack([padded_observation(*random_cloud(rng, 40, 20), capacity=64) for _ in range(2)])
    first = jax.tree_util.tree_map(lambda x: x[0], obs)
    xla, kern = gns.make_gns(small_gns()), gns.make_gns(_kernel_config())
    params = init_params(xla)
    params_k = jax.jit(kern.init)(jax.random.key(0), first)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(params_k)
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params_k)):
        assert a.shape == b.shape and a.dtype == b.dtype

    # The padded capacity leaves whole blocks of padding edges, which the kernel skips.
    mask = jax.jit(lambda o: gns.count_edges(kern.config, o).mask)(first)
    assert np.any(np.asarray(edge_kernel.block_liveness(mask, 64)) == 0)
    ref = np.asarray(jax.jit(xla.apply)(params, first).value)
    assert np.any(ref != 0)
    np.testing.assert_allclose(np.asarray(jax.jit(kern.apply)(params, first).value), ref, rtol=1e-4, atol=1e-5)
    batch_ref = np.asarray(jax.jit(xla.apply_batch)(params, obs).value)
    np.testing.assert_allclose(np.asarray(jax.jit(kern.apply_batch)(params, obs).value), batch_ref, rtol=1e-4, atol=1e-5)
    vmapped = jax.jit(jax.vmap(kern.apply, in_axes=(None, 0)))(params, obs)
    np.testing.assert_allclose(np.asarray(vmapped.value), batch_ref, rtol=1e-4, atol=1e-5)

    def loss(model):
        return lambda p, pts: jnp.sum(model.apply_batch(p, obs.replace(points=pts)).value ** 2)

    g_ref = jax.jit(jax.grad(loss(xla), argnums=(0, 1)))(params, obs.points)
    for backward, programs in (("xla", 0), ("kernel", 0), ("kernel", 2)):
        model = gns.make_gns(_kernel_config(edge_block_backward=backward, edge_block_programs=programs))
        g_k = jax.jit(jax.grad(loss(model), argnums=(0, 1)))(params, obs.points)
        for a, b in zip(jax.tree_util.tree_leaves(g_k), jax.tree_util.tree_leaves(g_ref)):
            a, b = np.asarray(a), np.asarray(b)
            assert np.all(np.isfinite(a))
            np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4 * max(np.abs(b).max(), 1e-12))


def test_bfloat16_kernel_within_rounding_of_float32():
    rng = np.random.default_rng(41)
    first = padded_observation(*random_cloud(rng, 40, 20), capacity=64)
    params = init_params(gns.make_gns(small_gns()))
    ref = np.asarray(jax.jit(gns.make_gns(small_gns()).apply)(params, first).value)
    out = jax.jit(gns.make_gns(_kernel_config(dtype="bfloat16")).apply)(params, first)
    valid = np.asarray(out.valid)
    err = np.linalg.norm(np.asarray(out.value)[valid] - ref[valid]) / np.linalg.norm(ref[valid])
    assert 1e-5 < err < 3e-2, err


def test_config_names_what_the_kernel_cannot_take():
    with pytest.raises(ValueError, match="edge_block must be one of"):
        gns.GNSConfig(edge_block="triton")
    with pytest.raises(ValueError, match="layer_norm"):
        gns.GNSConfig(edge_block="kernel", layer_norm=False)
    with pytest.raises(ValueError, match="latent_size a power of two"):
        gns.GNSConfig(edge_block="kernel", latent_size=96)
    with pytest.raises(ValueError, match="edge_block_backward must be one of"):
        gns.GNSConfig(edge_block="kernel", edge_block_backward="pallas")
    with pytest.raises(ValueError, match="edge_block_rows"):
        gns.GNSConfig(edge_block="kernel", edge_block_rows=48)
    edges, projected, senders, receivers, weights = _random_block(np.random.default_rng(0), 8, 4, 16, 16, 2)
    with pytest.raises(ValueError, match="senders"):
        edge_kernel.edge_block(edges, projected, senders[:5], receivers, weights)


def test_kernel_on_a_batch_edge_budget_equals_the_gns_without():
    """The kernel on a compacted batch (GNSConfig.batch_edges_per_frame: live edges first, the dead
    blocks after them skipped) gives the XLA GNS's predictions and gradients on the per-frame layout."""
    rng = np.random.default_rng(42)
    obs = stack([padded_observation(*random_cloud(rng, n, 20), capacity=64) for n in (40, 25)])
    xla = gns.make_gns(small_gns())
    params = init_params(xla)
    counts = np.asarray(jax.vmap(lambda o: gns.count_edges(xla.config, o).count)(obs))
    budget = int(counts.sum()) // 2 + 70  # fits, and leaves dead blocks of 64 behind the live edges
    kern = gns.make_gns(_kernel_config(edge_block_backward="kernel", batch_edges_per_frame=budget))
    out = jax.jit(kern.apply_batch)(params, obs)
    assert not np.any(np.asarray(out.overflow))
    ref = np.asarray(jax.jit(xla.apply_batch)(params, obs).value)
    np.testing.assert_allclose(np.asarray(out.value), ref, rtol=1e-4, atol=1e-5)

    def loss(model):
        return lambda p: jnp.sum(model.apply_batch(p, obs).value ** 2)

    g_k, g_ref = (jax.jit(jax.grad(loss(m)))(params) for m in (kern, xla))
    for a, b in zip(jax.tree_util.tree_leaves(g_k), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=2e-4 * max(np.abs(np.asarray(b)).max(), 1e-12))
