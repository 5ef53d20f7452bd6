"""The GPU autotuner switch applied on import."""

import vhr_jax


def test_by_default_only_the_fusion_autotuner_is_turned_off_once():
    for env in ({"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"},
                {vhr_jax.GPU_AUTOTUNE_ENV: "gemm", "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"},
                {vhr_jax.GPU_AUTOTUNE_ENV: "", "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}):
        assert vhr_jax.gpu_xla_flags(env) == vhr_jax.GPU_FUSION_AUTOTUNE_FLAG
        assert env["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_gpu_experimental_enable_fusion_autotuner=false"
        assert "autotune_level" not in env["XLA_FLAGS"]  # the GEMM autotuner stays on
        assert vhr_jax.gpu_xla_flags(env) is None and env["XLA_FLAGS"].count("fusion_autotuner") == 1  # not twice
    empty = {}
    assert vhr_jax.gpu_xla_flags(empty) == vhr_jax.GPU_FUSION_AUTOTUNE_FLAG
    assert empty["XLA_FLAGS"] == vhr_jax.GPU_FUSION_AUTOTUNE_FLAG


def test_the_users_choice_is_respected():
    mine = {"XLA_FLAGS": "--xla_gpu_autotune_level=4"}
    assert vhr_jax.gpu_xla_flags(mine) is None and mine["XLA_FLAGS"] == "--xla_gpu_autotune_level=4"
    for choice in ("gemm", "0"):
        level = {vhr_jax.GPU_AUTOTUNE_ENV: choice, "XLA_FLAGS": "--xla_gpu_autotune_level=2"}
        assert vhr_jax.gpu_xla_flags(level) is None and level["XLA_FLAGS"] == "--xla_gpu_autotune_level=2"
    keep = {vhr_jax.GPU_AUTOTUNE_ENV: "1"}
    assert vhr_jax.gpu_xla_flags(keep) is None and "XLA_FLAGS" not in keep
    off = {vhr_jax.GPU_AUTOTUNE_ENV: "0", "XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert vhr_jax.gpu_xla_flags(off) == vhr_jax.GPU_AUTOTUNE_FLAG
    assert off["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_gpu_autotune_level=0"
    assert vhr_jax.gpu_xla_flags(off) is None and off["XLA_FLAGS"].count("autotune") == 1


def test_an_unknown_autotune_choice_is_named():
    import pytest

    with pytest.raises(ValueError, match="VHR_JAX_GPU_AUTOTUNE must be gemm, 0 or 1, got 'yes'"):
        vhr_jax.gpu_xla_flags({vhr_jax.GPU_AUTOTUNE_ENV: "yes"})


def test_the_gemm_flag_is_one_xla_knows():
    """XLA aborts the process on an unknown XLA_FLAGS entry: start one with the flag."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS=vhr_jax.GPU_FUSION_AUTOTUNE_FLAG, JAX_PLATFORMS="cpu")
    env.pop(vhr_jax.GPU_AUTOTUNE_ENV, None)
    out = subprocess.run([sys.executable, "-c", "import jax.numpy as jnp; print(float(jnp.ones(2).sum()))"],
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-500:]
    assert out.stdout.strip() == "2.0"
