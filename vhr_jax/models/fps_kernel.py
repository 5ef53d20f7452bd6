"""Farthest point sampling as one Pallas kernel program per cloud.

``pointnet2.farthest_point_sampling`` runs its picks as a ``lax.fori_loop``: on a GPU every
pick is a loop trip of a few kernels (5-7 us on an H100 whatever the cloud size), so 1,024
picks cost 5-7 ms, most of a PointNet++ forward pass. Here one program holds the cloud
and the running minimum distances in registers for all picks: a pick is an O(N) update and
one block reduction over (distance, index) pairs (``argmax``: the largest distance, the lowest
index among ties), with the picked point's coordinates read back as three scalar loads. The
``two_pass`` reduction (the largest distance, then the lowest index that has it: two
reductions, two barriers per pick) is kept for comparison. Under ``jax.vmap`` the clouds are
the kernel's grid.

The picks equal the loop's (same distances, same tie rule: the lowest index); the start pick
is computed outside, by the same rule. On a GPU it compiles through Pallas' Triton backend,
elsewhere it runs in Pallas' interpret mode (what the tests compare).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt


def padded_size(n: int) -> int:
    """The kernel's block: the next power of two >= n (at least 16)."""
    return max(16, 1 << max(n - 1, 0).bit_length())


#: Per-pick reductions: ``argmax`` (one pass over (value, index) pairs) or ``two_pass``.
REDUCTIONS = ("argmax", "two_pass")


def _kernel(count: int, reduction: str):
    def kernel(x_ref, valid_ref, first_ref, idx_ref):
        n = valid_ref.shape[0]
        xs, ys, zs = x_ref[0, :], x_ref[1, :], x_ref[2, :]
        index = jnp.arange(n, dtype=jnp.int32)
        min_d = jnp.where(valid_ref[:] != 0, jnp.inf, -jnp.inf).astype(xs.dtype)

        def pick(i, carry):
            min_d, current = carry
            idx_ref[pl.ds(i, 1)] = jnp.full((1,), current, jnp.int32)
            cx, cy, cz = x_ref[0, current], x_ref[1, current], x_ref[2, current]
            d = (xs - cx) ** 2 + (ys - cy) ** 2 + (zs - cz) ** 2
            min_d = jnp.where(index == current, -jnp.inf, jnp.minimum(min_d, d))
            if reduction == "argmax":
                return min_d, jnp.argmax(min_d).astype(jnp.int32)
            best = jnp.max(min_d)
            return min_d, jnp.min(jnp.where(min_d == best, index, n)).astype(jnp.int32)

        jax.lax.fori_loop(0, count, pick, (min_d, first_ref[0]))

    return kernel


def sample(x: jax.Array, valid: jax.Array, first: jax.Array, count: int, *, num_warps: int | None = None,
           reduction: str = "argmax", interpret: bool | None = None) -> jax.Array:
    """`count` farthest-point picks of one cloud, starting at `first`.

    Args:
      x: (3, N) positions (invalid points anywhere; they are never picked).
      valid: (N,) bool.
      first: () int32 index of the first pick.
      count: picks (static).
      num_warps: GPU warps of the program (default: N / 256, within 4..16).
      reduction: ``"argmax"`` or ``"two_pass"`` (:data:`REDUCTIONS`; the same picks).
      interpret: run as XLA ops (default: unless the default backend is a GPU).

    Returns (count,) int32 picks; after the valid points run out the picks are arbitrary
    (the caller masks them).
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    n = x.shape[1]
    n_pad = padded_size(n)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    xp = jnp.pad(x, ((0, 0), (0, n_pad - n)))
    vp = jnp.pad(valid.astype(jnp.int32), (0, n_pad - n))
    count_pad = padded_size(count)
    warps = num_warps or min(16, max(4, n_pad // 256))
    extra = {} if interpret else {"compiler_params": plt.CompilerParams(num_warps=warps, num_stages=1)}
    out = pl.pallas_call(
        _kernel(count, reduction),
        out_shape=jax.ShapeDtypeStruct((count_pad,), jnp.int32),
        interpret=interpret,
        name="farthest_point_sampling",
        **extra,
    )(xp, vp, jnp.reshape(first, (1,)).astype(jnp.int32))
    return out[:count]
