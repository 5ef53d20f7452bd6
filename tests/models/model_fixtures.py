"""Random point clouds, small model configs and a short training loop shared by the model tests."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vhr_jax.models import gns, losses, mlp, pointnet2
from vhr_jax.models.common import Target
from vhr_jax.sense.observation import PointKind, make_observation

#: Side of the cube random clouds fill [m]; with alpha = 3.75 cm a point of a 100-point cloud
#: has about 6 neighbours.
CLOUD_EXTENT = 0.15


def random_cloud(rng, n_cloth, n_object, gripper=True, extent=CLOUD_EXTENT):
    """(n, 3) float32 points [m] and (n,) int32 kinds in a shuffled order."""
    n = n_cloth + n_object + int(gripper)
    points = rng.uniform(0.0, extent, size=(n, 3)).astype(np.float32)
    kind = np.array(
        [int(PointKind.CLOTH)] * n_cloth + [int(PointKind.OBJECT)] * n_object + [int(PointKind.GRIPPER)] * int(gripper),
        np.int32,
    )
    order = rng.permutation(n)
    return points[order], kind[order]


def padded_observation(points, kind, capacity=None, velocity=(0.02, -0.01, 0.005), pad_value=0.0):
    """An Observation with the cloud in the first slots and ``capacity - n`` masked slots."""
    n = len(points)
    capacity = n if capacity is None else capacity
    p = np.full((capacity, 3), pad_value, np.float32)
    k = np.zeros((capacity,), np.int32)
    m = np.zeros((capacity,), bool)
    p[:n], k[:n], m[:n] = points, kind, True
    obs = make_observation(p, k, m, gripper_velocity=velocity)
    return obs.replace(points=jnp.asarray(p))  # keep pad_value in padded slots (models must ignore it)


def random_force(rng, points, kind, contact_fraction=0.6, reach=0.03):
    """(n,) force labels [N]: positive on a random share of the object points that have a
    cloth point within ``reach`` [m] (so every contact point is seen by every model), else 0."""
    n = len(kind)
    cloth = points[kind == int(PointKind.CLOTH)]
    d = np.sqrt(((points[:, None, :] - cloth[None, :, :]) ** 2).sum(-1)).min(1) if len(cloth) else np.full(n, np.inf)
    f = rng.uniform(0.2, 2.0, size=n).astype(np.float32)
    contact = (kind == int(PointKind.OBJECT)) & (d < reach) & (rng.uniform(size=n) < contact_fraction)
    return np.where(contact, f, 0.0).astype(np.float32)


def stack(observations):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *observations)


def small_gns(target=Target.FORCE, edge_capacity=1024):
    """The default graph method (AUTO: brute force at these sizes)."""
    return gns.GNSConfig(
        target=target, latent_size=32, hidden_size=32, hidden_layers=2, message_passing_steps=2,
        edge_capacity=edge_capacity,
    )


def small_pointnet2(target=Target.FORCE, **kw):
    levels = (
        pointnet2.SetAbstractionLevel(24, (0.05, 0.1), (4, 8), ((16, 16), (16, 32))),
        pointnet2.SetAbstractionLevel(8, (0.1, 0.2), (4, 8), ((32,), (32,))),
    )
    return pointnet2.PointNet2Config(
        target=target, levels=levels, propagation_widths=((32,), (32, 32)), head_width=32, **kw
    )


def small_mlp(target=Target.FORCE):
    return mlp.MLPConfig(target=target, hidden_widths=(64, 64))


_PARAMS = {}


def init_params(model, capacity=24):
    """``jax.jit(model.init)`` once per (family, config) and capacity, shared by all tests.

    GNS and PointNet++ parameter shapes and values do not depend on the capacity or on the
    example's values, so one initialisation per config serves every test (compiling an init
    costs seconds on a 2-core CPU); the MLP's do depend on the capacity.
    """
    key = (model.name, model.config, capacity if model.name == "mlp" else None)
    if key not in _PARAMS:
        rng = np.random.default_rng(0)
        example = padded_observation(*random_cloud(rng, capacity // 2, capacity - capacity // 2 - 1), capacity=capacity)
        _PARAMS[key] = jax.jit(model.init)(jax.random.key(0), example)
    return _PARAMS[key]


def overfit(model, target, observations, target_force, steps=300, learning_rate=3e-3):
    """Adam on one fixed batch for ``steps`` jitted steps; (first, last) loss."""
    params = init_params(model, observations.points.shape[1])
    tx = optax.adam(learning_rate)

    def loss_fn(p):
        pred = model.apply_batch(p, observations)
        return losses.prediction_loss(pred, target_force, target)

    @jax.jit
    def step(p, s):
        loss, g = jax.value_and_grad(loss_fn)(p)
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    state = tx.init(params)
    params, state, first = step(params, state)
    for _ in range(steps - 1):
        params, state, _ = step(params, state)
    return float(first), float(jax.jit(loss_fn)(params))
