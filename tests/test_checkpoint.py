"""Tests of vhr_jax.checkpoint: bitwise round trips, retention, and RELIABILITY row 8 faults."""

import gc
import inspect
import json
import os
import shutil
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from vhr_jax.checkpoint import (
    BEST_FILE,
    META_ITEM,
    REJECTED_DIR,
    STATE_ITEM,
    TMP_SUFFIX,
    CheckpointError,
    Checkpoints,
    CheckpointWarning,
    ConfigMismatchError,
)

#: Seconds given to TensorStore's I/O threads to release abandoned reads before the final gc.
ABANDONED_READS_GRACE_S = 0.2

CONFIG = "1a2b3c"
OTHER_CONFIG = "4d5e6f"
#: Steps of the three-checkpoint fixture; NEWEST is the one the faults hit.
FIXTURE_STEPS = (10, 20, 30)
NEWEST = FIXTURE_STEPS[-1]
PREVIOUS = FIXTURE_STEPS[-2]


@struct.dataclass
class Counters:
    """A record with an array field and a static (not stored) field."""

    seen: jax.Array
    label: str = struct.field(pytree_node=False, default="train")


def make_state(step, seed=0):
    """A tiny training state whose largest leaf is incompressible (random float32)."""
    rng = np.random.default_rng(seed + step)
    params = {
        "dense": {"w": jnp.asarray(rng.standard_normal((32, 48)), jnp.float32), "b": jnp.zeros(48)},
        "out": {"w": jnp.asarray(rng.standard_normal((48, 3)), jnp.float32)},
    }
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = tx.update(grads, opt_state, params)  # non-zero moments, count = 1
    return {
        "params": params,
        "opt_state": opt_state,
        "key": jax.random.key_data(jax.random.key(seed + step)),
        "step": jnp.int32(step),
        "epoch": step // 10,
        "counters": Counters(seen=jnp.arange(4, dtype=jnp.int32) + step),
    }


def abstract(state):
    """Target pytree: ShapeDtypeStructs for arrays, other leaves (Python ints) as they are."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if isinstance(x, jax.Array) else x, state)


def assert_bitwise_equal(restored, expected):
    assert jax.tree.structure(restored) == jax.tree.structure(expected)
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(expected)):
        if isinstance(want, jax.Array):
            assert isinstance(got, jax.Array)
        else:
            assert type(got) is type(want)
        got, want = np.asarray(got), np.asarray(want)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert got.tobytes() == want.tobytes()


def checkpoint_warnings(record):
    return [str(w.message) for w in record if issubclass(w.category, CheckpointWarning)]


def data_files(step_dir):
    """Every file of the orbax array store of one step, largest first."""
    files = [p for p in (step_dir / STATE_ITEM).rglob("*") if p.is_file()]
    return sorted(files, key=lambda p: p.stat().st_size, reverse=True)


@pytest.fixture(scope="module", autouse=True)
def quiet_abandoned_orbax_reads():
    """Drops the unraisable-exception reports of orbax's abandoned array reads, and only those.

    A failed orbax restore closes its event loop with the other arrays' read tasks still
    pending (orbax 0.12.13). Later, at arbitrary moments, TensorStore's completions hit the
    closed loop ("Event loop is closed"), and the garbage-collected reads' GeneratorExit is
    turned into an Exception by orbax's `except BaseException`; Python reports both as
    unraisable, the latter with a page-long TensorStore spec. Noise, not a fault under test.
    """
    previous = sys.unraisablehook

    def is_abandoned_read(unraisable):
        error, source = unraisable.exc_value, unraisable.object
        if isinstance(error, RuntimeError) and str(error) == "Event loop is closed":
            return True
        return (
            inspect.iscoroutine(source)
            and source.__name__ == "_read_array_index_and_device_put"
            and isinstance(getattr(error, "__cause__", None), GeneratorExit)
        )

    sys.unraisablehook = lambda unraisable: None if is_abandoned_read(unraisable) else previous(unraisable)
    yield
    time.sleep(ABANDONED_READS_GRACE_S)
    gc.collect()
    sys.unraisablehook = previous


@pytest.fixture(scope="module")
def three_checkpoints(tmp_path_factory):
    """A directory with committed steps 10, 20, 30 (val_loss falling), written once per module."""
    directory = tmp_path_factory.mktemp("three") / "ckpt"
    with Checkpoints(directory=directory, config_hash=CONFIG, keep=len(FIXTURE_STEPS)) as ckpt:
        for i, step in enumerate(FIXTURE_STEPS):
            ckpt.save(step, make_state(step), metrics={"val_loss": 1.0 - 0.1 * i})
        assert ckpt.steps() == list(FIXTURE_STEPS)
    return directory


@pytest.fixture
def run_dir(three_checkpoints, tmp_path):
    """A private copy of the three-checkpoint directory for a test to damage."""
    directory = tmp_path / "ckpt"
    shutil.copytree(three_checkpoints, directory)
    return directory


def open_run(directory, **kwargs):
    return Checkpoints(directory=directory, config_hash=kwargs.pop("config_hash", CONFIG), keep=3, **kwargs)


# Round trips -------------------------------------------------------------------------------------


@pytest.mark.parametrize("async_save", [False, True])
def test_round_trip_is_bitwise_and_keeps_types(tmp_path, async_save):
    state = make_state(7)
    with Checkpoints(directory=tmp_path, config_hash=CONFIG, async_save=async_save) as ckpt:
        ckpt.save(7, state, metrics={"val_loss": 0.25, "train_loss": 0.5})
        ckpt.wait()
        assert ckpt.steps() == [7]
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        step, restored = ckpt.restore_latest(abstract(state))
    assert step == 7
    assert_bitwise_equal(restored, state)
    adam_state = restored["opt_state"][0]
    assert isinstance(restored["opt_state"], tuple) and isinstance(adam_state, optax.ScaleByAdamState)
    assert isinstance(restored["counters"], Counters) and restored["counters"].label == "train"
    assert type(restored["epoch"]) is int
    # The restored optimiser state is usable as is: one more update matches the original's.
    tx = optax.adam(1e-3)
    grads = jax.tree.map(jnp.ones_like, state["params"])
    assert_bitwise_equal(tx.update(grads, restored["opt_state"])[0], tx.update(grads, state["opt_state"])[0])


def test_restore_against_concrete_target_and_typed_key(tmp_path):
    state = {"w": jnp.linspace(0.0, 1.0, 12).reshape(3, 4), "key": jax.random.key(3)}
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        ckpt.save(1, state, metrics={})
        target = {"w": jnp.zeros((3, 4)), "key": jax.random.key(0)}
        restored = ckpt.restore(1, target)
    assert np.array_equal(restored["w"], state["w"])
    assert np.array_equal(jax.random.key_data(restored["key"]), jax.random.key_data(state["key"]))


def test_restored_arrays_do_not_recompile_jit(tmp_path):
    """Orbax restores committed arrays; unless the target asks for a placement we return them
    uncommitted, like fresh ones, so a jitted function compiles once for live and restored params."""
    state = make_state(3)
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        ckpt.save(3, state, metrics={})
        restored = ckpt.restore(3, abstract(state))
        device = jax.devices()[0]
        placed_target = {"w": jax.ShapeDtypeStruct((32, 48), jnp.float32, sharding=jax.sharding.SingleDeviceSharding(device))}
        ckpt.save(4, {"w": state["params"]["dense"]["w"]}, metrics={})
        placed = ckpt.restore(4, placed_target)
    assert not any(leaf.committed for leaf in jax.tree.leaves(restored["params"]))
    assert placed["w"].committed  # an explicit placement is kept
    total = jax.jit(lambda params: sum(jnp.sum(leaf) for leaf in jax.tree.leaves(params)))
    assert total(state["params"]) == total(restored["params"])
    assert total._cache_size() == 1


def test_dtype_cast_on_restore_warns_that_checksum_is_skipped(tmp_path):
    state = {"w": jnp.linspace(0.0, 1.0, 12, dtype=jnp.float32)}
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        ckpt.save(1, state, metrics={"val_loss": float("nan")})
        assert ckpt.best_step() is None  # NaN is never best
        with pytest.warns(CheckpointWarning, match="checksum not verified"):
            restored = ckpt.restore(1, {"w": jax.ShapeDtypeStruct((12,), jnp.bfloat16)})
    assert restored["w"].dtype == jnp.bfloat16
    assert np.array_equal(restored["w"], state["w"].astype(jnp.bfloat16))


def test_tampered_checksum_is_detected(tmp_path):
    """The checksum check itself, independent of what the storage layer detects."""
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        ckpt.save(1, {"w": jnp.ones(3)}, metrics={})
    meta_file = tmp_path / "1" / META_ITEM / "metadata"
    record = json.loads(meta_file.read_text())
    record["sha256"] = "0" * 64
    meta_file.write_text(json.dumps(record))
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        with pytest.raises(CheckpointError, match="step 1 .*checksum mismatch"):
            ckpt.restore(1, {"w": jax.ShapeDtypeStruct((3,), jnp.float32)})


def test_metadata_record(tmp_path):
    with Checkpoints(directory=tmp_path, config_hash=CONFIG) as ckpt:
        ckpt.save(5, make_state(5), metrics={"val_loss": jnp.float32(0.5), "train_loss": 2})
        record = ckpt.metadata(5)
    assert record["step"] == 5 and record["config_hash"] == CONFIG
    assert record["metrics"] == {"val_loss": 0.5, "train_loss": 2.0}
    assert len(record["sha256"]) == 64 and int(record["sha256"], 16) >= 0
    assert len(record["leaves"]) == len(jax.tree.leaves(make_state(5)))
    assert ["int32", []] in record["leaves"] and ["uint32", [2]] in record["leaves"]  # step, key
    # The record lives inside the step folder, next to the array store, in the same commit.
    assert (tmp_path / "5" / META_ITEM).is_dir() and (tmp_path / "5" / STATE_ITEM).is_dir()


# Retention ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("async_save", [False, True])
def test_keeps_latest_two_and_best(tmp_path, async_save):
    val_losses = {10: 0.5, 20: 0.1, 30: 0.3, 40: 0.4, 50: 0.6}
    with Checkpoints(directory=tmp_path, config_hash=CONFIG, keep=2, async_save=async_save) as ckpt:
        for step, loss in val_losses.items():
            ckpt.save(step, make_state(step), metrics={"val_loss": loss})
        ckpt.wait()
        assert ckpt.steps() == [20, 40, 50]
        assert ckpt.best_step() == 20 and ckpt.latest_step() == 50
        # A step without val_loss is never best; the best survives falling out of the window.
        ckpt.save(60, make_state(60), metrics={"train_loss": 0.0})
        ckpt.wait()  # async: retention runs once the save has committed
        assert ckpt.steps() == [20, 50, 60] and ckpt.best_step() == 20
    assert json.loads((tmp_path / BEST_FILE).read_text()) == {"step": 20, "val_loss": 0.1}
    assert not [p.name for p in tmp_path.iterdir() if TMP_SUFFIX in p.name or p.name.endswith(".deleting")]


def test_best_is_rebuilt_from_records_when_best_file_is_lost(run_dir):
    (run_dir / BEST_FILE).unlink()
    with open_run(run_dir) as ckpt:
        assert ckpt.best_step() == NEWEST
    assert json.loads((run_dir / BEST_FILE).read_text())["step"] == NEWEST


# RELIABILITY row 8: corrupt or partial checkpoints --------------------------------------------------


def truncate_largest(step_dir):
    largest = data_files(step_dir)[0]
    os.truncate(largest, largest.stat().st_size // 2)


def zero_largest(step_dir):
    os.truncate(data_files(step_dir)[0], 0)


def delete_metadata(step_dir):
    shutil.rmtree(step_dir / META_ITEM)


def flip_bytes(step_dir):
    """Same-size corruption in the middle of the largest data file (random float32 payload)."""
    largest = data_files(step_dir)[0]
    data = bytearray(largest.read_bytes())
    middle = len(data) // 2
    data[middle] ^= 0xFF
    data[middle + 1] ^= 0x10
    largest.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "corrupt, reason",
    [
        (truncate_largest, "OUT_OF_RANGE|does not restore"),
        (zero_largest, "does not restore"),
        (delete_metadata, "metadata unreadable"),
        # The storage layer restores this silently (no CRC on raw zstd blocks): only our
        # checksum catches it.
        (flip_bytes, "checksum mismatch"),
    ],
    ids=["truncated", "zero_bytes", "no_metadata", "flipped_bytes"],
)
def test_restore_latest_skips_a_bad_newest_step(run_dir, corrupt, reason):
    corrupt(run_dir / str(NEWEST))
    with open_run(run_dir) as ckpt:
        assert ckpt.steps() == list(FIXTURE_STEPS)  # the damage is invisible until restore
        with pytest.warns(CheckpointWarning, match=f"step {NEWEST} .*({reason})") as record:
            step, state = ckpt.restore_latest(abstract(make_state(0)))
    assert step == PREVIOUS
    assert_bitwise_equal(state, make_state(PREVIOUS))
    assert len(checkpoint_warnings(record)) == 1


def test_tmp_dir_of_a_killed_save_is_removed_and_never_offered(run_dir):
    killed = run_dir / f"{NEWEST + 10}{TMP_SUFFIX}"
    shutil.copytree(run_dir / str(NEWEST), killed)
    truncate_largest(killed)
    with pytest.warns(CheckpointWarning, match=f"{killed.name}.*interrupted save"):
        ckpt = open_run(run_dir)
    assert not killed.exists()
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        step, state = ckpt.restore_latest(abstract(make_state(0)))
    ckpt.close()
    assert step == NEWEST and not checkpoint_warnings(record)
    assert_bitwise_equal(state, make_state(NEWEST))


def test_all_bad_raises_listing_every_step(run_dir):
    for step in FIXTURE_STEPS:
        truncate_largest(run_dir / str(step))
    delete_metadata(run_dir / str(FIXTURE_STEPS[0]))
    with open_run(run_dir) as ckpt, pytest.warns(CheckpointWarning) as record:
        with pytest.raises(CheckpointError, match="no checkpoint .* restores") as error:
            ckpt.restore_latest(abstract(make_state(0)))
    for step in FIXTURE_STEPS:
        assert f"checkpoint step {step} " in str(error.value)
    assert "metadata unreadable" in str(error.value) and "OUT_OF_RANGE" in str(error.value)
    assert len(checkpoint_warnings(record)) == len(FIXTURE_STEPS)


def test_empty_directory_restores_none(tmp_path):
    with Checkpoints(directory=tmp_path / "new", config_hash=CONFIG) as ckpt:
        assert ckpt.restore_latest(abstract(make_state(0))) is None
        assert ckpt.steps() == [] and ckpt.latest_step() is None and ckpt.best_step() is None


def test_resume_after_fallback_replaces_the_bad_step(run_dir):
    flip_bytes(run_dir / str(NEWEST))
    with open_run(run_dir) as ckpt:
        with pytest.warns(CheckpointWarning):
            step, _ = ckpt.restore_latest(abstract(make_state(0)))
        assert step == PREVIOUS
        with pytest.raises(CheckpointError, match=f"committed step\\(s\\) \\[{PREVIOUS}\\]"):
            ckpt.save(PREVIOUS, make_state(PREVIOUS), metrics={})
        with pytest.warns(CheckpointWarning, match=f"step {NEWEST} .*superseded.*{REJECTED_DIR}"):
            ckpt.save(NEWEST, make_state(NEWEST, seed=1), metrics={"val_loss": 2.0})
        assert ckpt.steps() == list(FIXTURE_STEPS)
        assert ckpt.best_step() == PREVIOUS  # the rejected step was the best; the rest decide
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            step, state = ckpt.restore_latest(abstract(make_state(0)))
    assert step == NEWEST and not checkpoint_warnings(record)
    assert_bitwise_equal(state, make_state(NEWEST, seed=1))
    assert (run_dir / REJECTED_DIR / str(NEWEST) / STATE_ITEM).is_dir()


def test_discard_after_lets_a_second_store_follow_a_resume(run_dir):
    """A kill between two stores' saves leaves one ahead; discarding makes the next save legal."""
    first = FIXTURE_STEPS[0]
    with open_run(run_dir) as ckpt:
        assert ckpt.best_step() == NEWEST
        assert ckpt.discard_after(first) == [PREVIOUS, NEWEST]
        assert ckpt.steps() == [first] and ckpt.best_step() == first
        ckpt.save(PREVIOUS, make_state(PREVIOUS, seed=2), metrics={"val_loss": 0.0})
        assert ckpt.steps() == [first, PREVIOUS] and ckpt.best_step() == PREVIOUS
        step, state = ckpt.restore_latest(abstract(make_state(0)))
    assert step == PREVIOUS
    assert_bitwise_equal(state, make_state(PREVIOUS, seed=2))


# Config and target mismatches --------------------------------------------------------------------


def test_config_hash_mismatch_raises_naming_both(run_dir):
    with open_run(run_dir, config_hash=OTHER_CONFIG) as ckpt:
        with pytest.raises(ConfigMismatchError, match=f"step {NEWEST} .*config {CONFIG}.*{OTHER_CONFIG}.*allow_config_change"):
            ckpt.restore_latest(abstract(make_state(0)))
    assert issubclass(ConfigMismatchError, CheckpointError) and issubclass(CheckpointError, RuntimeError)


def test_allow_config_change_warns_and_restores(run_dir):
    with open_run(run_dir, config_hash=OTHER_CONFIG, allow_config_change=True) as ckpt:
        with pytest.warns(CheckpointWarning, match=f"config {CONFIG}.*{OTHER_CONFIG}"):
            step, state = ckpt.restore_latest(abstract(make_state(0)))
    assert step == NEWEST
    assert_bitwise_equal(state, make_state(NEWEST))


def test_shape_mismatch_quotes_orbax(run_dir):
    wrong = abstract(make_state(0))
    wrong["params"]["dense"]["w"] = jax.ShapeDtypeStruct((33, 48), jnp.float32)
    with open_run(run_dir) as ckpt:
        with pytest.raises(CheckpointError, match=f"step {PREVIOUS} .*Requested shape: \\(33, 48\\) is not compatible"):
            ckpt.restore(PREVIOUS, wrong)
        with pytest.warns(CheckpointWarning), pytest.raises(CheckpointError, match="not compatible with the stored shape"):
            ckpt.restore_latest(wrong)


def test_constructor_validates():
    with pytest.raises(ValueError, match="keep"):
        Checkpoints(directory="unused", config_hash=CONFIG, keep=0)
    with pytest.raises(ValueError, match="config_hash"):
        Checkpoints(directory="unused", config_hash="not-hex")
