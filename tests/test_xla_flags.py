"""The GPU autotuner switch applied on import."""

import vhr_jax


def test_autotune_flag_is_added_once_and_respects_the_users_choice():
    env = {"XLA_FLAGS": "--xla_cpu_enable_fast_math=false"}
    assert vhr_jax.gpu_xla_flags(env) == vhr_jax.GPU_AUTOTUNE_FLAG
    assert env["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_gpu_autotune_level=0"
    assert vhr_jax.gpu_xla_flags(env) is None  # already there: not added twice
    assert env["XLA_FLAGS"].count("autotune") == 1
    mine = {"XLA_FLAGS": "--xla_gpu_autotune_level=4"}
    assert vhr_jax.gpu_xla_flags(mine) is None and mine["XLA_FLAGS"] == "--xla_gpu_autotune_level=4"
    keep = {vhr_jax.GPU_AUTOTUNE_ENV: "1"}
    assert vhr_jax.gpu_xla_flags(keep) is None and "XLA_FLAGS" not in keep
    empty = {}
    vhr_jax.gpu_xla_flags(empty)
    assert empty["XLA_FLAGS"] == vhr_jax.GPU_AUTOTUNE_FLAG
