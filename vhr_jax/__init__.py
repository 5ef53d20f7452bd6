"""vhr_jax: visual haptic reasoning in JAX -- cloth contact forces from point clouds."""

import os as _os

__version__ = "0.1.0"

#: The flag added with ``VHR_JAX_GPU_AUTOTUNE=0``: XLA's GPU autotuner off.
GPU_AUTOTUNE_FLAG = "--xla_gpu_autotune_level=0"
#: The flag added by default (``VHR_JAX_GPU_AUTOTUNE`` unset or ``gemm``): GEMMs autotuned, fusions not.
GPU_FUSION_AUTOTUNE_FLAG = "--xla_gpu_experimental_enable_fusion_autotuner=false"
#: This environment variable picks XLA's GPU autotuning: ``gemm`` (the default), ``0`` (off) or ``1`` (all on).
GPU_AUTOTUNE_ENV = "VHR_JAX_GPU_AUTOTUNE"


def gpu_xla_flags(environ=_os.environ) -> str | None:
    """Turns XLA's GPU fusion autotuner off in `environ` unless the user chose an autotune level.

    XLA's autotuner has two parts. The GEMM autotuner picks a tiling per matrix product; the fusion
    autotuner compiles reductions and transposes with both XLA's and Triton's emitters to pick one.
    On the batched observation program (256 scenes of rays, triangles and voxels) the latter spent
    more than 200 s on one reduction fusion without finishing (H100, jax 0.11.2), where the same
    program without autotuning compiled in 2.6 s. So by default (``VHR_JAX_GPU_AUTOTUNE`` unset or
    ``gemm``) only the fusion autotuner is turned off: in the paper preset's training streams on an
    H100 (``experiments/RESULTS.md``, "XLA's GEMM autotuner on by default") generation compiled as
    fast as with all autotuning off (19-21 s) at the same frames/s, and training ran 1.5-2x faster
    (dressing GNS in bfloat16 1.78x, PointNet++ 1.81x, the MLP 1.62x, bathing and primitive-shapes
    GNS in float32 1.52-1.54x), its programs compiling in 6-42 s. ``VHR_JAX_GPU_AUTOTUNE=0`` turns
    all autotuning off, ``=1`` leaves XLA's default (everything on). XLA reads ``XLA_FLAGS`` when
    JAX first starts a backend, so this runs on ``import vhr_jax``; it does nothing to a backend that
    already runs or to an ``XLA_FLAGS`` that already names the flag it would set (or, for the
    default, ``xla_gpu_autotune_level``). The flags are ignored off the GPU.

    Returns:
      The flag added, or None.
    """
    flags = environ.get("XLA_FLAGS", "")
    choice = environ.get(GPU_AUTOTUNE_ENV)
    if "xla_gpu_autotune_level" in flags or choice == "1":
        return None
    if choice in (None, "", "gemm"):
        if "xla_gpu_experimental_enable_fusion_autotuner" in flags:
            return None
        environ["XLA_FLAGS"] = f"{flags} {GPU_FUSION_AUTOTUNE_FLAG}".strip()
        return GPU_FUSION_AUTOTUNE_FLAG
    if choice != "0":
        raise ValueError(f"{GPU_AUTOTUNE_ENV} must be gemm, 0 or 1, got {choice!r}")
    environ["XLA_FLAGS"] = f"{flags} {GPU_AUTOTUNE_FLAG}".strip()
    return GPU_AUTOTUNE_FLAG


gpu_xla_flags()
