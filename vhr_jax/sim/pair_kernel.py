"""Cloth self-collision over a frame's pair list as one Pallas kernel per scene.

The XLA form (``xpbd._solve_self_collision_pairs``) runs over every slot of the pair list each
substep: gathers, the pair response and two scatters over ``pair_capacity`` slots (16,384 for
the gown), where a frame holds a few thousand pairs (the rest is padding). Here a scene's
program loops over the list's first ``count`` pairs only, in chunks: a first pass counts each
particle's touching pairs (atomic adds), a barrier, and a second pass computes each touching
pair's correction and adds it to both ends (atomic adds). The sums are the XLA form's, in
another order (float32 rounding apart, as the XLA scatter-add's atomics on a GPU). Under
``jax.vmap`` the scenes become the kernel's grid.

On a GPU the kernel is compiled through Pallas' Triton backend; elsewhere it runs in Pallas'
interpret mode, where the adds are scatter-adds over the whole array (the interpret mode's
atomic add keeps one of several adds to one element). Forward only: ``xpbd`` gives it the
XLA form's backward pass through a ``jax.custom_vjp``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from vhr_jax import safe
from vhr_jax.sim.gs_kernel import norm3

#: Pairs a program handles at once (a power of two).
CHUNK = 512


def _kernel(chunk: int, distance: float, mu_s: float, mu_k: float, interpret: bool):
    def add(ref, c, i, val, m, n):
        """ref[c, i] += val where m (c static, i a chunk of particle indices)."""
        if interpret:
            row = ref[c, :]
            ref[c, :] = row.at[jnp.where(m, i, n)].add(jnp.where(m, val, 0.0), mode="drop")
        else:
            plt.atomic_add(ref, (c, i), val, mask=m)

    def kernel(x0_ref, dx_ref, w_ref, pi_ref, pj_ref, count_ref, _n0_ref, _s0_ref, n_ref, s_ref):
        p = x0_ref.shape[0]
        count = jnp.minimum(count_ref[0], pi_ref.shape[0])
        trips = (count + chunk - 1) // chunk

        def geometry(t):
            sl = pl.ds(t * chunk, chunk)
            a, b = pi_ref[sl], pj_ref[sl]
            row = t * chunk + jax.lax.broadcasted_iota(jnp.int32, (chunk,), 0)
            valid = (a < p) & (b < p) & (row < count)
            a, b = jnp.where(valid, a, 0), jnp.where(valid, b, 0)
            rel = [dx_ref[a, c] - dx_ref[b, c] for c in range(3)]
            d0 = [x0_ref[a, c] - x0_ref[b, c] for c in range(3)]
            d = [d0[c] + rel[c] for c in range(3)]
            length = norm3(*d)
            c_end = length - distance
            c_start = norm3(*d0) - distance
            active = valid & (c_end < 0)
            return a, b, rel, d, length, c_end, c_start, active

        def count_pass(t, carry):
            a, b, *_, active = geometry(t)
            one = jnp.ones(a.shape, jnp.float32)
            add(n_ref, 0, a, one, active, p)
            add(n_ref, 0, b, one, active, p)
            return carry

        def solve_pass(t, carry):
            a, b, rel, d, length, c_end, c_start, active = geometry(t)
            scale = 1.0 / jnp.maximum(jnp.maximum(n_ref[0, a], n_ref[0, b]), 1.0)
            wa, wb = w_ref[a], w_ref[b]
            share_a = jnp.where(active, safe.safe_div(wa, wa + wb) * scale, 0.0)
            share_b = jnp.where(active, safe.safe_div(wb, wa + wb) * scale, 0.0)
            # The pair response (xpbd._pair_response), component by component.
            push = jnp.where(active, -c_end, 0.0)
            stale = jnp.minimum(jnp.maximum(-c_start, 0.0), push)
            n = [safe.safe_div(d[c], length) for c in range(3)]  # safe_normalize: 0 at |d| ~ 0
            along = rel[0] * n[0] + rel[1] * n[1] + rel[2] * n[2]
            slip = [rel[c] - along * n[c] for c in range(3)]
            slip_len = norm3(*slip)
            cancel = jnp.where(slip_len < mu_s * push, slip_len, jnp.minimum(mu_k * push, slip_len))
            ratio = safe.safe_div(cancel, slip_len)
            both = [(push - stale) * n[c] - ratio * slip[c] for c in range(3)] + [stale * n[c] for c in range(3)]
            for c in range(6):
                add(s_ref, c, a, share_a * both[c], active, p)
                add(s_ref, c, b, -share_b * both[c], active, p)
            return carry

        jax.lax.fori_loop(0, trips, count_pass, 0)
        if not interpret:
            plt.debug_barrier()  # every count before any share is read
        jax.lax.fori_loop(0, trips, solve_pass, 0)

    return kernel


def solve(x0, dx, w, pi, pj, count, distance: float, mu_s: float, mu_k: float, *, chunk: int = CHUNK,
          num_warps: int = 4, interpret: bool | None = None):
    """One self-collision pass over the pairs (pi, pj) of a pair list (``xpbd.pair_list``).

    Args:
      x0: (P, 3) substep-start positions; dx: (P, 3) displacements so far; w: (P,) inverse masses.
      pi, pj: (M,) int32 pair ends, the first `count` real, the rest the sentinel P.
      count: () int32 pairs in the list (may exceed M: the list holds M).
      distance: the self-collision distance [m]; mu_s, mu_k: static and kinetic friction.
      chunk: pairs handled at once (a power of two); num_warps: warps of a scene's program.
      interpret: run as XLA ops (default: unless the default backend is a GPU).

    Returns (velocity-changing correction (P, 3), stale-overlap shift (P, 3)), the sums of
    ``xpbd._solve_self_collision_pairs`` (which returns dx plus the first).
    """
    if chunk & (chunk - 1):
        raise ValueError(f"chunk must be a power of two, got {chunk}")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    p, m = x0.shape[0], pi.shape[0]
    pad = -m % chunk
    pi = jnp.pad(pi.astype(jnp.int32), (0, pad), constant_values=p)
    pj = jnp.pad(pj.astype(jnp.int32), (0, pad), constant_values=p)
    count = jnp.reshape(count, (1,)).astype(jnp.int32)
    n0 = jnp.zeros((1, p), jnp.float32)
    s0 = jnp.zeros((6, p), jnp.float32)
    extra = {} if interpret else {"compiler_params": plt.CompilerParams(num_warps=num_warps, num_stages=1)}
    _, summed = pl.pallas_call(
        _kernel(chunk, float(distance), float(mu_s), float(mu_k), interpret),
        out_shape=[jax.ShapeDtypeStruct(n0.shape, n0.dtype), jax.ShapeDtypeStruct(s0.shape, s0.dtype)],
        input_output_aliases={6: 0, 7: 1},
        interpret=interpret,
        name="xpbd_self_collision_pairs",
        **extra,
    )(x0, dx, w, pi, pj, count, n0, s0)
    return summed[:3].T, summed[3:].T
