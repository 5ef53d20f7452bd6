"""Force and contact models on observed point clouds: GNS, PointNet++, the MLP and baselines.

Every family shows one face (:class:`~vhr_jax.models.common.Model`):
``init(key, example_observation) -> params`` and ``apply(params, observation) -> Prediction``,
for one frame; ``jax.vmap(model.apply, in_axes=(None, 0))`` batches it, and
``model.apply_batch(params, observations)`` gives the same values, faster where the family
knows how. Build one with :func:`make_model`.
"""

from __future__ import annotations

import enum

from vhr_jax.models import baselines, gns, mlp, pointnet2
from vhr_jax.models.common import Model, Prediction, Target, check_params, count_params


class Family(enum.Enum):
    """The model families: the VHR paper's, and the gripper-distance baseline."""

    GNS = "gns"
    POINTNET2 = "pointnet2"
    MLP = "mlp"
    CONSTANT = "constant"
    NEIGHBOURHOOD = "neighbourhood"
    GRIPPER_DISTANCE = "gripper_distance"


#: Family -> (config class, factory).
_FAMILIES = {
    Family.GNS: (gns.GNSConfig, gns.make_gns),
    Family.POINTNET2: (pointnet2.PointNet2Config, pointnet2.make_pointnet2),
    Family.MLP: (mlp.MLPConfig, mlp.make_mlp),
    Family.CONSTANT: (baselines.ConstantForceConfig, baselines.make_constant),
    Family.NEIGHBOURHOOD: (baselines.NeighbourhoodConfig, baselines.make_neighbourhood),
    Family.GRIPPER_DISTANCE: (baselines.GripperDistanceConfig, baselines.make_gripper_distance),
}


def make_model(family: Family | str, config=None) -> Model:
    """The model of ``family`` (a :class:`Family` or its value, e.g. ``"gns"``).

    Args:
      family: which model.
      config: that family's config (default: the family's defaults, i.e. the paper's).

    Returns:
      a :class:`Model` with pure ``init`` and ``apply``.

    Raises:
      ValueError for an unknown family or a config of another family.
    """
    try:
        family = Family(family)
    except ValueError:
        names = ", ".join(f.value for f in Family)
        raise ValueError(f"unknown model family {family!r}; choose one of {names}") from None
    config_type, factory = _FAMILIES[family]
    if config is None:
        config = config_type()
    if not isinstance(config, config_type):
        raise ValueError(f"model family {family.value!r} takes a {config_type.__name__}, got {type(config).__name__}")
    return factory(config)


__all__ = ["Family", "Model", "Prediction", "Target", "check_params", "count_params", "make_model"]
