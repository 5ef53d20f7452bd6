"""The Pallas self-collision pass (SolverConfig.color_update="kernel" with a pair list) against
the XLA pair solve, which is itself tested against the neighbour-table form (test_xpbd.py).

On the CPU the kernel runs in Pallas' interpret mode; its Triton lowering is checked by
lowering for CUDA (no GPU needed); `experiments/gpu_suite.sh gpu_tests` runs these on a GPU.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax.sim import neighbors, pair_kernel
from vhr_jax.sim import validation as val
from vhr_jax.sim import xpbd

ARGS = (0.0125, 0.5, 0.4)  # distance [m], mu_s, mu_k


def _crumpled_pairs(seed, n=9, spacing=0.02):
    """A sheet folded onto itself at random, its pair list with room to spare, a displacement
    and inverse masses with a pinned particle."""
    model = val.flat_cloth(n, spacing * (n - 1), 0.0)
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform([-0.05, -0.05, -0.01], [0.05, 0.05, 0.01], size=(n * n, 3)), jnp.float32)
    dx = jnp.asarray(rng.normal(scale=2e-3, size=x.shape), jnp.float32)
    w = model.inv_mass.at[3].set(0.0)
    nl = neighbors.neighbor_list_brute_force(x, model.mask, 0.03, 48, rest_positions=model.rest_positions,
                                             exclusion_radius=0.025)
    return model, x, dx, w, nl


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("chunk", [16, 512])
def test_the_kernel_pass_equals_the_xla_pair_solve(seed, chunk):
    """Several chunks of pairs (a list not a whole number of chunks) or one: the same
    correction and shift as the XLA form, the padding past the count never read."""
    model, x, dx, w, nl = _crumpled_pairs(seed)
    pi, pj, count, overflow = xpbd.pair_list(nl, 700)
    assert not bool(overflow) and int(count) > 3 * 16 and int(count) % 16
    want_dx, want_shift = xpbd._solve_self_collision_pairs(x, dx, w, pi, pj, *ARGS)
    vel, shift = jax.jit(lambda *a: pair_kernel.solve(*a, *ARGS, chunk=chunk))(x, dx, w, pi, pj, count)
    moved = float(jnp.abs(want_dx - dx).max())
    assert moved > 1e-4 and float(jnp.abs(want_shift).max()) > 1e-4  # it does real work
    np.testing.assert_allclose(np.asarray(dx + vel), np.asarray(want_dx), rtol=0, atol=2e-7)
    np.testing.assert_allclose(np.asarray(shift), np.asarray(want_shift), rtol=0, atol=2e-7)
    assert float(jnp.abs(vel[3]).max()) == 0.0 and float(jnp.abs(shift[3]).max()) == 0.0  # pinned
    # Pairs past the count are not read: garbage there changes nothing. On a GPU the atomic adds land in
    # any order, so two runs of the same list part by float32 rounding (up to 2.9e-11 m on an H100); a read
    # garbage pair would move particles by a correction's size (~1e-4 m), which the 1e-9 m bound catches.
    exact = jax.default_backend() != "gpu"
    junk = jnp.arange(pi.shape[0], dtype=jnp.int32) % model.particle_count
    tail = jnp.arange(pi.shape[0]) >= count
    vel2, shift2 = pair_kernel.solve(x, dx, w, jnp.where(tail, junk, pi), jnp.where(tail, junk[::-1], pj),
                                     count, *ARGS, chunk=chunk)
    for got, want in ((vel2, vel), (shift2, shift)):
        if exact:
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        else:
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-9)


def test_a_kernel_rollout_equals_the_scatter_rollout_and_vmaps():
    """Two sheets stacked on a box (self-collision through the pair list): the kernel sweep and
    pass against the scatter sweep and XLA pass, as a rollout; and a crumpled sheet's rollout
    under vmap over shifted scenes, each scene as its own scatter rollout."""
    base = xpbd.SolverConfig(damping=2.0, self_collision=True, substeps=10, pair_capacity=2048, kernel_rows=64)
    runs = {}
    for update in ("scatter", "kernel"):
        gap, force = val.stacked_layers(n=8, seconds=0.5, config=dataclasses.replace(base, color_update=update))
        assert not gap.details["neighbor_overflow"]
        runs[update] = (gap.figure, force.figure)
    np.testing.assert_allclose(runs["kernel"], runs["scatter"], rtol=1e-4)

    model, x, _, _, _ = _crumpled_pairs(0, n=6)

    def final_x(x0, update, frames):
        state = xpbd.init_state(model, jnp.zeros(3), x=x0)
        config = dataclasses.replace(base, color_update=update)
        return xpbd.rollout(model, None, state, jnp.zeros((frames, 3)), config=config)[0].x

    # One frame against the scatter form: float32 rounding apart (over more frames the crumple
    # amplifies rounding: the kernel sweep alone parts from the scatter by 3e-5 m in 3 frames).
    shifts = jnp.array([[0.0, 0.0, 0.0], [0.01, -0.02, 0.005]])
    one = jax.jit(jax.vmap(lambda d: final_x(x + d, "kernel", 1)))(shifts)
    three = jax.jit(jax.vmap(lambda d: final_x(x + d, "kernel", 3)))(shifts)
    for b in range(2):
        want = jax.jit(lambda x0: final_x(x0, "scatter", 1))(x + shifts[b])
        assert float(jnp.abs(want - (x + shifts[b])).max()) > 1e-3  # the crumple moves
        np.testing.assert_allclose(np.asarray(one[b]), np.asarray(want), rtol=0, atol=4e-6)
        alone = jax.jit(lambda x0: final_x(x0, "kernel", 3))(x + shifts[b])  # each scene as its own run
        np.testing.assert_allclose(np.asarray(three[b]), np.asarray(alone), rtol=0, atol=1e-6)


def test_the_kernel_pass_differentiates_as_the_xla_pass():
    """jax.grad through the kernel pass (its backward pass is the XLA form's) equals jax.grad
    through the XLA pass, wrt positions, displacements and inverse masses. (Gradients of a
    crumpled rollout are chaotic: the scatter rollout's own move by 3 % for a 1e-7 m shift.)"""
    _, x, dx, w, nl = _crumpled_pairs(1)
    pi, pj, count, _ = xpbd.pair_list(nl, 700)
    config = xpbd.SolverConfig(color_update="kernel")
    weights = jnp.asarray(np.random.default_rng(5).normal(size=(2,) + x.shape), jnp.float32)

    def loss(solve, x0, d, ww):
        new_dx, shift = solve(x0, d, ww)
        return jnp.sum(weights[0] * new_dx) + jnp.sum(weights[1] * shift)

    kernel = lambda x0, d, ww: xpbd._solve_self_collision_kernel(x0, d, ww, pi, pj, count, *ARGS, config)  # noqa: E731
    plain = lambda x0, d, ww: xpbd._solve_self_collision_pairs(x0, d, ww, pi, pj, *ARGS)  # noqa: E731
    got = jax.jit(jax.grad(lambda *a: loss(kernel, *a), argnums=(0, 1, 2)))(x, dx, w)
    want = jax.jit(jax.grad(lambda *a: loss(plain, *a), argnums=(0, 1, 2)))(x, dx, w)
    for g, r, floor in zip(got, want, (1e-3, 1e-3, 1e-9)):  # inverse masses ~1e3 1/kg: small gradients
        assert float(jnp.abs(r).max()) > floor
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), rtol=1e-5, atol=1e-5 * float(jnp.abs(r).max()))


def test_the_kernel_pass_lowers_to_triton_with_scenes_as_grid(monkeypatch):
    """What a GPU compiles: one Triton call for the pass (beside the sweep's) inside the substep
    loop, its grid the B scenes."""
    monkeypatch.setattr(pair_kernel.jax, "default_backend", lambda: "gpu")
    model, x, dx, w, nl = _crumpled_pairs(0)
    pi, pj, count, _ = xpbd.pair_list(nl, 700)
    batch = lambda a: jnp.stack([a] * 3)  # noqa: E731
    fn = jax.vmap(lambda *a: pair_kernel.solve(*a, *ARGS))
    text = jax.jit(fn).trace(*map(batch, (x, dx, w, pi, pj, count))).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("xla.gpu.triton") == 1
    assert "grid_x = 3 : i32, grid_y = 1 : i32, grid_z = 1" in text
