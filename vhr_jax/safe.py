"""Gradient-safe norms, divisions and square roots (finite values and gradients at zero), and
the matmul precision of geometry."""

import jax
import jax.numpy as jnp

#: Precision of every dot, einsum and matmul of the simulator's, the camera's and the scenes'
#: geometry. By default XLA computes a float32 dot on a recent NVIDIA GPU with TF32 (a 10-bit
#: mantissa, relative error about 5e-4: 0.4 mm on a coordinate of 0.8 m, more than the
#: micrometre corrections contact forces come from); the CPU computes full float32 either way.
#: The learned models keep the default.
EXACT = jax.lax.Precision.HIGHEST

#: Squared-length floor below which a vector counts as zero [m^2]; far below any physical length.
TINY_SQ = 1e-20


def safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is 0 (not NaN) at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > TINY_SQ
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_normalize(x, axis=-1, fallback=None):
    """x / |x|; where |x| is ~0 returns `fallback` (default: zeros) with finite gradients."""
    sq = jnp.sum(x * x, axis=axis, keepdims=True)
    nonzero = sq > TINY_SQ
    unit = x / jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    if fallback is None:
        fallback = jnp.zeros_like(x)
    return jnp.where(nonzero, unit, fallback)


def safe_div(num, den, fallback=0.0):
    """num / den, `fallback` where den == 0, with finite gradients."""
    nonzero = den != 0
    return jnp.where(nonzero, num / jnp.where(nonzero, den, 1.0), fallback)


def safe_sqrt(x):
    """sqrt(max(x, 0)) with a zero (not infinite) gradient at 0."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_atan2(y, x):
    """atan2(y, x) with finite gradients at (0, 0), where it returns 0."""
    nonzero = (x * x + y * y) > TINY_SQ
    return jnp.where(nonzero, jnp.arctan2(jnp.where(nonzero, y, 0.0), jnp.where(nonzero, x, 1.0)), 0.0)
