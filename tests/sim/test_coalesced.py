"""The particle-major batched sweep (SolverConfig.color_update="coalesced") against the scatter sweep.

Under ``vmap`` over scenes that share a cloth, ``coalesced`` runs the colour loop on (P, B, 3)
arrays through its own batching rule; everywhere else it is the scatter sweep. The same
arithmetic in another memory order: the scenes must agree with the scatter sweep to float32
rounding, scene by scene, whether their masses, rest values and multipliers are shared or not.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import validation as val
from vhr_jax.sim import xpbd
from vhr_jax.sim.colliders import GeomType

H = 1.0 / 60.0 / 8


def _drape():
    """A grasped 9 x 9 sheet pulled over a sphere with friction, four shifted scenes."""
    colliders = val.colliders_of([(GeomType.SPHERE, (0.0, 0.0, 0.3), (0.15, 0.0, 0.0))])
    mesh = cloth_lib.grid_mesh(0.4, 0.4, 9, 9, z=0.47)
    model = cloth_lib.make_cloth(mesh, grasp_particles=[0], grasp_point=np.asarray(mesh.vertices)[0])
    path = jnp.linspace(jnp.asarray(mesh.vertices[0], jnp.float32), jnp.array([-0.1, -0.1, 0.3]), 30)
    shifts = jnp.array([[0.0, 0.0, 0.0], [0.03, -0.02, 0.01], [-0.02, 0.04, 0.02], [0.01, 0.01, 0.05]])
    state = xpbd.init_state(model, path[0])
    states = jax.vmap(lambda d: state.replace(x=state.x + d))(shifts)
    return model, colliders, states, path[None, :6] + shifts[:, None]


def _rollouts(update, model, colliders, states, paths, inv_mass=None):
    """Each scene's rollout under one vmap; `inv_mass` (B, P) gives every scene its own masses."""
    config = xpbd.SolverConfig(substeps=8, color_update=update)

    def one(s, p, w):
        m = model if w is None else model.replace(inv_mass=w)
        return xpbd.rollout(m, colliders, s, p, config=config)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None if inv_mass is None else 0)))(states, paths, inv_mass)


def test_one_batched_sweep_equals_the_scatter_sweep_scene_by_scene():
    """One sweep from random displaced states with nonzero multipliers, per-scene masses:
    the batching rule's dx and multipliers equal each scene's own scatter sweep."""
    model, _, _, _ = _drape()
    rng = np.random.default_rng(0)
    b = 5
    x0 = jnp.asarray(model.rest_positions)[None] + jnp.asarray(rng.normal(size=(b, 1, 3)) * 0.1, jnp.float32)
    dx = jnp.asarray(rng.normal(size=(b,) + model.rest_positions.shape) * 5e-3, jnp.float32)
    w = jnp.asarray(model.inv_mass)[None] * jnp.asarray(rng.uniform(0.5, 2.0, (b, model.particle_count)), jnp.float32)
    lams = {name: jnp.asarray(rng.normal(size=(b,) + cs.colors.shape + shape) * 1e-6, jnp.float32)
            for name, cs, _, shape in xpbd._sets(model)}

    def sweep(fn, x0, dx, w, lams):
        blocks = {name: xpbd._color_blocks(cs, w) for name, cs, _, _ in xpbd._sets(model)}
        return fn(model, x0, dx, lams, 1.0 / H**2, blocks)

    wants = [jax.jit(functools.partial(sweep, xpbd._solve_gauss_seidel))(x0[i], dx[i], w[i], jax.tree.map(lambda a: a[i], lams))
             for i in range(b)]
    for unroll in (1, True):  # SolverConfig.color_unroll reaches the batched colour loop too
        solve = functools.partial(xpbd._solve_coalesced, color_unroll=unroll)
        got_dx, got_lams = jax.jit(jax.vmap(functools.partial(sweep, solve)))(x0, dx, w, lams)
        for i, (want_dx, want_lams) in enumerate(wants):
            moved = float(jnp.abs(want_dx - dx[i]).max())
            assert moved > 1e-3  # the sweep does real work on this state
            np.testing.assert_allclose(np.asarray(got_dx[i]), np.asarray(want_dx), atol=1e-6 * moved)
            for name in want_lams:
                np.testing.assert_allclose(np.asarray(got_lams[name][i]), np.asarray(want_lams[name]),
                                           rtol=1e-5, atol=1e-6 * float(jnp.abs(want_lams[name]).max()))


def test_batched_rollouts_equal_the_scatter_rollouts_with_shared_and_own_masses():
    """Six frames of four scenes over a sphere: positions and contact forces of the coalesced
    sweep equal the scatter sweep's (1e-6 m: float32 rounding in another order), with the cloth
    shared and with per-scene inverse masses (batched row data)."""
    model, colliders, states, paths = _drape()
    rng = np.random.default_rng(1)
    own = jnp.asarray(model.inv_mass)[None] * jnp.asarray(rng.uniform(0.7, 1.4, (4, model.particle_count)), jnp.float32)
    for inv_mass in (None, own):
        want = _rollouts("scatter", model, colliders, states, paths, inv_mass)
        got = _rollouts("coalesced", model, colliders, states, paths, inv_mass)
        assert float(jnp.abs(want[0].x - states.x).max()) > 0.05  # the scenes move
        assert float(want[1].contacts.force[:, -1].sum()) > 0.1  # and press on the sphere
        np.testing.assert_allclose(np.asarray(got[0].x), np.asarray(want[0].x), atol=1e-6)
        np.testing.assert_allclose(np.asarray(got[1].contacts.force), np.asarray(want[1].contacts.force),
                                   atol=1e-5)


def test_per_scene_constraint_rows_fall_back_to_the_plain_batched_sweep():
    """Scenes with their own constraint index arrays (a vmapped ClothModel) take the plain
    batched sweep inside the rule: the same rollouts as the scatter sweep; one scene alone is
    the scatter sweep itself, bit for bit."""
    model, colliders, states, paths = _drape()
    models = jax.tree.map(lambda a: jnp.stack([a] * 4), model)
    config = xpbd.SolverConfig(substeps=8, color_update="coalesced")
    got = jax.jit(jax.vmap(lambda m, s, p: xpbd.rollout(m, colliders, s, p, config=config)))(models, states, paths)
    want = _rollouts("scatter", model, colliders, states, paths)
    np.testing.assert_allclose(np.asarray(got[0].x), np.asarray(want[0].x), atol=1e-6)
    one = {u: jax.jit(lambda s, p, u=u: xpbd.rollout(model, colliders, s, p, config=xpbd.SolverConfig(
        substeps=8, color_update=u)))(jax.tree.map(lambda a: a[1], states), paths[1]) for u in ("scatter", "coalesced")}
    np.testing.assert_array_equal(np.asarray(one["coalesced"][0].x), np.asarray(one["scatter"][0].x))


def test_gradients_through_the_batched_sweep_equal_the_scatter_gradients():
    """jax.grad of a loss summed over vmapped scenes (the rule's forward, the scatter sweep's
    backward) equals jax.grad through the scatter sweep, wrt the stretch compliance and the path."""
    model, colliders, states, paths = _drape()
    frames = 4

    def loss(update, log_scale, delta):
        config = xpbd.SolverConfig(substeps=4, color_update=update)
        m = model.replace(stretch=model.stretch.replace(compliance=model.stretch.compliance * jnp.exp(log_scale)))

        def one(s, p):
            final, out = xpbd.rollout(m, colliders, s, p + delta, config=config)
            return jnp.sum(final.x[:, 2] ** 2) + jnp.sum(out.contacts.force)

        return jnp.sum(jax.vmap(one)(states, paths[:, :frames]))

    delta = jnp.zeros((frames, 3))
    grads = {u: jax.jit(jax.grad(functools.partial(loss, u), argnums=(0, 1)))(jnp.float32(2.0), delta)
             for u in ("scatter", "coalesced")}
    g_s, g_c = grads["scatter"], grads["coalesced"]
    assert abs(float(g_s[0])) > 1e-3 and float(jnp.abs(g_s[1]).max()) > 1e-1
    np.testing.assert_allclose(float(g_c[0]), float(g_s[0]), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(g_c[1]), np.asarray(g_s[1]), rtol=1e-4,
                               atol=1e-5 * float(jnp.abs(g_s[1]).max()))


def test_the_batched_sweep_gathers_particle_major_rows():
    """What the rule compiles to: under vmap over 4 scenes the colour loop gathers (1, 4, 3)
    slices of a (P, 4, 3) array (one contiguous block of every scene per particle), not
    (1, 1, 3) slices of (4, P, 3)."""
    model, colliders, states, paths = _drape()
    config = xpbd.SolverConfig(substeps=2, color_update="coalesced")
    fn = jax.vmap(lambda s, p: xpbd.rollout(model, colliders, s, p, config=config))
    text = jax.jit(fn).lower(states, paths[:, :1]).as_text()
    p = model.particle_count
    assert f"tensor<{p}x4x3xf32>" in text
    # SolverConfig.color_unroll reaches the batched colour loops: unrolled fully, the three kinds'
    # loops over their colours (stretch, shear, bend) are gone; the frame and substep loops stay.
    unrolled = dataclasses.replace(config, color_unroll=True)
    fn = jax.vmap(lambda s, p: xpbd.rollout(model, colliders, s, p, config=unrolled))
    kinds = len(list(xpbd._sets(model)))
    assert kinds == 3
    assert jax.jit(fn).lower(states, paths[:, :1]).as_text().count("stablehlo.while") == text.count("stablehlo.while") - kinds
