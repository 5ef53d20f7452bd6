"""Tests of vhr_jax.sense.noise: reproducible keys, the standard deviations, what stays untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sense import noise
from vhr_jax.sense.observation import PointKind, make_observation

#: Relative tolerance of an empirical standard deviation from ~10^4-10^5 samples.
STD_RTOL = 0.03


def test_position_noise_std_keys_and_untouched_points():
    rng = np.random.default_rng(0)
    n = 6000
    kind = rng.integers(0, 3, n)
    mask = rng.random(n) < 0.9
    obs = make_observation(rng.uniform(0, 1, (n, 3)), kind, mask)
    std = 0.003
    fn = jax.jit(lambda k, o: noise.add_position_noise(k, o, std))
    a = fn(jax.random.PRNGKey(1), obs)
    b = fn(jax.random.PRNGKey(1), obs)
    c = fn(jax.random.PRNGKey(2), obs)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    assert not np.array_equal(np.asarray(a.points), np.asarray(c.points))
    delta = np.asarray(a.points) - np.asarray(obs.points)
    noisy = mask & (kind != PointKind.GRIPPER)
    assert np.std(delta[noisy]) == pytest.approx(std, rel=STD_RTOL)
    assert abs(np.mean(delta[noisy])) < 4 * std / np.sqrt(delta[noisy].size)
    assert (delta[~noisy] == 0).all()  # padding and the gripper point stay exact
    np.testing.assert_array_equal(np.asarray(a.kind), np.asarray(obs.kind))


def test_depth_noise_grows_with_depth_squared():
    model = noise.StereoDepthNoise()
    # The D435i figure the model is built on: about 3.7 mm at 1 m, 4x that at 2 m.
    assert float(model.std(1.0)) == pytest.approx(0.08 / (430 * 0.05), rel=1e-6)
    assert float(model.std(2.0)) == pytest.approx(4 * float(model.std(1.0)), rel=1e-6)
    depth = np.zeros((200, 200), np.float32)
    depth[:100] = 1.0
    depth[100:] = 2.0
    depth[:, :10] = 0.0  # no return stays no return
    depth[0, 20] = np.nan
    noisy = np.asarray(jax.jit(noise.add_depth_noise)(jax.random.PRNGKey(0), jnp.asarray(depth)))
    assert np.isfinite(noisy).all() and (noisy[:, :10] == 0).all() and noisy[0, 20] == 0
    for z in (1.0, 2.0):
        rows = slice(1, 100) if z == 1.0 else slice(100, 200)
        err = noisy[rows, 10:] - z
        assert np.std(err) == pytest.approx(float(model.std(z)), rel=STD_RTOL)


def test_depth_dropout_and_validation():
    model = noise.StereoDepthNoise(dropout=0.25)
    depth = jnp.ones((100, 100))
    noisy = np.asarray(jax.jit(lambda k, d: noise.add_depth_noise(k, d, model))(jax.random.PRNGKey(3), depth))
    assert (noisy == 0).mean() == pytest.approx(0.25, abs=0.02)
    with pytest.raises(ValueError, match="millimetres"):
        noise.StereoDepthNoise(baseline_m=50.0)
    with pytest.raises(ValueError, match="dropout"):
        noise.StereoDepthNoise(dropout=1.0)
