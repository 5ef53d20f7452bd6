"""Training losses of the VHR paper and its combined force prediction (Sec. IV-C).

Force models: mean squared error over the contact points (object points with a positive
force label), or optionally its Huber form (squared below a threshold, linear beyond) for
heavy-tailed labels. Contact models: binary cross-entropy over the real object points. The final
estimate keeps the force where the contact probability exceeds beta (chosen on validation
data for the best F1) and is 0 elsewhere. Every function takes any leading shape (frames,
batches) and averages over all selected points of all frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from vhr_jax import safe
from vhr_jax.models.common import Prediction, Target


def contact_labels(target_force: jax.Array, mask: jax.Array) -> jax.Array:
    """(..., N) bool contact targets: real object points with a positive force label."""
    return jnp.asarray(mask, bool) & (target_force > 0)


def force_loss(force: jax.Array, target_force: jax.Array, mask: jax.Array, huber_n: float | None = None) -> jax.Array:
    """Mean squared force error over the contact points [N^2]; 0 if there is none.

    Args:
      force: (..., N) predicted force [N]. target_force: (..., N) labels [N].
      mask: (..., N) bool real object points.
      huber_n: None (the paper's squared error), or a threshold d [N]: errors e with |e| <= d
        count e^2, larger ones 2 d |e| - d^2 (the same value and slope at d, then linear).
    """
    return _mean_of(loss_terms(force, target_force, mask, Target.FORCE, huber_n))


def _mean_of(terms: tuple[jax.Array, jax.Array]) -> jax.Array:
    total, count = terms
    return safe.safe_div(jnp.sum(total), jnp.sum(count))


def loss_terms(value: jax.Array, target_force: jax.Array, mask: jax.Array, target: Target,
               huber_n: float | None = None) -> tuple[jax.Array, jax.Array]:
    """(sum, count) over the last axis of the loss of `target`: the loss is sum(sum) / sum(count).

    The force loss sums squared errors over contact points, the contact loss cross-entropies over
    real object points; split this way, a batch can be scored in parts (one per device) and
    combined exactly as ``force_loss`` / ``contact_loss`` score it whole. `huber_n`: see
    ``force_loss`` (force targets only).
    """
    mask = jnp.asarray(mask, bool)
    if Target(target) is Target.FORCE:
        counted = contact_labels(target_force, mask)
        error = value - target_force
        if huber_n is None:
            terms = error**2
        else:
            terms = 2.0 * optax.huber_loss(error, delta=huber_n)  # e^2 below d, 2 d |e| - d^2 above
    else:
        counted = mask
        terms = optax.sigmoid_binary_cross_entropy(value, contact_labels(target_force, mask).astype(value.dtype))
    return jnp.sum(jnp.where(counted, terms, 0.0), -1), jnp.sum(counted, -1, dtype=value.dtype)


def contact_loss(logit: jax.Array, target_force: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean binary cross-entropy of contact logits over the real object points [-].

    Args:
      logit: (..., N) contact logits. target_force: (..., N) force labels [N] (contact > 0).
      mask: (..., N) bool real object points.
    """
    return _mean_of(loss_terms(logit, target_force, mask, Target.CONTACT))


def prediction_loss(prediction: Prediction, target_force: jax.Array, target: Target) -> jax.Array:
    """The training loss of a model's ``Prediction`` for its ``target`` (masked by ``valid``)."""
    if Target(target) is Target.FORCE:
        return force_loss(prediction.value, target_force, prediction.valid)
    return contact_loss(prediction.value, target_force, prediction.valid)


def combined_force(force: jax.Array, contact_logit: jax.Array, beta) -> jax.Array:
    """(..., N) final force [N]: ``force`` where sigmoid(contact_logit) > beta, else 0."""
    return jnp.where(jax.nn.sigmoid(contact_logit) > beta, force, 0.0)
