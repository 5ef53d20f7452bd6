"""MLP baseline: the paper's layer sizes, padded slots ignored, capacity checked before compiling, overfitting."""

import jax
import numpy as np
import pytest
from model_fixtures import overfit, padded_observation, random_cloud, random_force, small_mlp, stack

from vhr_jax.models import mlp
from vhr_jax.models.common import Target


def test_paper_layer_sizes():
    obs = padded_observation(*random_cloud(np.random.default_rng(0), 20, 9), capacity=32)
    shapes = jax.eval_shape(mlp.make_mlp().init, jax.random.key(0), obs)["mlp"]
    widths = [shapes[f"dense_{i}"]["kernel"].shape for i in range(6)]
    assert widths == [(32 * 9, 1024), (1024, 512), (512, 256), (256, 512), (512, 1024), (1024, 32)]


def test_padded_slots_do_not_matter():
    points, kind = random_cloud(np.random.default_rng(1), 20, 9)
    model = mlp.make_mlp(small_mlp())
    a_obs = padded_observation(points, kind, capacity=40, pad_value=0.0)
    b_obs = padded_observation(points, kind, capacity=40, pad_value=3.0)
    b_obs = b_obs.replace(kind=b_obs.kind.at[35:].set(1))
    params = jax.jit(model.init)(jax.random.key(0), a_obs)
    apply = jax.jit(model.apply)
    a, b = apply(params, a_obs), apply(params, b_obs)
    np.testing.assert_array_equal(np.asarray(a.value), np.asarray(b.value))
    assert np.all(np.asarray(a.value)[30:] == 0)


def test_capacity_mismatch_raises_before_compiling():
    points, kind = random_cloud(np.random.default_rng(2), 20, 9)
    model = mlp.make_mlp(small_mlp())
    params = jax.eval_shape(model.init, jax.random.key(0), padded_observation(points, kind, capacity=32))
    with pytest.raises(ValueError, match="capacity N = 40 .* built for N = 32"):
        jax.eval_shape(model.apply, params, padded_observation(points, kind, capacity=40))


def test_config_validation():
    with pytest.raises(ValueError, match="hidden_widths"):
        mlp.MLPConfig(hidden_widths=())


def test_overfits_a_small_batch():
    """With the contact target (BCE); the GNS and PointNet++ tests overfit forces (MSE)."""
    target = Target.CONTACT
    rng = np.random.default_rng(3)
    clouds = [random_cloud(rng, 24, 16) for _ in range(2)]
    obs = stack([padded_observation(p, k, capacity=44) for p, k in clouds])
    force = np.stack([np.pad(random_force(rng, p, k), (0, 44 - len(k))) for p, k in clouds])
    first, last = overfit(mlp.make_mlp(small_mlp(target)), target, obs, force, steps=200)
    assert last < first / 100, (first, last)
