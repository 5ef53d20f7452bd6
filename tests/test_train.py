"""The training loop: the whole smoke loop, one compile per config, resume after a kill, bad steps, bad input."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vhr_jax import cli
from vhr_jax import config as config_lib
from vhr_jax import train as train_lib
from vhr_jax.checkpoint import Checkpoints
from vhr_jax.models import gns
from vhr_jax.models.common import Target

REPO = Path(__file__).resolve().parents[1]

#: A tiny bathing run: 10 optimiser steps in chunks of 5, a checkpoint at every chunk.
TINY = ["data.max_frames=40", "data.envs=2", "data.resets_per_step=1", "data.buffer_frames=64",
        "data.min_buffer_frames=8", "data.generation_steps_per_chunk=1", "data.val_trajectories=1",
        "data.test_trajectories=1", "data.fit_trajectories=1", "data.eval_frame_stride=4",
        "model.gns.message_passing_steps=1", "model.gns.latent_size=16", "model.gns.hidden_size=16",
        "train.steps=10", "train.train_steps_per_chunk=5", "train.checkpoint_every=5", "train.batch_size=4",
        "train.progress=false"]


def tiny_config(eval_dir, *extra) -> config_lib.Config:
    return cli.apply_overrides(config_lib.preset("smoke", "bathing"), TINY + [f"data.eval_dir={eval_dir}", *extra])


@pytest.fixture(scope="module")
def eval_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("eval_sets")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, eval_dir):
    """One full tiny run (generate, train, checkpoint, evaluate) shared by the tests below."""
    run_dir = tmp_path_factory.mktemp("run") / "force"
    config = tiny_config(eval_dir)
    result = train_lib.train_and_evaluate(config, run_dir, log=lambda *_: None)
    return config, run_dir, result


def read_metrics(run_dir):
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def final_params(run_dir, config):
    trainer = train_lib.trainer_for(config)
    store = Checkpoints(directory=Path(run_dir) / train_lib.PARAMS_DIR, keep=2, config_hash=cli.config_hash(config))
    abstract = jax.eval_shape(trainer.model.init, jax.random.PRNGKey(0), trainer.example)
    return store.restore(store.latest_step(), abstract)


def test_whole_loop_trains_checkpoints_and_evaluates(uninterrupted):
    config, run_dir, result = uninterrupted
    assert result["step"] == 10
    saved = json.loads((run_dir / "config.json").read_text())
    assert cli.from_dict(config_lib.Config, saved["config"]) == config
    assert saved["hash"] == cli.config_hash(config)
    lines = read_metrics(run_dir)
    train_lines = [r for r in lines if "loss" in r]
    val_lines = [r for r in lines if "val_loss" in r]
    assert [r["step"] for r in train_lines] == [5, 10]
    assert [r["step"] for r in val_lines] == [5, 10]
    assert all(np.isfinite(r["loss"]) and r["finite_steps"] == 5 for r in train_lines)
    assert all(r["valid_frames"] > 0 and r["buffer_frames"] >= config.data.min_buffer_frames for r in train_lines)
    assert all(r["overflow_frames"] == 0 for r in train_lines)  # the smoke capacities hold every frame
    # Best by validation loss, and the evaluation scored the model and its baseline on the test split.
    best = min(val_lines, key=lambda r: r["val_loss"])
    assert result["best_step"] == best["step"] and result["val_loss"] == pytest.approx(best["val_loss"])
    record = json.loads((run_dir / "eval.json").read_text())
    assert set(record["splits"]) == {"validation", "test"}
    rows = record["splits"]["test"]
    assert set(rows) == {"GNN-S", "Constant", "Gripper distance"}
    ours, constant, near = rows["GNN-S"]["bathing"], rows["Constant"]["bathing"], rows["Gripper distance"]["bathing"]
    assert ours["contact_points"] == constant["contact_points"] == near["contact_points"] > 0
    assert all(np.isfinite(r["force_mae"]) for r in (ours, constant, near))
    assert "Force MAE" in record["markdown"]


def test_chunk_and_generation_compile_once(uninterrupted):
    config, _, _ = uninterrupted
    trainer = train_lib.trainer_for(config)
    assert trainer.chunk._cache_size() == 1
    assert trainer.generate._cache_size() == 1
    assert trainer.predict._cache_size() == 1


def test_resume_after_a_kill_matches_an_uninterrupted_run(uninterrupted, tmp_path, monkeypatch):
    """Killed after the step-5 checkpoint, then started again: same steps, same metrics, same bits."""
    config, reference_dir, _ = uninterrupted
    run_dir = tmp_path / "force"
    trainer = train_lib.trainer_for(config)
    real_chunk = trainer.chunk
    calls = {"n": 0}

    def dying_chunk(carry):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("killed")  # after the first chunk and its checkpoint
        return real_chunk(carry)

    monkeypatch.setattr(trainer, "chunk", dying_chunk)
    with pytest.raises(KeyboardInterrupt):
        train_lib.train_and_evaluate(config, run_dir, evaluate=False, log=lambda *_: None)
    monkeypatch.setattr(trainer, "chunk", real_chunk)
    store = Checkpoints(directory=run_dir / "checkpoints", keep=2, config_hash=cli.config_hash(config))
    assert store.steps() == [5]
    messages = []
    result = train_lib.train_and_evaluate(config, run_dir, evaluate=False, log=messages.append)
    assert result["step"] == 10
    assert any("resumed from step 5" in m for m in messages)
    ours = jax.tree.leaves(final_params(run_dir, config))
    reference = jax.tree.leaves(final_params(reference_dir, config))
    assert all(np.array_equal(a, b) for a, b in zip(ours, reference))
    lines, reference_lines = read_metrics(run_dir), read_metrics(reference_dir)
    strip = lambda r: {k: v for k, v in r.items() if k not in ("steps_per_s", "frames_per_s")}  # noqa: E731
    assert [strip(r) for r in lines] == [strip(r) for r in reference_lines]


def test_corrupt_newest_checkpoint_falls_back_to_the_previous_one(uninterrupted, tmp_path):
    config, reference_dir, _ = uninterrupted
    import shutil

    run_dir = tmp_path / "force"
    shutil.copytree(reference_dir, run_dir)
    # Cut the newest step's metadata: it no longer restores, step 5 does.
    newest = run_dir / "checkpoints" / "10"
    (newest / "meta" / "metadata").unlink()
    trainer = train_lib.trainer_for(config)
    store = Checkpoints(directory=run_dir / "checkpoints", keep=2, config_hash=cli.config_hash(config))
    abstract = jax.eval_shape(trainer.init, jax.random.PRNGKey(config.train.seed))
    with pytest.warns(UserWarning, match="10"):
        step, _ = store.restore_latest(abstract)
    assert step == 5


def test_nonfinite_steps_are_skipped_and_counted(uninterrupted):
    config, _, _ = uninterrupted
    trainer = train_lib.trainer_for(config)
    # The loop's own jitted init, compiled by the fixture's run: its carry has the loop's shardings,
    # so generate and chunk run the programs the run compiled (a plain jax.jit(trainer.init) gave
    # single-device arrays: init and generate compiled again, half a minute on 2 cores).
    carry = trainer.initial(jax.random.PRNGKey(0))
    carry, _ = trainer.generate(carry)
    poisoned = carry.buffer.replace(frames=carry.buffer.frames.replace(
        force=jnp.full_like(carry.buffer.frames.force, jnp.nan)))
    before = jax.tree.map(np.asarray, carry.train.params)
    clean_frames = jax.tree.map(jnp.copy, carry.buffer.frames)  # the chunk donates its input
    after, m = trainer.chunk(carry.replace(buffer=poisoned))
    assert int(m.finite_steps) == 0 and int(m.notfinite_in_a_row) == config.train.train_steps_per_chunk
    assert int(m.notfinite_total) == config.train.train_steps_per_chunk
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after.train.params)))
    # The generator writes fresh, finite frames over the poisoned ones: training goes on, the count resets.
    clean = after.replace(buffer=after.buffer.replace(frames=clean_frames))
    _, m = trainer.chunk(clean)
    assert int(m.finite_steps) == config.train.train_steps_per_chunk and int(m.notfinite_in_a_row) == 0


def test_too_many_nonfinite_steps_stop_the_run(uninterrupted, tmp_path, monkeypatch):
    config, _, _ = uninterrupted
    trainer = train_lib.trainer_for(config)
    real_chunk = trainer.chunk

    def nan_chunk(carry):
        carry, m = real_chunk(carry)
        return carry, m.replace(notfinite_in_a_row=jnp.asarray(config.train.max_consecutive_nonfinite))

    monkeypatch.setattr(trainer, "chunk", nan_chunk)
    with pytest.raises(train_lib.TrainingError, match="non-finite"):
        train_lib.train_and_evaluate(config, tmp_path / "nan", evaluate=False, log=lambda *_: None)


def test_flat_optimizer_makes_the_same_updates_and_skips_the_same_steps():
    """train.flat_optimizer (Adam over the raveled parameters) updates every leaf as Adam over the tree does,
    step after step, and skips a step with a non-finite gradient and counts it the same way."""
    rng = np.random.default_rng(9)
    params = {"dense": {"kernel": jnp.asarray(rng.normal(size=(5, 3)), jnp.float32),
                        "bias": jnp.asarray(rng.normal(size=3), jnp.float32)},
              "norm": {"scale": jnp.asarray(rng.normal(size=7), jnp.float32)}}
    grads = [jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), jnp.float32), params) for _ in range(4)]
    grads[2] = {**grads[2], "norm": {"scale": grads[2]["norm"]["scale"].at[3].set(jnp.nan)}}
    runs = []
    for flat in (False, True):
        optimizer = train_lib.make_optimizer(config_lib.TrainConfig(learning_rate=0.01, flat_optimizer=flat))
        p, state, trace = params, optimizer.init(params), []
        for g in grads:
            updates, state = jax.jit(optimizer.update)(g, state, p)
            p = jax.tree.map(lambda a, u: a + u, p, updates)
            trace.append((p, bool(state.last_finite), int(state.notfinite_count), int(state.total_notfinite)))
        runs.append(trace)
        moments = optax.tree_utils.tree_get(state, "mu")
        size = sum(leaf.size for leaf in jax.tree.leaves(params))
        if flat:  # one vector of every parameter, not one moment per leaf
            assert moments.shape == (size,)
        else:
            assert jax.tree.structure(moments) == jax.tree.structure(params)
    assert [t[1:] for t in runs[0]] == [(True, 0, 0), (True, 0, 0), (False, 1, 1), (True, 0, 1)]
    for (tree_p, *tree_counts), (flat_p, *flat_counts) in zip(*runs):
        assert tree_counts == flat_counts
        assert jax.tree.structure(tree_p) == jax.tree.structure(flat_p)
        for a, b in zip(jax.tree.leaves(tree_p), jax.tree.leaves(flat_p)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-7)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(runs[0][1][0]), jax.tree.leaves(runs[0][2][0])))


def test_raveled_training_steps_equal_adam_over_the_tree(uninterrupted):
    """With train.flat_optimizer the chunk's steps run on the parameters raveled into one vector: five steps on
    one buffer give the parameters and moments of Adam over the parameter tree (flat_optimizer=false), step
    counts and losses alike, and hand back the tree."""
    config, _, _ = uninterrupted
    assert config.train.flat_optimizer  # the default: the raveled steps are what the fixture's run trained with
    trainer = train_lib.trainer_for(config)
    carry = trainer.initial(jax.random.PRNGKey(3))
    carry, _ = trainer.generate(carry)
    params = jax.tree.map(np.asarray, carry.train.params)
    per_leaf = dataclasses.replace(config, train=dataclasses.replace(config.train, flat_optimizer=False))
    tree_trainer = train_lib.trainer_for(per_leaf)
    runs = []
    for t in (trainer, tree_trainer):
        state = train_lib.TrainState(step=jnp.zeros((), jnp.int32), params=jax.tree.map(jnp.asarray, params),
                                     opt_state=t.optimizer.init(params), key=carry.train.key)
        state, loss, finite, _ = jax.jit(lambda s, b, t=t: t._train_steps(s, b, 5))(state, carry.buffer)
        runs.append((state, np.asarray(loss), np.asarray(finite)))
    (flat, flat_loss, flat_finite), (tree, tree_loss, tree_finite) = runs
    assert flat_finite.all() and tree_finite.all() and int(flat.step) == int(tree.step) == 5
    np.testing.assert_allclose(flat_loss, tree_loss, rtol=1e-5)
    assert jax.tree.structure(flat.params) == jax.tree.structure(tree.params)
    moved = 0.0
    for a, b, p0 in zip(jax.tree.leaves(flat.params), jax.tree.leaves(tree.params), jax.tree.leaves(params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
        moved = max(moved, float(np.abs(np.asarray(a) - p0).max()))
    assert moved > 1e-4  # five Adam steps at the tiny run's learning rate moved the parameters
    flat_mu = optax.tree_utils.tree_get(flat.opt_state, "mu")
    tree_mu = jax.flatten_util.ravel_pytree(optax.tree_utils.tree_get(tree.opt_state, "mu"))[0]
    assert flat_mu.shape == tree_mu.shape
    np.testing.assert_allclose(np.asarray(flat_mu), np.asarray(tree_mu), rtol=1e-5, atol=1e-9)


def test_out_of_memory_names_the_sizes(uninterrupted):
    config, _, _ = uninterrupted

    def exhausted():
        return jax.jit(lambda: jnp.ones((2**38,), jnp.float32))().block_until_ready()

    with pytest.raises(train_lib.TrainingError) as info:
        train_lib._device_call(exhausted, config=config)
    message = str(info.value)
    assert "out of memory" in message and "train.batch_size=4" in message and "data.buffer_frames=64" in message


def test_another_config_in_the_same_run_directory_is_refused(uninterrupted, eval_dir):
    _, run_dir, _ = uninterrupted
    other = tiny_config(eval_dir, "train.learning_rate=0.5")
    with pytest.raises(cli.ConfigError, match="another config"):
        train_lib.save_config(other, run_dir)


@pytest.mark.parametrize("argv, flag", [
    (["--out", "x", "train.stepz=3"], "train.stepz"),
    (["--out", "x", "train.batch_size=0"], "train.batch_size"),
    (["--out", "x", "data.noise_m=3"], "millimetres"),
    (["--out", "x", "--model", "transformer"], "--model"),
    (["--out", "x", "train.steps=15", "train.train_steps_per_chunk=10"], "multiple"),
    (["--out", "x", "data.max_frames=12"], "data.max_frames"),
])
def test_bad_command_lines_exit_2_without_traceback(argv, flag):
    run = subprocess.run([sys.executable, "-m", "vhr_jax.train", *argv], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and flag in run.stderr


def test_help_explains_every_option():
    run = subprocess.run([sys.executable, "-m", "vhr_jax.train", "--help"], cwd=REPO, capture_output=True,
                         text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=120)
    assert run.returncode == 0
    for path, _, doc in cli.describe(config_lib.Config):
        assert path in run.stdout, path
    for flag in ("--task", "--model", "--target", "--preset", "--particles", "--noise", "--steps", "--out"):
        assert flag in run.stdout


def test_model_target_follows_the_model_section():
    config = cli.apply_overrides(config_lib.preset("smoke", "bathing"), ["model.target=contact"])
    assert config.model.gns.target is Target.CONTACT and config.model.pointnet2.target is Target.CONTACT


# --- predict: the trained models inside a user's JAX controller ---------------------------------------


def controller_predictor(run_dir):
    """The force run of the fixture plus a freshly initialised contact model (no second training)."""
    from vhr_jax import models, predict

    force_only = predict.load_predictor(run_dir)
    contact_model = models.make_model("gns", cli.apply_overrides(
        config_lib.preset("smoke", "bathing"), ["model.target=contact"]).model.gns)
    example = train_lib.example_observation(force_only.sense.capacity)
    params = {"force": force_only.params["force"],
              "contact": contact_model.init(jax.random.PRNGKey(3), example)}
    return predict.Predictor(force_model=force_only.force_model, contact_model=contact_model, params=params,
                             beta=0.5, sense=force_only.sense)


def test_load_predictor_gives_the_run_best_parameters(uninterrupted, eval_dir):
    from vhr_jax import predict

    config, run_dir, result = uninterrupted
    predictor = predict.load_predictor(run_dir)
    trainer = train_lib.trainer_for(config)
    frames = trainer.eval_frames(eval_dir, train_lib.Split.VALIDATION, log=lambda *_: None)
    obs = jax.tree.map(lambda leaf: leaf[:3], frames.obs)
    out = jax.jit(predictor)(obs)
    expected, _ = trainer.predictions(predictor.params["force"], jax.tree.map(lambda leaf: leaf[:3], frames))
    np.testing.assert_allclose(np.asarray(out.force), expected, rtol=1e-5, atol=1e-6)
    assert np.array_equal(np.asarray(out.combined), np.asarray(out.force))  # no contact model: the force
    with pytest.raises(ValueError, match="trained a force model"):
        predict.load_predictor(None, run_dir)


def test_predict_inside_a_jitted_controller_scan_with_grad(uninterrupted, eval_dir):
    """A controller: lax.scan over frames, the total predicted force and its gradient in the gripper velocity."""
    config, run_dir, _ = uninterrupted
    predictor = controller_predictor(run_dir)
    frames = train_lib.trainer_for(config).eval_frames(eval_dir, train_lib.Split.VALIDATION, log=lambda *_: None)
    obs = jax.tree.map(lambda leaf: leaf[:4], frames.obs)

    def total_force(params, frame, velocity):
        out = predictor.apply(params, frame.replace(gripper_velocity=velocity))
        return jnp.sum(out.combined), out

    @jax.jit
    def control(params, observations):
        def step(velocity, frame):
            (total, out), grad = jax.value_and_grad(total_force, argnums=2, has_aux=True)(params, frame, velocity)
            return velocity - 1e-3 * grad, (total, grad, out.contact_probability)

        return jax.lax.scan(step, jnp.zeros(3), observations)

    velocity, (totals, grads, probability) = control(predictor.params, obs)
    assert np.all(np.isfinite(np.asarray(grads))) and np.any(np.asarray(grads) != 0)
    # Each step's total equals predicting that frame alone, outside the scan, at the scan's velocity.
    v = jnp.zeros(3)
    for t in range(4):
        frame = jax.tree.map(lambda leaf: leaf[t], obs)
        direct, _ = total_force(predictor.params, frame, v)
        np.testing.assert_allclose(float(totals[t]), float(direct), rtol=1e-5, atol=1e-6)
        v = v - 1e-3 * grads[t]
    # The gate (contact probability > beta) is piecewise constant in the velocity: the gradient of the
    # combined total is exactly that of the force summed over the gated points.
    frame = jax.tree.map(lambda leaf: leaf[0], obs)
    gate = predictor.apply(predictor.params, frame).contact_probability > predictor.beta

    def gated_force(velocity):
        out = predictor.apply(predictor.params, frame.replace(gripper_velocity=velocity))
        return jnp.sum(jnp.where(gate & out.valid, out.force, 0.0))

    np.testing.assert_allclose(np.asarray(grads[0]), np.asarray(jax.grad(gated_force)(jnp.zeros(3))), rtol=1e-5, atol=1e-7)
    assert float(probability.min()) >= 0 and float(probability.max()) <= 1
    # New parameters do not recompile.
    other = jax.tree.map(lambda a: a * 1.01, predictor.params)
    control(other, obs)
    assert control._cache_size() == 1


def test_predict_rejects_bad_shapes_and_mismatched_params(uninterrupted):
    from vhr_jax import predict

    config, run_dir, _ = uninterrupted
    predictor = predict.load_predictor(run_dir)
    example = train_lib.example_observation(predictor.sense.capacity)
    bad = example.replace(points=jnp.zeros((2, 2, predictor.sense.capacity, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\) or \(B, N, 3\)"):
        predictor(bad)
    # Contact-model parameters (1 input feature) under the force model (6 features): named, no compile.
    contact = controller_predictor(run_dir).params["contact"]
    swapped = predict.Predictor(force_model=predictor.force_model, contact_model=None, params={"force": contact})
    with pytest.raises(ValueError, match="shape"):
        swapped.check(example)


def test_evaluate_command_tables_beside_the_paper(uninterrupted, tmp_path):
    from vhr_jax import evaluate

    _, run_dir, _ = uninterrupted
    before = (run_dir / "eval.json").read_text()
    args = evaluate.build_parser().parse_args([str(run_dir), "--split", "test", "--out", str(tmp_path)])
    assert evaluate.main(args) == 0
    tables = json.loads((tmp_path / "results.json").read_text())
    own = json.loads(before)["splits"]["test"]
    force = tables["force_mae"]
    assert force["columns"] == ["bathing"]
    assert force["rows"]["GNN-S"]["bathing"] == pytest.approx(own["GNN-S"]["bathing"]["force_mae"])
    assert force["rows"]["Constant"]["bathing"] == pytest.approx(own["Constant"]["bathing"]["force_mae"])
    assert force["rows"]["Gripper distance"]["bathing"] == pytest.approx(own["Gripper distance"]["bathing"]["force_mae"])
    assert force["reference"]["GNN-S"]["bathing"] == 0.028  # the paper's GNN-S bathing MAE
    assert "f1" not in tables  # a force run alone has no contact table
    assert (run_dir / "eval.json").read_text() == before  # the run's own record is left alone
    with pytest.raises(cli.ConfigError, match="not a run directory"):
        evaluate.main(evaluate.build_parser().parse_args([str(tmp_path)]))


def test_batch_edge_budget_trains_on_a_shared_budget_and_evaluates_without_it(uninterrupted, eval_dir):
    """model.gns.batch_edges_per_frame: the training loss's batches share an edge budget (frames that
    lost edges are flagged), the fixed sets are predicted as without it (no frame dropped)."""
    config, run_dir, _ = uninterrupted
    trainer = train_lib.trainer_for(config)
    frames = trainer.eval_frames(eval_dir, train_lib.Split.VALIDATION, log=lambda *_: None)
    frames = jax.tree.map(lambda leaf: leaf[:4], frames)
    params = final_params(run_dir, config)
    edges = np.asarray(jax.vmap(lambda o: gns.count_edges(trainer.model.config, o).count)(frames.obs))
    assert edges.min() > 0
    budget = int(edges.sum()) // (2 * len(edges))  # half the batch's edges fit
    tight = train_lib.trainer_for(cli.apply_overrides(config, [f"model.gns.batch_edges_per_frame={budget}"]))
    flagged = np.asarray(jax.jit(tight.model.apply_batch)(params, frames.obs).overflow)
    assert flagged.any() and not flagged.all()
    (want, want_usable), (got, got_usable) = (t.predictions(params, frames) for t in (trainer, tight))
    np.testing.assert_array_equal(got_usable, want_usable)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # The training loss leaves the flagged frames out and counts them (the chunk's overflow_frames).
    key = jax.random.PRNGKey(0)
    (loss_all, none_out), (loss_tight, left_out) = (jax.jit(t.loss)(params, frames, key) for t in (trainer, tight))
    assert int(none_out) == 0 and int(left_out) == int(np.sum(flagged & np.asarray(frames.valid))) > 0
    assert np.isfinite(float(loss_tight)) and float(loss_tight) != float(loss_all)
