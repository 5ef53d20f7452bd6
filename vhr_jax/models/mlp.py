"""The MLP baseline of the VHR paper: the zero-padded, vectorised point cloud through dense layers.

Every point contributes [centred position (3) [m], features (F)] (zeros for padding), the
N x (3 + F) values are flattened into one vector, passed through ReLU layers of widths
[1024, 512, 256, 512, 1024] (the paper's baseline) and a linear layer with one output per
padded point. The capacity N is part of the parameters (the input and output layers), so
it is fixed at ``init``; the model is neither permutation equivariant nor meant to be, and
padded slots are zeroed, so what they hold never matters.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from vhr_jax.models import common
from vhr_jax.models.common import MLP, Model, Target
from vhr_jax.sense.observation import Observation

#: The paper's hidden widths.
PAPER_WIDTHS = (1024, 512, 256, 512, 1024)


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static MLP-baseline settings (hashable; a change recompiles).

    Attributes:
      target: ``Target.FORCE`` or ``Target.CONTACT``.
      hidden_widths: ReLU layer widths.
      gripper_offset: force models also see each point's offset from the gripper point
        (``common.point_inputs``; not in the paper, off by default).
    """

    target: Target = Target.FORCE
    hidden_widths: tuple[int, ...] = PAPER_WIDTHS
    gripper_offset: bool = False

    def __post_init__(self):
        object.__setattr__(self, "target", Target(self.target))
        if not self.hidden_widths or min(self.hidden_widths) < 1:
            raise ValueError(f"hidden_widths must be non-empty and positive, got {self.hidden_widths}")


class VectorMLP(nn.Module):
    """(N, 3 + F) zero-padded per-point inputs -> (N,) outputs through one flat MLP."""

    config: MLPConfig
    point_count: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return MLP(tuple(self.config.hidden_widths) + (self.point_count,), name="mlp")(x.reshape(-1))


def make_mlp(config: MLPConfig = MLPConfig()) -> Model:
    """The MLP baseline as a :class:`~vhr_jax.models.common.Model` (``init`` / ``apply``)."""

    def prepare(obs: Observation):
        common.check_single_frame(obs, "mlp")
        inputs = common.point_inputs(obs, config.target, config.gripper_offset)
        xyz = common.centre(inputs.points, inputs.mask)
        return inputs, jnp.concatenate([xyz, inputs.features], axis=-1)

    def init(key: jax.Array, example: Observation) -> common.Params:
        _, x = prepare(example)
        return VectorMLP(config, x.shape[0]).init(key, x)["params"]

    def apply(params: common.Params, obs: Observation) -> common.Prediction:
        inputs, x = prepare(obs)
        n = x.shape[0]
        expected = params["mlp"]["dense_0"]["kernel"].shape[0]
        if expected != x.size:
            width = x.shape[1]
            raise ValueError(
                f"mlp: observation capacity N = {n} gives {x.size} inputs, but the parameters "
                f"were built for N = {expected // width} ({expected} inputs); pad observations "
                "to the capacity the model was initialised with"
            )
        out = VectorMLP(config, n).apply({"params": params}, x)
        return common.make_prediction(out, inputs, obs.overflow)

    return Model(name="mlp", config=config, init=init, apply=apply)
