"""vhr_jax: visual haptic reasoning in JAX -- cloth contact forces from point clouds."""

import os as _os

__version__ = "0.1.0"

#: XLA flag added to ``XLA_FLAGS`` on import (see ``gpu_xla_flags``).
GPU_AUTOTUNE_FLAG = "--xla_gpu_autotune_level=0"
#: Set this environment variable to 1 to keep XLA's GPU autotuner on.
GPU_AUTOTUNE_ENV = "VHR_JAX_GPU_AUTOTUNE"


def gpu_xla_flags(environ=_os.environ) -> str | None:
    """Turns XLA's GPU autotuner off in `environ` unless the user chose an autotune level.

    The autotuner compiles every candidate configuration of a fusion. On the batched
    observation program (256 scenes of rays, triangles and voxels) it spent more than 200 s on
    one reduction fusion without finishing (H100, jax 0.11.2), where the same program without
    it compiled in 2.6 s and ran at 10,400 dressing frames/s. XLA reads ``XLA_FLAGS`` when JAX
    first starts a backend, so this runs on ``import vhr_jax``; it does nothing to a backend
    that already runs, to an ``XLA_FLAGS`` that names ``xla_gpu_autotune_level``, or with
    ``VHR_JAX_GPU_AUTOTUNE=1``. The flag is ignored off the GPU.

    Returns:
      The flag added, or None.
    """
    flags = environ.get("XLA_FLAGS", "")
    if "xla_gpu_autotune_level" in flags or environ.get(GPU_AUTOTUNE_ENV) == "1":
        return None
    environ["XLA_FLAGS"] = f"{flags} {GPU_AUTOTUNE_FLAG}".strip()
    return GPU_AUTOTUNE_FLAG


gpu_xla_flags()
