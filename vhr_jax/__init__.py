"""vhr_jax: visual haptic reasoning in JAX -- cloth contact forces from point clouds."""

__version__ = "0.1.0"
