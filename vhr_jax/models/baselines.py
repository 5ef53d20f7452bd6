"""Non-learned baselines: the VHR paper's constant force and neighbourhood contact, and ours.

- Constant force: every object point gets the median training force over contact points,
  the constant with the lowest training MAE on them.
- Neighbourhood contact: an object point is in contact if its nearest cloth point is closer
  than a threshold, grid-searched for the best training F1.
- Gripper distance (not in the paper): an object point gets the median training force of the
  contact points at a similar distance from the gripper point (quantile bins of that distance).
  Where a gripper presses the cloth on the object (bathing, dish washing) the force falls off
  with this distance, so one number per bin explains much of the label; a learned force model
  should beat it, and the margin is what it learns beyond "near the gripper presses harder".

All three show the shared face (``init`` / ``apply``, params a pytree); their parameters come from
the host-side ``fit_*`` functions rather than from gradient descent.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import safe
from vhr_jax.models import common
from vhr_jax.models.common import Model, Target
from vhr_jax.sense.observation import Observation, PointKind

#: Length that maps a distance margin to one logit unit [m]: the neighbourhood baseline's
#: logit is (threshold - distance) / LOGIT_LENGTH, so sigmoid > 0.5 exactly when closer.
LOGIT_LENGTH = 1e-3

#: Nearest-cloth distance reported when a frame has no cloth point [m]; beyond any scene.
NO_CLOTH_DISTANCE = 10.0

#: Default threshold grid [m]: 0 to the paper's crop distance tau = 6.25 cm in 1 mm steps.
DEFAULT_THRESHOLDS = tuple(float(t) for t in np.round(np.arange(0.0, 0.0625 + 1e-9, 0.001), 4))


@dataclasses.dataclass(frozen=True)
class ConstantForceConfig:
    """The constant-force baseline (predicts a force; no settings)."""

    target: Target = Target.FORCE

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if self.target is not Target.FORCE:
            raise ValueError(f"the constant baseline predicts forces, got target {self.target}")


@dataclasses.dataclass(frozen=True)
class NeighbourhoodConfig:
    """The neighbourhood-contact baseline.

    Attributes:
      initial_threshold: threshold returned by ``init`` before fitting [m].
      thresholds: grid searched by :func:`fit_neighbourhood` [m].
    """

    target: Target = Target.CONTACT
    initial_threshold: float = 0.01
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if self.target is not Target.CONTACT:
            raise ValueError(f"the neighbourhood baseline predicts contact, got target {self.target}")
        common.check_positive("initial_threshold", self.initial_threshold, allow_zero=True)
        if not self.thresholds or min(self.thresholds) < 0:
            raise ValueError(f"thresholds must be a non-empty grid of distances >= 0, got {self.thresholds}")


def make_constant(config: ConstantForceConfig = ConstantForceConfig()) -> Model:
    """The constant-force baseline; params ``{"force": () [N]}``."""

    def init(key: jax.Array, example: Observation) -> common.Params:
        del key
        common.check_single_frame(example, "constant")
        return {"force": jnp.zeros((), jnp.float32)}

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        common.check_single_frame(obs, "constant")
        inputs = common.point_inputs(obs, Target.FORCE)
        value = jnp.broadcast_to(jnp.asarray(params["force"], jnp.float32), inputs.mask.shape)
        return common.make_prediction(value, inputs, obs.overflow)

    return Model(name="constant", config=config, init=init, apply=apply)


def fit_constant_force(target_force, mask) -> common.Params:
    """Host: the median force over the contact points (``mask`` and force > 0).

    Args:
      target_force: (..., N) force labels [N]. mask: (..., N) bool real object points.

    Returns:
      ``{"force": () float32}``; 0 if there is no contact point.
    """
    f = np.asarray(target_force, np.float64)
    contact = np.asarray(mask, bool) & (f > 0)
    median = float(np.median(f[contact])) if contact.any() else 0.0
    return {"force": jnp.asarray(median, jnp.float32)}


#: Distance bins of the gripper-distance baseline (quantiles of the training distances).
GRIPPER_DISTANCE_BINS = 16


@dataclasses.dataclass(frozen=True)
class GripperDistanceConfig:
    """The gripper-distance force baseline.

    Attributes:
      bins: distance bins, each holding about the same number of training contact points.
    """

    target: Target = Target.FORCE
    bins: int = GRIPPER_DISTANCE_BINS

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if self.target is not Target.FORCE:
            raise ValueError(f"the gripper-distance baseline predicts forces, got target {self.target}")
        common.check_positive("bins", self.bins)


def gripper_distance(obs: Observation) -> jax.Array:
    """(N,) distance of every point to the observation's gripper point [m] (one frame).

    ``NO_CLOTH_DISTANCE`` for every point when the frame has no valid gripper point, and for
    padded and non-finite points. Translation and rotation invariant; the gradient is finite.
    """
    common.check_single_frame(obs, "gripper_distance")
    return _gripper_distance(common.point_inputs(obs, Target.FORCE))


def _gripper_distance(inputs: common.PointInputs) -> jax.Array:
    anchor, present = common.gripper_point(inputs.points, inputs.kind, inputs.mask)
    d = safe.safe_norm(inputs.points - anchor, axis=-1)
    return jnp.where(inputs.mask & present, d, NO_CLOTH_DISTANCE)


def make_gripper_distance(config: GripperDistanceConfig = GripperDistanceConfig()) -> Model:
    """The gripper-distance baseline; params ``{"edges": (bins - 1,) [m], "force": (bins,) [N]}``.

    A point of distance d gets ``force[k]`` with k the number of inner edges <= d (bin k holds
    ``edges[k-1] <= d < edges[k]``); a frame without a gripper point gets the last bin's force
    everywhere (its distances are ``NO_CLOTH_DISTANCE``).
    """

    def init(key: jax.Array, example: Observation) -> common.Params:
        del key
        common.check_single_frame(example, "gripper_distance")
        return {"edges": jnp.zeros((config.bins - 1,), jnp.float32), "force": jnp.zeros((config.bins,), jnp.float32)}

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        common.check_single_frame(obs, "gripper_distance")
        inputs = common.point_inputs(obs, Target.FORCE)
        distance = _gripper_distance(inputs)
        k = jnp.searchsorted(jnp.asarray(params["edges"], jnp.float32), distance, side="right")
        value = jnp.asarray(params["force"], jnp.float32)[k]
        return common.make_prediction(value, inputs, obs.overflow)

    return Model(name="gripper_distance", config=config, init=init, apply=apply)


def fit_gripper_distance(distance, target_force, mask, bins: int = GRIPPER_DISTANCE_BINS) -> common.Params:
    """Host: quantile bins of the contact points' gripper distances, each bin's median force.

    Args:
      distance: (..., N) gripper distances [m] (``jax.vmap(gripper_distance)``).
      target_force: (..., N) force labels [N]; contact where > 0.
      mask: (..., N) bool real object points.
      bins: bin count; fewer distinct edges are kept when distances repeat (equal quantiles).

    Returns:
      ``{"edges": (bins - 1,) float32, "force": (bins,) float32}``: the inner edges ascending
      (repeated ones padded with +inf at the end, so their bins are never chosen) and every
      bin's median training force (0 for all bins if there is no contact point).
    """
    f = np.asarray(target_force, np.float64)
    contact = np.asarray(mask, bool) & (f > 0)
    # Bins are assigned in float32, as ``apply`` assigns them, so a distance on an edge falls alike.
    d, f = np.asarray(distance, np.float32)[contact], f[contact]
    edges = np.full(bins - 1, np.inf, np.float32)
    force = np.zeros(bins)
    if d.size:
        inner = np.unique(np.quantile(d.astype(np.float64), np.arange(1, bins) / bins).astype(np.float32))
        edges[: inner.size] = inner
        k = np.searchsorted(edges, d, side="right")
        overall = float(np.median(f))
        force[:] = overall
        for b in range(inner.size + 1):
            if np.any(k == b):
                force[b] = float(np.median(f[k == b]))
    return {"edges": jnp.asarray(edges, jnp.float32), "force": jnp.asarray(force, jnp.float32)}


def nearest_cloth_distance(obs: Observation) -> jax.Array:
    """(N,) distance of every point to the nearest valid cloth point [m] (one frame).

    ``NO_CLOTH_DISTANCE`` when the frame has no cloth point, and for padded points and the
    gripper point (which contact models do not see). The gradient is finite (zero at
    coincident points). Brute force over N^2 pairs.
    """
    common.check_single_frame(obs, "neighbourhood")
    inputs = common.point_inputs(obs, Target.CONTACT)
    cloth = inputs.mask & (inputs.kind == int(PointKind.CLOTH))
    d = inputs.points[:, None, :] - inputs.points[None, :, :]
    d2 = jnp.where(cloth[None, :], jnp.sum(d * d, axis=-1), NO_CLOTH_DISTANCE**2)
    return jnp.where(inputs.mask, safe.safe_sqrt(jnp.min(d2, axis=1)), NO_CLOTH_DISTANCE)


def make_neighbourhood(config: NeighbourhoodConfig = NeighbourhoodConfig()) -> Model:
    """The neighbourhood-contact baseline; params ``{"threshold": () [m]}``; outputs logits."""

    def init(key: jax.Array, example: Observation) -> common.Params:
        del key
        common.check_single_frame(example, "neighbourhood")
        return {"threshold": jnp.asarray(config.initial_threshold, jnp.float32)}

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        distance = nearest_cloth_distance(obs)
        inputs = common.point_inputs(obs, Target.CONTACT)
        logit = (jnp.asarray(params["threshold"], jnp.float32) - distance) / LOGIT_LENGTH
        return common.make_prediction(logit, inputs, obs.overflow)

    return Model(name="neighbourhood", config=config, init=init, apply=apply)


def f1_score(predicted, actual) -> float:
    """Host: F1 of boolean predictions against boolean labels (1.0 when both are empty)."""
    predicted = np.asarray(predicted, bool)
    actual = np.asarray(actual, bool)
    tp = float(np.sum(predicted & actual))
    denom = float(np.sum(predicted) + np.sum(actual))
    return 1.0 if denom == 0 else 2.0 * tp / denom


def fit_neighbourhood(distance, target_force, mask, thresholds=DEFAULT_THRESHOLDS) -> common.Params:
    """Host: the threshold of the grid with the best F1 (the smallest among equals).

    Args:
      distance: (..., N) nearest-cloth distances [m] (``jax.vmap(nearest_cloth_distance)``).
      target_force: (..., N) force labels [N]; contact where > 0.
      mask: (..., N) bool real object points.
      thresholds: candidate thresholds [m].

    Returns:
      ``{"threshold": () float32}``.
    """
    m = np.asarray(mask, bool)
    d = np.asarray(distance, np.float64)[m]
    actual = np.asarray(target_force, np.float64)[m] > 0
    scores = [f1_score(d < t, actual) for t in thresholds]
    return {"threshold": jnp.asarray(thresholds[int(np.argmax(scores))], jnp.float32)}
