"""What every model shares: the target, the per-point inputs, the ``Prediction`` and the ``Model`` face.

Shape glossary (models): N points (the observation's static capacity), F input features per
point, E edges (static edge capacity), S centroids of a set-abstraction level, K neighbours
per centroid, B frames of a batch (``jax.vmap`` adds it; the models themselves take one frame).

Inputs follow the VHR paper (Sec. IV-B): force models see object, cloth and gripper points
with the features [gripper velocity (3) [m/s], one-hot kind (3)]; contact models drop the
gripper point and see only the object indicator (1). Positions never enter as features except
through their differences (GNS) or after centring (PointNet++, MLP). Beyond the paper, force
models can also see each point's offset from the gripper point (``gripper_offset``, 3 more
features, off by default): a difference too, so translation invariance holds.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from vhr_jax import safe
from vhr_jax.sense.observation import KIND_COUNT, Observation, PointKind

#: Parameters of any model: a plain pytree (nested dicts of arrays).
Params = Any


class Target(enum.Enum):
    """What a model predicts per object point."""

    #: Contact normal force magnitude [N] (regression, masked MSE on contact points).
    FORCE = "force"
    #: Contact logit [-] (binary cross-entropy; sigmoid gives the contact probability).
    CONTACT = "contact"


#: Length the gripper-offset feature is divided by [m] (``point_inputs(gripper_offset=True)``): a
#: washcloth's reach, so the feature is of order 1 where the forces are.
GRIPPER_OFFSET_SCALE_M = 0.1


def feature_size(target: Target, gripper_offset: bool = False) -> int:
    """F, the number of per-point input features for ``target``."""
    if Target(target) is not Target.FORCE:
        return 1
    return 3 + KIND_COUNT + (3 if gripper_offset else 0)


@struct.dataclass
class Prediction:
    """A model's per-point output for one frame (a leading B under ``vmap``).

    Attributes:
      value: (N,) float32 force [N] (``Target.FORCE``) or contact logit [-]
        (``Target.CONTACT``) per point; exactly 0 where ``valid`` is False.
      valid: (N,) bool, the real object points, i.e. where ``value`` means something.
      overflow: () bool, the observation overflowed its capacity or the model dropped
        something to fit a capacity (e.g. radius-graph edges beyond ``edge_capacity``).
        The output is then incomplete: exclude the frame, or grow the capacity.
    """

    value: jax.Array
    valid: jax.Array
    overflow: jax.Array


@struct.dataclass
class PointInputs:
    """An observation as the models read it (one frame).

    Attributes:
      points: (N, 3) float32 positions [m], 0 where ``mask`` is False.
      mask: (N,) bool, points the model may look at: real and finite, and for contact models
        not the gripper.
      kind: (N,) int32 ``PointKind``.
      features: (N, F) float32 per-point features, 0 where ``mask`` is False.
      output_mask: (N,) bool, real object points (where a prediction is made).
    """

    points: jax.Array
    mask: jax.Array
    kind: jax.Array
    features: jax.Array
    output_mask: jax.Array


def check_single_frame(obs: Observation, model_name: str) -> None:
    """Trace-time check that ``obs`` is one frame, with a hint for batches (RELIABILITY row 18)."""
    if obs.points.ndim != 2 or obs.points.shape[-1] != 3:
        raise ValueError(
            f"{model_name}.apply takes one observation with points (N, 3), got points "
            f"{tuple(obs.points.shape)}; for a batch use "
            "jax.vmap(model.apply, in_axes=(None, 0))(params, observations)"
        )
    if obs.mask.shape != obs.points.shape[:1] or obs.kind.shape != obs.points.shape[:1]:
        raise ValueError(
            f"{model_name}: observation fields disagree: points {tuple(obs.points.shape)}, "
            f"kind {tuple(obs.kind.shape)}, mask {tuple(obs.mask.shape)}"
        )
    if obs.gripper_velocity.shape != (3,):
        raise ValueError(
            f"{model_name}: gripper_velocity must be (3,), got {tuple(obs.gripper_velocity.shape)}"
        )


def check_batch(obs: Observation, model_name: str) -> None:
    """Trace-time check that ``obs`` is a batch of frames (points (B, N, 3))."""
    if obs.points.ndim != 3 or obs.points.shape[-1] != 3:
        raise ValueError(
            f"{model_name}.apply_batch takes observations with points (B, N, 3), got "
            f"{tuple(obs.points.shape)}; for one frame use model.apply"
        )


def gripper_point(points: jax.Array, kind: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(3,) the mean of the valid gripper points of a frame (0 if none), and () whether there is one."""
    gripper = mask & (kind == int(PointKind.GRIPPER))
    anchor = jnp.sum(jnp.where(gripper[:, None], points, 0.0), axis=0) / jnp.maximum(jnp.sum(gripper), 1)
    return anchor, jnp.any(gripper)


def point_inputs(obs: Observation, target: Target, gripper_offset: bool = False) -> PointInputs:
    """Masks and per-point features of one frame for a model predicting ``target``.

    Float64 inputs are cast to float32 (so that x64 mode neither recompiles nor changes the
    parameter dtype). Non-finite points are treated as padding, so a NaN never reaches another
    point's output.

    Args:
      obs: one ``Observation`` (points (N, 3) [m]).
      target: ``Target.FORCE`` (features [gripper velocity, one-hot kind]) or
        ``Target.CONTACT`` (gripper dropped, feature [is object]).
      gripper_offset: force models only (not in the paper): three more features, each point's
        offset from the gripper point over ``GRIPPER_OFFSET_SCALE_M`` (0 for every point of a
        frame without a valid gripper point). Translation invariant, so the GNS stays free of
        absolute positions; it tells every point, not only those near it, where the gripper is.

    Returns:
      the ``PointInputs``.
    """
    target = Target(target)
    points = jnp.asarray(obs.points, jnp.float32)
    kind = jnp.asarray(obs.kind, jnp.int32)
    mask = jnp.asarray(obs.mask, bool) & jnp.all(jnp.isfinite(points), axis=-1)
    if target is Target.CONTACT:
        mask = mask & (kind != int(PointKind.GRIPPER))
    points = jnp.where(mask[:, None], points, 0.0)
    if target is Target.FORCE:
        velocity = jnp.asarray(obs.gripper_velocity, jnp.float32)
        velocity = jnp.where(jnp.isfinite(velocity), velocity, 0.0)
        features = jnp.concatenate(
            [
                jnp.broadcast_to(velocity, points.shape),
                jax.nn.one_hot(kind, KIND_COUNT, dtype=jnp.float32),
            ],
            axis=-1,
        )
        if gripper_offset:
            anchor, present = gripper_point(points, kind, mask)
            offset = jnp.where(present, (points - anchor) / GRIPPER_OFFSET_SCALE_M, 0.0)
            features = jnp.concatenate([features, offset], axis=-1)
    else:
        features = (kind == int(PointKind.OBJECT)).astype(jnp.float32)[:, None]
    features = jnp.where(mask[:, None], features, 0.0)
    output_mask = mask & (kind == int(PointKind.OBJECT))
    return PointInputs(points=points, mask=mask, kind=kind, features=features, output_mask=output_mask)


def centre(points: jax.Array, mask: jax.Array) -> jax.Array:
    """Positions minus the mean of the masked ones (translation invariance, Qi et al. 2017).

    Args:
      points: (N, 3) [m]. mask: (N,) bool.

    Returns:
      (N, 3) centred positions [m], 0 where ``mask`` is False (all 0 if no point is valid).
    """
    count = jnp.sum(mask, dtype=points.dtype)
    mean = safe.safe_div(jnp.sum(jnp.where(mask[:, None], points, 0.0), axis=0), count)
    return jnp.where(mask[:, None], points - mean, 0.0)


def make_prediction(value: jax.Array, inputs: PointInputs, overflow: jax.Array) -> Prediction:
    """Wraps a raw (N,) output: zero outside the object points, overflow flag attached."""
    value = jnp.where(inputs.output_mask, value.astype(jnp.float32), 0.0)
    return Prediction(value=value, valid=inputs.output_mask, overflow=jnp.asarray(overflow, bool))


#: ``nn.LayerNorm``'s default epsilon, which :class:`LayerNorm` keeps.
LAYER_NORM_EPSILON = 1e-6


def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, epsilon: float = LAYER_NORM_EPSILON) -> jax.Array:
    """LayerNorm over the last axis, as ``nn.LayerNorm`` computes it (statistics and normalisation in
    float32, the fast variance E[x^2] - E[x]^2, clipped at 0), returned in `x`'s dtype.

    Its backward pass keeps only `x` and two float32 numbers per row and recomputes the normalised
    rows from them. Plain autodiff of ``nn.LayerNorm`` keeps three float32 copies of the input's size
    (its square, the centred input and the normalised one): in a bfloat16 GNS those are 6x the bytes
    of the edge latents they normalise, written in the forward pass and read again in the backward.
    """
    return _layer_norm(epsilon, x, scale, bias)


def _wide(x: jax.Array) -> jax.Array:
    """`x` in at least float32 (the LayerNorm's computation dtype)."""
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def _layer_norm_stats(x: jax.Array, epsilon: float) -> tuple[jax.Array, jax.Array]:
    x = _wide(x)
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, axis=-1, keepdims=True) - mean * mean, 0.0)
    return mean, jax.lax.rsqrt(var + epsilon)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _layer_norm(epsilon, x, scale, bias):
    return _layer_norm_fwd(epsilon, x, scale, bias)[0]


def _layer_norm_fwd(epsilon, x, scale, bias):
    mean, rstd = _layer_norm_stats(x, epsilon)
    y = ((_wide(x) - mean) * (rstd * scale) + bias).astype(x.dtype)  # nn.LayerNorm's order
    return y, (x, mean, rstd, scale)


def _layer_norm_bwd(epsilon, res, g):
    del epsilon
    x, mean, rstd, scale = res
    normed = (_wide(x) - mean) * rstd
    g = g.astype(normed.dtype)
    rows = tuple(range(g.ndim - 1))
    d_scale, d_bias = jnp.sum(g * normed, axis=rows), jnp.sum(g, axis=rows)
    g_normed = g * scale
    d_x = rstd * (g_normed - jnp.mean(g_normed, axis=-1, keepdims=True)
                  - normed * jnp.mean(g_normed * normed, axis=-1, keepdims=True))
    return d_x.astype(x.dtype), d_scale.astype(scale.dtype), d_bias.astype(scale.dtype)


_layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


class LayerNorm(nn.Module):
    """``nn.LayerNorm`` (same parameters ``scale`` and ``bias``, same values up to float32 rounding)
    through :func:`layer_norm`, whose backward pass keeps far fewer bytes; returns `x`'s dtype."""

    epsilon: float = LAYER_NORM_EPSILON

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """`x` (..., F) -> (..., F) in `x`'s dtype."""
        features = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        return layer_norm(x, scale, bias, self.epsilon)


class MLP(nn.Module):
    """Dense layers with ReLU between them, optionally a LayerNorm on the output.

    Attributes:
      widths: output width of each layer; the last layer is linear (unless ``activate_final``).
      layer_norm: LayerNorm after the last layer (GNS, Sanchez-Gonzalez et al. 2020).
      activate_final: ReLU after the last layer too (PointNet++'s shared MLPs).
      kernel_init: initialiser of every kernel.
      dtype: the computation's dtype (None: that of the inputs and float32 parameters). The
        parameters stay float32 whatever it is; LayerNorm statistics are taken in float32.
    """

    widths: Sequence[int]
    layer_norm: bool = False
    activate_final: bool = False
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.widths):
            x = nn.Dense(width, kernel_init=self.kernel_init, dtype=self.dtype, name=f"dense_{i}")(x)
            if i < len(self.widths) - 1 or self.activate_final:
                x = nn.relu(x)
        if self.layer_norm:
            # nn.LayerNorm(dtype=None) returns float32 for float32 parameters.
            x = LayerNorm(name="layer_norm")(x.astype(self.dtype or jnp.promote_types(x.dtype, jnp.float32)))
        return x


@dataclasses.dataclass(frozen=True)
class Model:
    """The face every model family shows: pure ``init`` and ``apply``.

    Attributes:
      name: the family (``"gns"``, ``"pointnet2"``, ``"mlp"``, ``"constant"``,
        ``"neighbourhood"``).
      config: the family's frozen config.
      init: ``init(key, example_observation) -> params`` (a plain pytree).
      apply: ``apply(params, observation) -> Prediction`` for one frame; pure, jittable,
        vmappable (``jax.vmap(model.apply, in_axes=(None, 0))``) and differentiable with
        respect to the parameters and the observation's points.
      apply_batch: ``apply_batch(params, observations) -> Prediction`` for frames with a
        leading axis B; the same values as ``jax.vmap(apply, in_axes=(None, 0))`` (its
        default), computed faster where a family knows how (GNS: one flat graph).
    """

    name: str
    config: Any
    init: Callable[[jax.Array, Observation], Params]
    apply: Callable[[Params, Observation], Prediction]
    apply_batch: Callable[[Params, Observation], Prediction] | None = None

    def __post_init__(self):
        if self.apply_batch is None:
            object.__setattr__(self, "apply_batch", jax.vmap(self.apply, in_axes=(None, 0)))


def scale_output(model: Model, scale: float) -> Model:
    """`model` with its per-point output multiplied by a fixed `scale` (same parameters).

    A target normalisation: a force model whose last layer starts at outputs of order 1 N, against
    labels of order 0.01-1 N, spends its first steps shrinking them and stalls at the mean label
    (seen on the bathing smoke set: the validation loss stayed at the label variance for 600
    steps at scale 1, and fell by half within 750 steps at scale 0.1). Sanchez-Gonzalez et al.
    (2020) normalise their targets for the same reason.
    """
    scale = float(scale)
    if scale == 1.0:
        return model
    check_positive("scale", scale)

    def scaled(prediction: Prediction) -> Prediction:
        return prediction.replace(value=prediction.value * scale)

    return Model(name=model.name, config=model.config, init=model.init,
                 apply=lambda params, obs: scaled(model.apply(params, obs)),
                 apply_batch=lambda params, obs: scaled(model.apply_batch(params, obs)))


def check_params(model: Model, params: Params, example: Observation) -> None:
    """Trace-time check that ``params`` fit ``model`` on observations like ``example`` (no compile).

    For parameters restored from a checkpoint: a feature-width or capacity mismatch (e.g. a
    force model's 6 input features against a contact config's 1) is named by its path and
    both shapes instead of failing deep inside a layer (RELIABILITY row 5).

    Raises:
      ValueError naming the first differing entry.
    """
    expected = jax.eval_shape(model.init, jax.random.key(0), example)
    want = dict(jax.tree_util.tree_flatten_with_path(expected)[0])
    got = dict(jax.tree_util.tree_flatten_with_path(params)[0])
    hint = f"{model.name} with target {getattr(model.config, 'target', None)}, capacity N = {example.points.shape[-2]}"
    for path in sorted(set(want) | set(got), key=jax.tree_util.keystr):
        name = "params" + jax.tree_util.keystr(path)
        if path not in got:
            raise ValueError(f"{name} is missing; the model ({hint}) expects shape {tuple(want[path].shape)}")
        if path not in want:
            raise ValueError(f"{name} is not a parameter of the model ({hint})")
        if tuple(got[path].shape) != tuple(want[path].shape):
            raise ValueError(
                f"{name} has shape {tuple(got[path].shape)}, the model ({hint}) expects {tuple(want[path].shape)}"
            )


def count_params(params: Params) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))


def check_positive(name: str, value, *, allow_zero: bool = False) -> None:
    """Config validation helper: raise ``ValueError`` naming the field unless value > 0."""
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value}")
