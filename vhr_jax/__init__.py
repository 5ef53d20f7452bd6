"""vhr_jax: visual haptic reasoning in JAX -- cloth contact forces from point clouds."""

import os as _os

__version__ = "0.1.0"

#: XLA flag added to ``XLA_FLAGS`` on import (see ``gpu_xla_flags``).
GPU_AUTOTUNE_FLAG = "--xla_gpu_autotune_level=0"
#: The flag added instead with ``VHR_JAX_GPU_AUTOTUNE=gemm``: GEMMs autotuned, fusions not.
GPU_FUSION_AUTOTUNE_FLAG = "--xla_gpu_experimental_enable_fusion_autotuner=false"
#: This environment variable set to 1 keeps XLA's GPU autotuner on; set to ``gemm``, only its GEMM part.
GPU_AUTOTUNE_ENV = "VHR_JAX_GPU_AUTOTUNE"


def gpu_xla_flags(environ=_os.environ) -> str | None:
    """Turns XLA's GPU autotuner off in `environ` unless the user chose an autotune level.

    The autotuner compiles every candidate configuration of a fusion. On the batched
    observation program (256 scenes of rays, triangles and voxels) it spent more than 200 s on
    one reduction fusion without finishing (H100, jax 0.11.2), where the same program without
    it compiled in 2.6 s and ran at 10,400 dressing frames/s. XLA reads ``XLA_FLAGS`` when JAX
    first starts a backend, so this runs on ``import vhr_jax``; it does nothing to a backend
    that already runs, to an ``XLA_FLAGS`` that names ``xla_gpu_autotune_level``, or with
    ``VHR_JAX_GPU_AUTOTUNE=1``. With ``VHR_JAX_GPU_AUTOTUNE=gemm`` it turns off only the fusion
    autotuner (which picks between XLA's and Triton's emitters for reductions and transposes,
    the culprit of those compiles), keeping GEMM autotuning, which makes the GNS 2-3x faster
    (``experiments/RESULTS.md``): in a dressing training stream with a bfloat16 GNS on an H100
    the simulator compiled as fast as with autotuning off and training ran 1.78x faster. The
    flags are ignored off the GPU.

    Returns:
      The flag added, or None.
    """
    flags = environ.get("XLA_FLAGS", "")
    choice = environ.get(GPU_AUTOTUNE_ENV)
    if "xla_gpu_autotune_level" in flags or choice == "1":
        return None
    if choice == "gemm":
        if "xla_gpu_experimental_enable_fusion_autotuner" in flags:
            return None
        environ["XLA_FLAGS"] = f"{flags} {GPU_FUSION_AUTOTUNE_FLAG}".strip()
        return GPU_FUSION_AUTOTUNE_FLAG
    if choice not in (None, "", "0"):
        raise ValueError(f"{GPU_AUTOTUNE_ENV} must be 0, 1 or gemm, got {choice!r}")
    environ["XLA_FLAGS"] = f"{flags} {GPU_AUTOTUNE_FLAG}".strip()
    return GPU_AUTOTUNE_FLAG


gpu_xla_flags()
