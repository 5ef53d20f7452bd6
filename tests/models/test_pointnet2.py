"""PointNet++: FPS, ball query and interpolation against NumPy / scipy references, the model's invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from model_fixtures import init_params, overfit, padded_observation, random_cloud, random_force, small_pointnet2, stack
from scipy.spatial import cKDTree

from vhr_jax.models import count_params, fps_kernel, pointnet2
from vhr_jax.models.common import Target

#: The PyTorch peer's count for pointnet2_sem_seg_msg with 6 input features, no BatchNorm.
PAPER_POINTNET2_PARAMS = 1_869_737


def reference_fps(points, mask, k, start=None):
    """Textbook FPS in float64 on the valid points (start: farthest from their mean unless given)."""
    x = np.asarray(points, np.float64)
    valid = np.flatnonzero(mask)
    picks = []
    if len(valid):
        if start is None:
            mean = x[valid].mean(0)
            start = valid[np.argmax(((x[valid] - mean) ** 2).sum(1))]
        min_d = np.full(len(x), np.inf)
        min_d[~mask] = -np.inf
        current = start
        for _ in range(min(k, len(valid))):
            picks.append(int(current))
            min_d = np.minimum(min_d, ((x - x[current]) ** 2).sum(1))
            min_d[picks] = -np.inf
            current = int(np.argmax(min_d))
    return picks


fps = jax.jit(pointnet2.farthest_point_sampling, static_argnames=("count", "unroll", "method"))

#: The loop of XLA ops and the Pallas kernel (interpret mode here) must give the same picks.
METHODS = pytest.mark.parametrize("method", ["loop", "kernel"])


#: All FPS clouds are padded to this capacity (one compile per variant).
FPS_CAPACITY = 300


@METHODS
@pytest.mark.parametrize("seed,n", [(0, 200), (1, 57), (2, 300)])
def test_fps_equals_reference(seed, n, method):
    """k = 64 picks from clouds of 300 slots with n real points, 10 % of them masked."""
    rng = np.random.default_rng(seed)
    k = 64
    points = rng.uniform(-0.3, 0.3, size=(FPS_CAPACITY, 3)).astype(np.float32)
    mask = (rng.uniform(size=FPS_CAPACITY) < 0.9) & (np.arange(FPS_CAPACITY) < n)
    idx, valid = fps(points, mask, count=k, method=method)
    ref = reference_fps(points, mask, k)
    assert np.asarray(idx)[: len(ref)].tolist() == ref and int(valid.sum()) == len(ref)
    idx0, _ = fps(points, mask, count=k, start=int(np.flatnonzero(mask)[0]), method=method)
    assert np.asarray(idx0)[: len(ref)].tolist() == reference_fps(points, mask, k, start=int(np.flatnonzero(mask)[0]))
    idx4, _ = fps(points, mask, count=k, unroll=4)
    np.testing.assert_array_equal(np.asarray(idx4), np.asarray(idx))


@METHODS
@pytest.mark.parametrize("n_valid", [0, 1, 15, 16])
def test_fps_fewer_points_than_picks(n_valid, method):
    """n < k: the n valid points first, then repeats of the first pick marked invalid."""
    rng = np.random.default_rng(3)
    points = rng.uniform(size=(40, 3)).astype(np.float32)
    mask = np.zeros(40, bool)
    mask[rng.permutation(40)[:n_valid]] = True
    idx, valid = fps(points, mask, count=16, method=method)
    idx, valid = np.asarray(idx), np.asarray(valid)
    m = min(n_valid, 16)
    assert valid.tolist() == [True] * m + [False] * (16 - m)
    assert set(idx[:m].tolist()) <= set(np.flatnonzero(mask).tolist()) and len(set(idx[:m].tolist())) == m
    assert np.all(idx[m:] == idx[0]) and np.all((idx >= 0) & (idx < 40))


@METHODS
def test_fps_identical_points_are_each_picked_once(method):
    points = np.zeros((10, 3), np.float32)
    idx, valid = fps(points, np.ones(10, bool), count=12, method=method)
    assert sorted(np.asarray(idx)[:10].tolist()) == list(range(10)) and int(valid.sum()) == 10


def test_fps_is_nested():
    """FPS of an FPS prefix, started at its first point, is that prefix (coarser levels use it)."""
    rng = np.random.default_rng(4)
    points = rng.uniform(size=(300, 3)).astype(np.float32)
    order, _ = fps(points, np.ones(300, bool), count=100)
    sub = points[np.asarray(order)]
    again, _ = fps(sub, np.ones(100, bool), count=30, start=0)
    assert np.asarray(again).tolist() == list(range(30))


def test_fps_kernel_vmaps_and_lowers_to_one_triton_program_per_cloud(monkeypatch):
    """Under vmap the kernel's picks equal the loop's per cloud, and for a GPU (lowered for CUDA
    here, no GPU needed) the clouds are the grid of one Triton call."""
    rng = np.random.default_rng(8)
    points = rng.uniform(size=(3, 150, 3)).astype(np.float32)
    mask = rng.uniform(size=(3, 150)) < 0.8
    run = lambda method: jax.jit(jax.vmap(lambda p, m: pointnet2.farthest_point_sampling(p, m, 48, method=method)))
    np.testing.assert_array_equal(np.asarray(run("kernel")(points, mask)[0]), np.asarray(run("loop")(points, mask)[0]))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    text = run("kernel").trace(points, mask).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1 and "grid_x = 3 : i32" in text
    with pytest.raises(ValueError, match="fps_method"):
        pointnet2.PointNet2Config(fps_method="random")


@pytest.mark.parametrize("reduction", fps_kernel.REDUCTIONS)
def test_fps_kernel_reductions_equal_reference_and_lower_for_cuda(reduction, monkeypatch):
    """Both per-pick reductions (one argmax pass, or max then lowest index) give the reference's
    picks, ties included (a grid of equidistant points), and each lowers to one Triton program."""
    rng = np.random.default_rng(9)
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    for points, mask in ((rng.uniform(size=(120, 3)).astype(np.float32), rng.uniform(size=120) < 0.85),
                         (grid, np.ones(len(grid), bool))):
        first = int(np.flatnonzero(mask)[0])
        sample = jax.jit(lambda p, m: fps_kernel.sample(p.T, m, jnp.int32(first), 40, reduction=reduction))
        assert np.asarray(sample(points, mask)).tolist() == reference_fps(points, mask, 40, start=first)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # a fresh jit: traced for the GPU
    lowered = jax.jit(lambda p, m: fps_kernel.sample(p.T, m, jnp.int32(0), 40, reduction=reduction))
    assert lowered.trace(points, mask).lower(lowering_platforms=("cuda",)).as_text().count("xla.gpu.triton") == 1
    with pytest.raises(ValueError, match="reduction"):
        fps_kernel.sample(jnp.zeros((3, 4)), jnp.ones(4, bool), jnp.int32(0), 2, reduction="sort")


@pytest.mark.parametrize("seed,n,radius", [(5, 300, 0.08), (6, 80, 0.3), (7, 10, 1.0)])
def test_ball_query_equals_ckdtree(seed, n, radius):
    """K = 16 nearest within the radius; clouds of 300 slots with n real points (n < K too)."""
    rng = np.random.default_rng(seed)
    k = 16
    points = rng.uniform(0, 0.4, size=(300, 3)).astype(np.float32)
    mask = (rng.uniform(size=300) < 0.8) & (np.arange(300) < n)
    centres = rng.uniform(0, 0.4, size=(20, 3)).astype(np.float32)
    idx, valid = jax.jit(pointnet2.ball_query, static_argnames="count")(points, mask, centres, radius, count=k)
    idx, valid = np.asarray(idx), np.asarray(valid)
    real = np.flatnonzero(mask)
    dist, ref = cKDTree(points[real].astype(np.float64)).query(centres.astype(np.float64), k=k, distance_upper_bound=radius)
    dist, ref = dist.reshape(20, -1), ref.reshape(20, -1)
    if dist.shape[1] < k:  # scipy returns at most as many columns as points
        dist = np.pad(dist, ((0, 0), (0, k - dist.shape[1])), constant_values=np.inf)
        ref = np.pad(ref, ((0, 0), (0, k - ref.shape[1])), constant_values=len(real))
    found = np.isfinite(dist)
    ref_idx = np.where(found, real[np.minimum(ref, len(real) - 1)], 300)
    np.testing.assert_array_equal(valid, found)
    np.testing.assert_array_equal(idx, ref_idx)


def test_interpolation_equals_reference():
    rng = np.random.default_rng(8)
    src = rng.uniform(size=(12, 3)).astype(np.float32)
    dst = rng.uniform(size=(30, 3)).astype(np.float32)
    feat = rng.normal(size=(12, 5)).astype(np.float32)
    mask = np.ones(12, bool)
    mask[[2, 7]] = False
    got = np.asarray(jax.jit(pointnet2.interpolate)(dst, src, mask, feat))
    real = np.flatnonzero(mask)
    d2 = ((dst[:, None, :].astype(np.float64) - src[None, real]) ** 2).sum(-1)
    nearest = np.argsort(d2, axis=1)[:, :3]
    w = 1.0 / (np.take_along_axis(d2, nearest, 1) + pointnet2.INTERPOLATION_EPS)
    w /= w.sum(1, keepdims=True)
    want = (w[..., None] * feat[real][nearest]).sum(1)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # Fewer valid sources than 3, and none at all.
    one = np.asarray(pointnet2.interpolate(dst, src, np.eye(1, 12, 4, dtype=bool)[0], feat))
    np.testing.assert_allclose(one, np.broadcast_to(feat[4], one.shape), rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(pointnet2.interpolate(dst, src, np.zeros(12, bool), feat)), 0.0)


def test_grouped_pointnet_equals_concatenated_reference():
    """The first layer applied before grouping computes relu([f_j, x_j - c] W + b)."""
    rng = np.random.default_rng(9)
    xyz = rng.uniform(size=(20, 3)).astype(np.float32)
    f = rng.normal(size=(20, 4)).astype(np.float32)
    centres = xyz[:5]
    idx = rng.integers(0, 20, size=(5, 6)).astype(np.int32)
    valid = rng.uniform(size=(5, 6)) < 0.7
    net = pointnet2.GroupedPointNet(widths=(8, 16))
    params = net.init(jax.random.key(0), xyz, f, centres, idx, valid)["params"]
    got = np.asarray(net.apply({"params": params}, xyz, f, centres, idx, valid))
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    g = np.concatenate([f[idx], xyz[idx] - centres[:, None]], -1).astype(np.float64)
    h = np.maximum(g @ p["first_kernel"] + p["first_bias"], 0)
    h = np.maximum(h @ p["mlp"]["dense_0"]["kernel"] + p["mlp"]["dense_0"]["bias"], 0)
    want = np.where(valid[..., None], h, -np.inf).max(1)
    want = np.where(np.isfinite(want), want, 0.0)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_default_parameter_count():
    obs = padded_observation(*random_cloud(np.random.default_rng(10), 20, 10))
    shapes = jax.eval_shape(pointnet2.make_pointnet2().init, jax.random.key(0), obs)
    assert count_params(shapes) == PAPER_POINTNET2_PARAMS


def test_config_validation():
    with pytest.raises(ValueError, match="must not increase"):
        pointnet2.PointNet2Config(levels=tuple(reversed(pointnet2.MSG_LEVELS)))
    with pytest.raises(ValueError, match="one propagation MLP per level"):
        pointnet2.PointNet2Config(propagation_widths=((8,),))
    with pytest.raises(ValueError, match="one sample count and one MLP per radius"):
        pointnet2.SetAbstractionLevel(8, (0.1, 0.2), (4,), ((8,), (8,)))
    assert pointnet2.PointNet2Config().level_sizes(194) == (194, 194, 64, 16)


@pytest.fixture(scope="module")
def model_and_params():
    model = pointnet2.make_pointnet2(small_pointnet2())
    points, kind = random_cloud(np.random.default_rng(11), 40, 20)
    params = init_params(model)
    return model, params, jax.jit(model.apply), (points, kind)


def test_permutation_equivariance(model_and_params):
    model, params, apply, (points, kind) = model_and_params
    perm = np.random.default_rng(12).permutation(len(points))
    a = apply(params, padded_observation(points, kind))
    b = apply(params, padded_observation(points[perm], kind[perm]))
    assert np.any(np.asarray(a.value) != 0)
    np.testing.assert_allclose(np.asarray(b.value), np.asarray(a.value)[perm], rtol=1e-4, atol=1e-5)


def test_translation_invariance(model_and_params):
    model, params, apply, (points, kind) = model_and_params
    a = apply(params, padded_observation(points, kind))
    b = apply(params, padded_observation(points + np.array([0.7, -1.3, 0.4], np.float32), kind))
    np.testing.assert_allclose(np.asarray(b.value), np.asarray(a.value), rtol=1e-3, atol=1e-4)


def test_padding_invariance(model_and_params):
    """Masked points with garbage, inserted among the real ones, change no valid output."""
    model, params, apply, (points, kind) = model_and_params
    n = len(points)
    a = apply(params, padded_observation(points, kind))
    padded = padded_observation(points, kind, capacity=n + 13, pad_value=0.05)
    order = np.random.default_rng(13).permutation(n + 13)
    shuffled = jax.tree_util.tree_map(lambda x: x[order] if x.ndim and x.shape[0] == n + 13 else x, padded)
    b = jax.jit(model.apply)(params, shuffled)
    inverse = np.argsort(order)
    np.testing.assert_allclose(np.asarray(b.value)[inverse][:n], np.asarray(a.value), rtol=1e-4, atol=1e-5)


def test_overfits_a_small_batch():
    rng = np.random.default_rng(14)
    clouds = [random_cloud(rng, 26, 16) for _ in range(2)]
    obs = stack([padded_observation(p, k, capacity=44) for p, k in clouds])
    force = np.stack([np.pad(random_force(rng, p, k), (0, 44 - len(k))) for p, k in clouds])
    model = pointnet2.make_pointnet2(small_pointnet2(Target.FORCE))
    first, last = overfit(model, Target.FORCE, obs, force, steps=300)
    assert last < first / 100, (first, last)


def test_fps_kernel_inside_the_training_loss_equals_the_loop(tmp_path):
    """The training loss scores frames inside ``jax.shard_map``, whose varying-axes check refused
    both FPS methods (the kernel run failed on the GPU, the loop on every backend). Loss and gradients with
    the kernel FPS equal those with the loop FPS, on one device and on the 8 of the CPU test mesh
    when there are (XLA_FLAGS=--xla_force_host_platform_device_count=8)."""
    import dataclasses

    from vhr_jax import cli
    from vhr_jax import config as config_lib
    from vhr_jax import train as train_lib
    from vhr_jax.data import frames as frames_lib

    base = cli.apply_overrides(config_lib.preset("smoke", "bathing"), [
        "model.family=pointnet2", "data.envs=8", "data.buffer_frames=64", "data.min_buffer_frames=8", "train.batch_size=8",
        f"data.eval_dir={tmp_path}"])
    trainers = {}
    for method in ("loop", "kernel"):
        model = dataclasses.replace(base.model, pointnet2=small_pointnet2(fps_method=method))
        trainers[method] = train_lib.Trainer(dataclasses.replace(base, model=model),
                                             devices=8 if len(jax.devices()) >= 8 else 1)
    capacity = trainers["loop"].stream.capacity
    rng = np.random.default_rng(7)
    observations, forces = [], []
    for _ in range(8):
        pts, kind = random_cloud(rng, n_cloth=40, n_object=30)
        observations.append(padded_observation(pts, kind, capacity))
        forces.append(np.pad(random_force(rng, pts, kind), (0, capacity - len(pts))))
    count = len(observations)
    frames = frames_lib.Frames(obs=stack(observations), force=jnp.asarray(np.stack(forces), jnp.float32),
                               valid=jnp.ones(count, bool), trajectory=jnp.arange(count, dtype=jnp.int32),
                               frame=jnp.zeros(count, jnp.int32), task=jnp.zeros(count, jnp.int32))
    params = trainers["loop"].model.init(jax.random.PRNGKey(0), trainers["loop"].example)
    key = jax.random.PRNGKey(1)
    out = {m: jax.jit(jax.value_and_grad(t.loss, has_aux=True))(params, frames, key) for m, t in trainers.items()}
    ((loss_loop, left_loop), grad_loop), ((loss_kernel, left_kernel), grad_kernel) = out["loop"], out["kernel"]
    assert int(left_loop) == int(left_kernel) == 0  # no frame left out of the loss
    assert np.isfinite(float(loss_loop)) and float(loss_loop) > 0
    np.testing.assert_allclose(float(loss_kernel), float(loss_loop), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(grad_kernel), jax.tree.leaves(grad_loop)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
