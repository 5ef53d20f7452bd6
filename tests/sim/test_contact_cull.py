"""The ellipsoid contact cull (``SolverConfig.ellipsoid_capacity``) against exact contacts.

A frame solves exact ellipsoid distances only for the particles near an ellipsoid at its start
(by ``colliders.ellipsoid_distance_bound``); the others get the bound. Frames are compared one
at a time from the exact rollout's own states (free rollouts of a cloth part by float rounding
amplified, as the sweep kernel's tests say), and a cull that is too small, or that a particle
outruns, must be flagged.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import tasks
from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import colliders as colliders_lib
from vhr_jax.sim import validation as val
from vhr_jax.sim import xpbd
from vhr_jax.sim.colliders import GeomType
from vhr_jax.tasks import registry


def test_ellipsoid_bound_is_below_the_distance_outside():
    """min(a) (|x / a| - 1) <= phi for points outside rotated ellipsoids of axis ratios up to 6,
    and it is no bound to ignore: within a factor of the ratio of the distance far out."""
    rng = np.random.default_rng(0)
    for trial in range(6):
        size = rng.uniform(0.03, 0.18, 3)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        col = val.colliders_of([(GeomType.ELLIPSOID, tuple(rng.normal(0, 0.2, 3)), tuple(size))])
        col = col.replace(rot=jnp.asarray(q[None], jnp.float32))
        x = np.asarray(col.pos)[0] + rng.normal(0, 0.25, (2000, 3)).astype(np.float32)
        phi = jax.vmap(lambda p: colliders_lib.signed_distance(col, p)[0][0])(jnp.asarray(x))
        bound = jax.vmap(lambda p: colliders_lib.ellipsoid_distance_bound(col, p, [0])[0])(jnp.asarray(x))
        phi, bound = np.asarray(phi), np.asarray(bound)
        outside = bound > 0
        assert outside.sum() > 500
        assert np.all(bound[outside] <= phi[outside] + 1e-6)
        far = phi > 0.05
        assert np.all(bound[far] >= phi[far] * size.min() / size.max() - 0.2)
    with pytest.raises(ValueError, match="ELLIPSOID"):
        colliders_lib.ellipsoid_distance_bound(val.colliders_of([(GeomType.SPHERE, (0, 0, 0), (0.1, 0, 0))]),
                                               jnp.zeros(3), [0])


def _dressing_starts():
    """Frame-start states of a smoke dressing scene while the gown lies on the torso (train scene
    1, frames 381-441: the most particles near it), with each frame's gripper target."""
    task = tasks.Task.DRESSING
    config = registry.smoke_config(task)
    scene = registry.make_scene(tasks.scene_keys(task, tasks.Split.TRAIN, 2, 0)[1], task, tasks.Split.TRAIN, config)
    solver = config.solver_config
    model, colliders = scene.cloth, scene.colliders
    path = scene.gripper_path[:442]

    def body(state, target):
        new, contacts = xpbd.step(model, colliders, state, target, config=solver)
        return new, (state, new, contacts)

    state = xpbd.init_state(model, scene.gripper_start, x=scene.x0)
    starts, ends, contacts = jax.jit(lambda s: jax.lax.scan(body, s, path)[1])(state)
    pick = np.arange(381, 442, 4)
    sel = lambda tree: jax.tree.map(lambda a: a[pick], tree)  # noqa: E731
    return model, colliders, solver, sel(starts), sel(ends), sel(contacts), path[pick]


def test_culled_frames_equal_exact_frames_over_the_torso():
    """Each frame with the cull, started from the exact rollout's state, ends where the exact
    frame ends with the same contacts, while gown particles are near and on the torso; the
    cull holds every near particle (no miss), and its slots are far fewer than the particles."""
    model, colliders, solver, starts, ends, contacts, targets = _dressing_starts()
    culled = dataclasses.replace(solver, ellipsoid_capacity=32)
    frame = jax.jit(jax.vmap(lambda s, t: xpbd._frame(model, colliders, culled, s, t)))
    new, got, _, miss = frame(starts, targets)
    near = jax.vmap(lambda s: xpbd._contact_cull(colliders, culled, s.x, model.mask & (model.inv_mass > 0)).near)(starts)
    most = int(np.asarray(near.sum(-1)).max())
    assert 8 <= most <= 32 < model.particle_count // 8
    on_torso = np.asarray(contacts.touching & (contacts.geom == 0))
    assert on_torso.any(axis=-1).sum() >= 8  # most of these frames press on the torso
    assert not np.asarray(miss).any() and np.asarray(got.valid).all()
    np.testing.assert_allclose(np.asarray(new.x), np.asarray(ends.x), atol=2e-6)
    np.testing.assert_array_equal(np.asarray(got.touching), np.asarray(contacts.touching))
    np.testing.assert_array_equal(np.asarray(got.geom), np.asarray(contacts.geom))
    np.testing.assert_allclose(np.asarray(got.force), np.asarray(contacts.force), rtol=1e-4,
                               atol=1e-4 * float(np.asarray(contacts.force).max()))


def test_a_short_cull_and_an_outrun_cull_are_flagged():
    """Fewer slots than near particles, or a particle that crosses the margin within one frame,
    make the frame not valid and ``check_rollout`` name the settings."""
    col = val.colliders_of([(GeomType.ELLIPSOID, (0.0, 0.0, 0.0), (0.12, 0.1, 0.08))])
    mesh = cloth_lib.grid_mesh(0.1, 0.1, 5, 5, z=0.0)
    model = cloth_lib.make_cloth(mesh)
    config = xpbd.SolverConfig(substeps=8, ellipsoid_capacity=4)
    # Resting just above the top (z = 0.08 + 4 mm): every particle is near; 4 slots are short.
    state = xpbd.init_state(model, jnp.zeros(3), x=jnp.asarray(mesh.vertices, jnp.float32) + jnp.array([0, 0, 0.084]))
    _, out = xpbd.rollout(model, col, state, jnp.zeros((2, 3)), config=config)
    assert np.asarray(out.contact_cull_miss).all() and not np.asarray(out.contacts.valid).any()
    with pytest.raises(xpbd.SimulationError, match="ellipsoid_capacity=4"):
        xpbd.check_rollout(state, out, config)
    roomy = dataclasses.replace(config, ellipsoid_capacity=64)
    _, out = xpbd.rollout(model, col, state, jnp.zeros((2, 3)), config=roomy)
    assert not np.asarray(out.contact_cull_miss).any() and np.asarray(out.contacts.valid).all()
    # 3 cm above the top (outside the 2 cm it watches) and falling at 3 m/s (5 cm a frame).
    fast = state.replace(x=state.x + jnp.array([0, 0, 0.026]), v=jnp.zeros_like(state.x).at[:, 2].set(-3.0))
    _, out = xpbd.rollout(model, col, fast, jnp.zeros((1, 3)), config=roomy)
    assert np.asarray(out.contact_cull_miss)[0] and not np.asarray(out.contacts.valid)[0]
    exact = dataclasses.replace(roomy, ellipsoid_capacity=None)
    _, out = xpbd.rollout(model, col, fast, jnp.zeros((1, 3)), config=exact)
    assert not np.asarray(out.contact_cull_miss).any() and np.asarray(out.contacts.touching).any()


def test_gradients_through_the_cull_are_finite_and_equal_the_exact_ones():
    """A cloth pressed onto an ellipsoid by its grasp: the gradient of the summed contact force
    with respect to the gripper path is finite and, with every near particle in the cull, the
    exact path's."""
    col = val.colliders_of([(GeomType.ELLIPSOID, (0.0, 0.0, 0.0), (0.12, 0.1, 0.08))])
    mesh = cloth_lib.grid_mesh(0.1, 0.1, 5, 5, z=0.09)
    model = cloth_lib.make_cloth(mesh, grasp_particles=[12], grasp_point=np.asarray(mesh.vertices)[12])
    state = xpbd.init_state(model, jnp.asarray(mesh.vertices[12], jnp.float32))
    path = jnp.asarray(mesh.vertices[12], jnp.float32) + jnp.linspace(0.0, -0.012, 4)[:, None] * jnp.array([0, 0, 1.0])

    def loss(path, config):
        _, out = xpbd.rollout(model, col, state, path, config=config)
        return jnp.sum(out.contacts.force)

    exact = xpbd.SolverConfig(substeps=8)
    culled = dataclasses.replace(exact, ellipsoid_capacity=32)
    g_exact = jax.grad(loss)(path, exact)
    g_cull = jax.grad(loss)(path, culled)
    assert float(loss(path, exact)) > 0.01
    assert np.all(np.isfinite(np.asarray(g_cull))) and np.abs(np.asarray(g_exact)).max() > 0
    np.testing.assert_allclose(np.asarray(g_cull), np.asarray(g_exact), rtol=1e-4, atol=1e-6)
