"""Losses against NumPy: masked MSE on contact points, BCE on object points, the combined force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.models import losses
from vhr_jax.models.common import Prediction, Target


@pytest.fixture
def batch():
    rng = np.random.default_rng(0)
    target = np.where(rng.uniform(size=(3, 10)) < 0.5, rng.uniform(0.1, 2, size=(3, 10)), 0.0).astype(np.float32)
    pred = rng.normal(size=(3, 10)).astype(np.float32)
    mask = rng.uniform(size=(3, 10)) < 0.8
    return pred, target, mask


def test_force_loss_is_mse_over_contact_points(batch):
    pred, target, mask = batch
    contact = mask & (target > 0)
    want = np.mean((pred[contact] - target[contact]) ** 2)
    assert float(losses.force_loss(pred, target, mask)) == pytest.approx(want, rel=1e-6)


def test_huber_force_loss_is_squared_below_the_threshold_and_linear_beyond(batch):
    pred, target, mask = batch
    contact = mask & (target > 0)
    e = np.abs(pred[contact].astype(np.float64) - target[contact])
    d = 0.5
    assert (e < d).any() and (e > d).any()  # both branches are scored
    want = np.mean(np.where(e <= d, e**2, 2 * d * e - d**2))
    assert float(losses.force_loss(pred, target, mask, huber_n=d)) == pytest.approx(want, rel=1e-6)
    # A threshold above every error is the squared error; the gradient of an outlier is bounded.
    assert float(losses.force_loss(pred, target, mask, huber_n=100.0)) == pytest.approx(
        float(losses.force_loss(pred, target, mask)), rel=1e-6)
    far = pred.copy()
    far[contact.nonzero()[0][0], contact.nonzero()[1][0]] = 1e4
    grad = jax.grad(lambda p: losses.force_loss(p, target, mask, huber_n=d))(jnp.asarray(far))
    assert float(jnp.abs(grad).max()) == pytest.approx(2 * d / contact.sum(), rel=1e-5)
    terms = losses.loss_terms(jnp.asarray(pred), target, mask, Target.FORCE, d)
    assert float(terms[0].sum() / terms[1].sum()) == pytest.approx(want, rel=1e-6)


def test_contact_loss_is_bce_over_object_points(batch):
    logit, target, mask = batch
    y = (target > 0).astype(np.float64)
    p = 1 / (1 + np.exp(-logit.astype(np.float64)))
    bce = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    assert float(losses.contact_loss(logit, target, mask)) == pytest.approx(bce[mask].mean(), rel=1e-5)


def test_empty_masks_give_zero_loss_and_finite_gradients(batch):
    pred, target, _ = batch
    none = np.zeros(pred.shape, bool)
    for fn in (losses.force_loss, losses.contact_loss):
        value, grad = jax.value_and_grad(fn)(jnp.asarray(pred), target, none)
        assert float(value) == 0.0 and np.all(np.asarray(grad) == 0)
    no_contact = losses.force_loss(pred, np.zeros_like(target), np.ones(pred.shape, bool))
    assert float(no_contact) == 0.0


def test_combined_force_and_prediction_loss(batch):
    force, target, mask = batch
    logit = np.array([[-3.0, 0.0, 3.0] + [0.0] * 7] * 3, np.float32)
    combined = np.asarray(losses.combined_force(force, logit, 0.4))
    np.testing.assert_array_equal(combined[:, :3], np.stack([np.zeros(3), force[:, 1], force[:, 2]], 1))
    pred = Prediction(value=jnp.asarray(force), valid=jnp.asarray(mask), overflow=jnp.zeros((), bool))
    assert float(losses.prediction_loss(pred, target, Target.FORCE)) == pytest.approx(float(losses.force_loss(force, target, mask)))
    assert float(losses.prediction_loss(pred, target, Target.CONTACT)) == pytest.approx(float(losses.contact_loss(force, target, mask)))
    np.testing.assert_array_equal(np.asarray(losses.contact_labels(target, mask)), mask & (target > 0))


@pytest.mark.parametrize("target", [Target.FORCE, Target.CONTACT])
def test_loss_terms_of_parts_combine_to_the_whole_batch_loss(batch, target):
    """Per-frame (sum, count), split in any parts (one per device), give the batch loss exactly."""
    value, force, mask = batch
    whole = losses.force_loss if target is Target.FORCE else losses.contact_loss
    total, count = losses.loss_terms(jnp.asarray(value), jnp.asarray(force), jnp.asarray(mask), target)
    assert total.shape == count.shape == (3,)
    for parts in ([0, 1, 2, 3], [0, 2, 3], [0, 3]):
        sums = [float(jnp.sum(total[a:b])) for a, b in zip(parts[:-1], parts[1:])]
        counts = [float(jnp.sum(count[a:b])) for a, b in zip(parts[:-1], parts[1:])]
        assert sum(sums) / sum(counts) == pytest.approx(float(whole(value, force, mask)), rel=1e-6)
    # A frame with nothing counted adds nothing.
    empty = np.zeros_like(mask)
    t0, c0 = losses.loss_terms(jnp.asarray(value), jnp.asarray(force), jnp.asarray(empty), target)
    assert np.all(np.asarray(t0) == 0) and np.all(np.asarray(c0) == 0)
