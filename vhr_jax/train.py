"""Training in one accelerator program: scenes simulated, observed and labelled on the device, sampled into optimiser steps.

    python -m vhr_jax.train --task bathing --model gnn --target force --preset smoke --out runs/bathing-force
    python -m vhr_jax.train --help           # every option, with its meaning

One compiled *chunk* runs ``data.generation_steps_per_chunk`` generation steps (every scene of
every task advances ``data.frame_stride`` frames and its newest frame is observed, labelled and
written into a device-resident replay buffer; ended trajectories are replaced by fresh scenes)
and then ``train.train_steps_per_chunk`` Adam steps on batches sampled from the buffer, so data
never visits the host between them (``vhr_jax.data.stream``). The host loop calls chunks, logs,
evaluates on the fixed validation set and checkpoints.

Run directory: ``config.json`` (the resolved config and its hash), ``metrics.jsonl`` (one JSON
object per line: training lines every chunk, ``val_loss`` lines at checkpoints),
``checkpoints/`` (orbax: the latest ``train.keep_checkpoints`` steps and the best by validation
loss, each holding the whole training state: parameters, optimiser, PRNG key, the scenes in
flight and the replay buffer), ``eval.json`` / ``eval.md`` (the final evaluation) and, if
tensorboardX is installed, ``tensorboard/``.

Resume: started again with the same command, a run restores its newest good checkpoint and goes
on; since the checkpoint holds the stream and the buffer and every key is derived from the step,
the resumed run computes exactly what an uninterrupted one would (bitwise on CPU). Metric lines
past the restored step are dropped, so none is repeated. SIGTERM (a preemption notice) makes the
run finish its chunk, save a checkpoint of that step and exit with status 143.

Devices: the run is data-parallel over every device of ``jax.devices()`` (``--devices`` for
fewer), one global program whose numbers do not depend on the count up to floating-point
reduction order (``vhr_jax.distributed``), so a run saved on 4 devices resumes on 2. Several
hosts join with ``--coordinator host:port --num-processes P --process-id i``.

Randomness: the scenes from ``data.seed`` (their split's keys), the parameters and the batches
from ``train.seed`` (batch of step s from ``fold_in(key, s)``).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from vhr_jax import cli
from vhr_jax import config as config_lib
from vhr_jax import distributed
from vhr_jax import models
from vhr_jax.checkpoint import CheckpointError, Checkpoints
from vhr_jax.data import frames as frames_lib
from vhr_jax.data import splits
from vhr_jax.data import stream as stream_lib
from vhr_jax.data.frames import Frames
from vhr_jax.models import losses
from vhr_jax.models.common import Target, scale_output
from vhr_jax.sense import noise as noise_lib
from vhr_jax.tasks import Split

#: ``optax.apply_if_finite`` applies updates anyway after this many consecutive bad steps; the
#: host stops the run long before (``train.max_consecutive_nonfinite``), so it never does.
_NEVER = 2**30


def finite_adam(train: config_lib.TrainConfig) -> optax.GradientTransformation:
    """Adam at ``train.learning_rate`` that skips a step whose gradient is not finite (``optax.apply_if_finite``;
    the host stops the run after ``train.max_consecutive_nonfinite`` in a row)."""
    return optax.apply_if_finite(optax.adam(train.learning_rate), _NEVER)


def make_optimizer(train: config_lib.TrainConfig) -> optax.GradientTransformation:
    """:func:`finite_adam` over the parameter tree or, with ``train.flat_optimizer``, over the parameters raveled
    into one vector (``optax.flatten``; the same updates and counts). The training chunk itself runs the raveled
    form on parameters kept raveled over its steps (``Trainer._train_steps``), with this state."""
    optimizer = finite_adam(train)
    return optax.flatten(optimizer) if train.flat_optimizer else optimizer


class TrainingError(RuntimeError):
    """The run cannot go on (non-finite losses, out of device memory); the last checkpoint is intact."""


@struct.dataclass
class TrainState:
    """The optimiser's side of a run.

    Attributes:
      step: () int32 optimiser steps taken.
      params: the model parameters.
      opt_state: the optax state (Adam inside ``apply_if_finite``).
      key: (2,) uint32 PRNG key of parameters, batches and noise.
    """

    step: jax.Array
    params: object
    opt_state: object
    key: jax.Array


@struct.dataclass
class Carry:
    """Everything a run needs to go on: what a checkpoint holds."""

    train: TrainState
    envs: tuple
    buffer: stream_lib.Buffer


@struct.dataclass
class ChunkMetrics:
    """Figures of one chunk (device scalars)."""

    loss: jax.Array
    finite_steps: jax.Array
    notfinite_in_a_row: jax.Array
    notfinite_total: jax.Array
    frames: jax.Array
    valid_frames: jax.Array
    resets: jax.Array
    blown_up: jax.Array
    force_stops: jax.Array
    buffer_size: jax.Array
    #: Sampled frames the loss left out because a model capacity overflowed (the GNS's per-frame edge
    #: capacity or its batch edge budget): dense frames a run should not lose unnoticed.
    overflow_frames: jax.Array


def trainer_for(config: config_lib.Config, devices: int | None = None) -> "Trainer":
    """The ``Trainer`` of a config on `devices` devices (all if None), shared within this process.

    Its jitted functions compile once; a resumed run, or a notebook that trains again, reuses them.
    """
    return _trainer_for(config, len(jax.devices()) if devices is None else int(devices))


@functools.lru_cache(maxsize=8)
def _trainer_for(config: config_lib.Config, devices: int) -> "Trainer":
    return Trainer(config, devices=devices)


def example_observation(capacity: int):
    """An all-padding observation of N = `capacity` points (the models' ``init`` example)."""
    return jax.tree.map(lambda leaf: leaf[0], frames_lib.empty(1, capacity).obs)


def frame_loss(target: Target, value, force, mask, huber_n: float | None = None) -> jax.Array:
    """The training loss of predictions `value` (..., N) against force labels (masked): the same
    ``losses.loss_terms`` the optimiser's loss sums, over all frames at once."""
    total, count = losses.loss_terms(value, force, mask, target, huber_n)
    return jnp.sum(total) / jnp.maximum(jnp.sum(count), 1.0)


class Trainer:
    """The compiled pieces of a run (pure functions of a ``Carry``; build once per config).

    The run is data-parallel over `devices` devices (``vhr_jax.distributed``): scenes, buffer
    slots and batch frames are split over them, parameters replicated. The device count is not
    part of the config (a run may resume on another count); it must divide ``train.batch_size``,
    ``data.envs`` and ``data.buffer_frames``.

    Args:
      config: the run's config.
      devices: devices to run on, the first of ``jax.devices()`` (all if None).

    Raises:
      DistributedError: a size the device count does not divide.
    """

    def __init__(self, config: config_lib.Config, devices: int | None = None):
        self.config = config
        self.mesh = distributed.data_mesh(devices)
        self.devices = self.mesh.size
        errors = distributed.split_sizes_errors(
            {"train.batch_size": config.train.batch_size, "data.envs": config.data.envs,
             "data.buffer_frames": config.data.buffer_frames}, self.devices)
        if errors:
            raise distributed.DistributedError("; ".join(errors))
        #: Frames per evaluation call: train.eval_batch_size rounded up to a multiple of the devices.
        self.eval_batch_size = -(-config.train.eval_batch_size // self.devices) * self.devices
        data = config.data
        self.sense = config_lib.sense_config(data)
        self.labels = config_lib.label_config(data)
        self.sources = tuple(
            stream_lib.Source(task, config_lib.task_config(data, task), self.sense, self.labels)
            for task in data.task.tasks)
        self.stream = stream_lib.Stream(self.sources, stream_lib.StreamConfig(
            envs=data.envs, frame_stride=data.frame_stride, resets_per_step=data.resets_per_step, seed=data.seed))
        family, family_config = config.model.family.family, config.model.family_config
        self.model = scale_output(models.make_model(family, family_config), config.model.output_scale)
        #: The model the fixed sets are predicted with: the same, less a training-only batch edge budget
        #: (``GNSConfig.batch_edges_per_frame``), so that evaluation never drops a frame's edges.
        self.eval_model = self.model
        if getattr(family_config, "batch_edges_per_frame", None) is not None:
            whole = dataclasses.replace(family_config, batch_edges_per_frame=None)
            self.eval_model = scale_output(models.make_model(family, whole), config.model.output_scale)
        self.target = config.model.target
        self.optimizer = make_optimizer(config.train)
        self.example = example_observation(self.stream.capacity)
        replicated, split = distributed.replicated(self.mesh), distributed.split_leading(self.mesh)
        #: Shardings of a ``Carry``: scenes and buffer slots split, the training state replicated.
        self._abstract = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        self.carry_sharding = self._carry_sharding(self._abstract)
        carry = self.carry_sharding
        self.initial = jax.jit(self.init, out_shardings=carry)
        self.chunk = jax.jit(self._chunk, in_shardings=(carry,), out_shardings=(carry, replicated), donate_argnums=0)
        self.generate = jax.jit(self._generate, in_shardings=(carry,), out_shardings=(carry, replicated),
                                donate_argnums=0)
        self.predict = jax.jit(self._predict, in_shardings=(replicated, split, replicated), out_shardings=replicated)
        self.train_only = jax.jit(self._train_only, in_shardings=(carry,), out_shardings=(carry, replicated),
                                  donate_argnums=0)

    def _carry_sharding(self, abstract: Carry) -> Carry:
        replicated = distributed.replicated(self.mesh)
        return Carry(
            train=jax.tree.map(lambda _: replicated, abstract.train),
            envs=distributed.along_leading(abstract.envs, self.mesh),
            buffer=stream_lib.Buffer(frames=distributed.along_leading(abstract.buffer.frames, self.mesh),
                                     written=replicated))

    def abstract_carry(self, placed: bool = True) -> Carry:
        """The shapes, dtypes and (if `placed`) shardings of a ``Carry``: a checkpoint's restore target."""
        if not placed:
            return self._abstract
        return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                            self._abstract, self.carry_sharding)

    # --- pure pieces --------------------------------------------------------------------------------

    def init(self, key: jax.Array) -> Carry:
        """A fresh run: parameters, optimiser, the first scenes, an empty buffer."""
        params = self.model.init(jax.random.fold_in(key, 0), self.example)
        train = TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=self.optimizer.init(params),
                           key=jax.random.fold_in(key, 1))
        buffer = stream_lib.empty_buffer(self.config.data.buffer_frames, self.stream.capacity)
        return Carry(train=train, envs=self.stream.init(), buffer=buffer)

    def noisy(self, obs, key):
        """`obs` (B, ...) with the run's position noise (none if ``data.noise_m`` is 0)."""
        return self._noise(obs, jax.random.split(key, obs.points.shape[0]))

    def _noise(self, obs, keys):
        """`obs` (B, ...) with the run's position noise, frame b drawn from keys[b]."""
        std = self.config.data.noise_m
        if std == 0:
            return obs
        with jax.named_scope("noise"):
            return jax.vmap(lambda k, o: noise_lib.add_position_noise(k, o, std))(keys, obs)

    def loss(self, params, frames: Frames, key) -> tuple[jax.Array, jax.Array]:
        """The masked training loss of a batch of frames (invalid frames and overflows excluded), and
        the number of valid frames excluded for an overflow.

        The frames are scored where they lie, each device its share (``jax.shard_map``: the
        models' graphs never cross devices), as per-frame (sum, count) that combine to exactly
        the loss of the whole batch.
        """
        keys = jax.random.split(key, frames.count)
        split = jax.sharding.PartitionSpec(distributed.DATA_AXIS)
        # No collective inside (each frame's terms are its own), so the varying-axes check buys
        # nothing here, and it refuses PointNet++'s farthest point sampling: the loop's carry
        # mixes per-device and replicated values, the kernel's outputs do not declare how they
        # vary. Without it the gradient of the replicated parameters is still summed over devices.
        terms = jax.shard_map(self._frame_terms, mesh=self.mesh, in_specs=(jax.sharding.PartitionSpec(), split, split),
                              out_specs=split, check_vma=False)(params, frames, keys)
        total, count, overflowed = terms
        return total.sum() / jnp.maximum(count.sum(), 1.0), overflowed.sum()

    def _frame_terms(self, params, frames: Frames, keys):
        """Per-frame (sum, count, overflowed) of the loss of frames (B_local) with noise keys (B_local, 2)."""
        prediction = self.model.apply_batch(params, self._noise(frames.obs, keys))
        mask = prediction.valid & frames.valid[:, None] & ~prediction.overflow[:, None]
        total, count = losses.loss_terms(prediction.value, frames.force, mask, self.target, self.config.train.force_huber_n)
        return total, count, (frames.valid & prediction.overflow).astype(jnp.int32)

    def _generate_steps(self, envs, buffer, steps: int):
        def body(carry, _):
            envs, buffer = carry
            envs, frames, info = self.stream.step(envs)
            return (envs, stream_lib.add(buffer, frames)), info

        (envs, buffer), info = jax.lax.scan(body, (envs, buffer), None, length=steps)
        return envs, buffer, jax.tree.map(jnp.sum, info)

    def _generate(self, carry: Carry):
        envs, buffer, info = self._generate_steps(carry.envs, carry.buffer, self.config.data.generation_steps_per_chunk)
        return carry.replace(envs=envs, buffer=buffer), info

    def _chunk(self, carry: Carry):
        envs, buffer, info = self._generate_steps(carry.envs, carry.buffer, self.config.data.generation_steps_per_chunk)
        train, loss, finite, overflowed = self._train_steps(carry.train, buffer, self.config.train.train_steps_per_chunk)
        metrics = ChunkMetrics(
            loss=jnp.sum(jnp.where(finite, loss, 0.0)) / jnp.maximum(jnp.sum(finite), 1),
            finite_steps=jnp.sum(finite).astype(jnp.int32),
            notfinite_in_a_row=train.opt_state.notfinite_count,
            notfinite_total=train.opt_state.total_notfinite,
            frames=info.frames, valid_frames=info.valid_frames, resets=info.resets, blown_up=info.blown_up,
            force_stops=info.force_stops,
            buffer_size=buffer.size,
            overflow_frames=jnp.sum(overflowed),
        )
        return Carry(train=train, envs=envs, buffer=buffer), metrics

    def _train_only(self, carry: Carry):
        """``train.train_steps_per_chunk`` optimiser steps on the buffer as it is (benchmarks): the carry,
        and the steps' losses and counts of frames left out for an overflow."""
        train, loss, _, overflowed = self._train_steps(carry.train, carry.buffer, self.config.train.train_steps_per_chunk)
        return carry.replace(train=train), (loss, overflowed)

    def _train_steps(self, state: TrainState, buffer, steps: int):
        batch_size = self.config.train.batch_size
        raveled = self.config.train.flat_optimizer
        if raveled:
            # The parameters stay one vector over the chunk's steps: a step's gradient is that vector's (the
            # leaves' cotangents written into it at once) and Adam updates it in place, where optax.flatten
            # ravels the gradients and unravels and applies the updates leaf by leaf each step (some 200 small
            # kernels a GNS step on a GPU). The same arithmetic: optax.flatten's state is its inner optimiser's
            # on this vector (jax.tree.flatten's leaf order both ways).
            vector, unravel = jax.flatten_util.ravel_pytree(state.params)
            state, optimizer = state.replace(params=vector), finite_adam(self.config.train)
        else:
            unravel, optimizer = (lambda params: params), self.optimizer

        def loss_fn(params, batch, noise_key):
            return self.loss(unravel(params), batch, noise_key)

        def train_step(state: TrainState, _):
            key = jax.random.fold_in(state.key, state.step)
            sample_key, noise_key = jax.random.split(key)
            # Named scopes (no effect on the program) let a profile sum op time per part.
            with jax.named_scope("sample"):
                batch, _ = stream_lib.sample(buffer, sample_key, batch_size)
            batch = jax.lax.with_sharding_constraint(batch, distributed.split_leading(self.mesh))
            (loss, overflowed), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, noise_key)
            with jax.named_scope("optimizer"):
                updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
                params = optax.apply_updates(state.params, updates)
            finite = jnp.isfinite(loss) & opt_state.last_finite
            return state.replace(step=state.step + 1, params=params, opt_state=opt_state), (loss, finite, overflowed)

        state, (loss, finite, overflowed) = jax.lax.scan(train_step, state, None, length=steps)
        if raveled:
            state = state.replace(params=unravel(state.params))
        return state, loss, finite, overflowed

    def _predict(self, params, obs, key):
        prediction = self.eval_model.apply_batch(params, self.noisy(obs, key))
        return prediction.value, prediction.valid & ~prediction.overflow[:, None]

    # --- evaluation ---------------------------------------------------------------------------------

    def predictions(self, params, frames: Frames, *, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(F, N) predicted values and (F, N) bool usable points of every frame (one compile)."""
        size = self.eval_batch_size
        count = frames.count
        # Committed to the mesh whatever their origin (the carry, a checkpoint): one compile.
        params = jax.device_put(params, distributed.replicated(self.mesh))
        values, usable = [], []
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 0x5EED)
        for start in range(0, count, size):
            index = np.minimum(np.arange(start, start + size), count - 1)
            batch = jax.tree.map(lambda leaf: leaf[index], frames.obs)
            v, u = self.predict(params, batch, jax.random.fold_in(key, start))
            keep = min(size, count - start)
            values.append(np.asarray(v)[:keep])
            usable.append(np.asarray(u)[:keep])
        return np.concatenate(values), np.concatenate(usable)

    def eval_loss(self, params, frames: Frames) -> float:
        """The training loss over every valid frame of a fixed set (host reduction, exact)."""
        value, usable = self.predictions(params, frames)
        mask = usable & np.asarray(frames.valid)[:, None]
        return float(frame_loss(self.target, jnp.asarray(value), jnp.asarray(frames.force), jnp.asarray(mask),
                                self.config.train.force_huber_n))

    def eval_spec(self, source: stream_lib.Source, split: Split, trajectories: int | None = None):
        """The spec of a fixed set. An observation overflow (a capacity, a cloth triangle past the
        raster window) flags its frame invalid, as the stream does, and the build's log line
        counts those frames: one rare oversize triangle must not stop a long run."""
        data = self.config.data
        count = trajectories or config_lib.eval_trajectories(data, source.task, split)
        return splits.EvalSetSpec(task=source.task, split=split, trajectories=count,
                                  frame_stride=data.eval_frame_stride, seed=data.seed,
                                  task_config=source.task_config, sense=source.sense, labels=source.labels,
                                  batch=min(count, max(data.envs, 1)), on_overflow="record")

    def eval_frames(self, root: Path, split: Split, trajectories: int | None = None, log=print) -> Frames:
        """The run's fixed evaluation frames of a split (every task of the run, built once and cached)."""
        parts = [splits.load_or_build(root, self.eval_spec(s, split, trajectories), log=log) for s in self.sources]
        return parts[0] if len(parts) == 1 else frames_lib.concatenate(parts)


# --- the host loop ------------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar on stderr with the live loss and throughput."""

    def __init__(self, total: int, enabled: bool, stream=sys.stderr):
        self.total, self.enabled, self.stream = total, enabled, stream

    def update(self, step: int, loss: float, steps_per_s: float, frames_per_s: float):
        if not self.enabled:
            return
        width = 24
        done = int(width * step / max(self.total, 1))
        self.stream.write(f"\r{step:>7d}/{self.total} [{'#' * done}{'.' * (width - done)}] loss {loss:.4g} "
                          f"| {steps_per_s:.1f} steps/s | {frames_per_s:.0f} frames/s ")
        self.stream.flush()

    def close(self):
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


class MetricsLog:
    """``metrics.jsonl``: appended line by line; on resume, cut back to the restored step."""

    def __init__(self, path: Path, resume_step: int):
        self.path = path
        lines = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    break  # a line cut by a kill: it and everything after it are dropped
                if record.get("step", 0) <= resume_step:
                    lines.append(line)
        tmp = path.with_suffix(".tmp")
        tmp.write_text("".join(line + "\n" for line in lines))
        os.replace(tmp, path)
        self.writer = _tensorboard(path.parent / "tensorboard")

    def write(self, record: dict):
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for name, value in record.items():
                if name != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                    self.writer.add_scalar(name, value, record["step"])

    def close(self):
        if self.writer is not None:
            self.writer.close()


class _Termination:
    """Catches SIGTERM (preemption) while training: the loop then saves a checkpoint and stops.

    Only in the main thread (where Python delivers signals); elsewhere SIGTERM keeps its default.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, signum, frame):
        self.requested = True

    def __exit__(self, *exc_info):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def _tensorboard(directory: Path):
    try:
        from tensorboardX import SummaryWriter  # optional
    except ImportError:
        return None
    return SummaryWriter(str(directory))


def _device_call(fn, *args, config: config_lib.Config):
    """Runs a compiled call, turning device out-of-memory into a ``TrainingError`` with advice."""
    try:
        return fn(*args)
    except jax.errors.JaxRuntimeError as e:
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        device = jax.devices()[0]
        raise TrainingError(
            f"out of memory on {device.device_kind} with train.batch_size={config.train.batch_size}, "
            f"data.envs={config.data.envs}, data.buffer_frames={config.data.buffer_frames}, "
            f"observation capacity N={config_lib.sense_config(config.data).capacity}: lower data.buffer_frames, "
            "data.envs or train.batch_size (or set XLA_PYTHON_CLIENT_MEM_FRACTION); the last checkpoint is intact"
        ) from None


def save_config(config: config_lib.Config, run_dir: Path, *, allow_config_change: bool = False) -> str:
    """Writes ``config.json`` (atomically); refuses a run directory of another config."""
    digest = cli.config_hash(config)
    path = run_dir / "config.json"
    if path.exists() and not allow_config_change:
        old = json.loads(path.read_text()).get("hash")
        if old != digest:
            raise cli.ConfigError([f"{run_dir} holds a run of another config (hash {old}, this one {digest}): "
                                   "use a new --out, or pass --allow-config-change"])
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"hash": digest, "config": cli.to_dict(config)}, indent=2) + "\n")
    os.replace(tmp, path)
    return digest


def load_config(run_dir: Path) -> config_lib.Config:
    """The resolved config saved in a run directory."""
    record = json.loads((Path(run_dir) / "config.json").read_text())
    return cli.from_dict(config_lib.Config, record["config"])


#: Folder of a run directory holding the parameter-only checkpoints.
PARAMS_DIR = "params"


def load_model(run_dir, *, step: int | None = None, trainer: Trainer | None = None):
    """(model, params) of a run: the best checkpoint by validation loss, or `step`."""
    run_dir = Path(run_dir)
    config = load_config(run_dir)
    trainer = trainer or trainer_for(config)
    store = Checkpoints(directory=run_dir / PARAMS_DIR, keep=config.train.keep_checkpoints,
                        config_hash=cli.config_hash(config))
    try:
        chosen = step if step is not None else store.best_step()
        chosen = store.latest_step() if chosen is None else chosen
        if chosen is None:
            raise CheckpointError(f"{run_dir / PARAMS_DIR} holds no checkpoint: the run has not saved one yet")
        abstract = jax.eval_shape(trainer.model.init, jax.random.PRNGKey(0), trainer.example)
        params = store.restore(chosen, abstract)
    finally:
        store.close()
    return trainer.model, params


def eval_root(config: config_lib.Config, run_dir: Path) -> Path:
    return Path(config.data.eval_dir) if config.data.eval_dir else Path(run_dir).parent / "eval_sets"


def train_and_evaluate(config: config_lib.Config, run_dir, *, allow_config_change: bool = False,
                       evaluate: bool = True, devices: int | None = None, log=print) -> dict:
    """Trains (or resumes) a run in `run_dir` and evaluates it; the entry point notebooks call too.

    `devices`: how many devices the run is split over (all of ``jax.devices()`` if None); a run
    may resume on another count. In a multi-process run every process calls this with the same
    config; process 0 writes the run directory (config, metrics, checkpoints of host copies of
    the state) and the others read what it wrote; the final evaluation is left to
    ``python -m vhr_jax.evaluate`` (one process).

    Returns:
      {"step": final step, "best_step": ..., "val_loss": best validation loss, "terminated":
      whether SIGTERM stopped the run, "eval": the evaluation record of
      ``vhr_jax.evaluate.evaluate_run`` (if `evaluate`, alone, and not terminated)}.
    """
    run_dir = Path(run_dir)
    writer = distributed.is_writer()
    alone = jax.process_count() == 1
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
        digest = save_config(config, run_dir, allow_config_change=allow_config_change)
    else:
        digest = cli.config_hash(config)
    distributed.agree_on_config(digest)
    trainer = trainer_for(config, devices)
    root = eval_root(config, run_dir)
    # Process 0 builds (or loads) the validation set first; the others then load its files.
    validation = trainer.eval_frames(root, Split.VALIDATION, log=log) if writer else None
    distributed.barrier("vhr_jax_validation_set")
    if not writer:
        validation = trainer.eval_frames(root, Split.VALIDATION, log=lambda *_: None)

    def stores():
        common = dict(keep=config.train.keep_checkpoints, config_hash=digest,
                      allow_config_change=allow_config_change, writer=writer)
        # The parameters alone, at the same steps, for evaluation and ``predict`` (no stream, no buffer).
        return (Checkpoints(directory=run_dir / "checkpoints", **common),
                Checkpoints(directory=run_dir / PARAMS_DIR, **common) if writer else None)

    if writer:
        checkpoints, param_checkpoints = stores()
    distributed.barrier("vhr_jax_checkpoints_open")  # the writer has cleaned up killed saves
    if not writer:
        checkpoints, param_checkpoints = stores()
    key = jax.random.PRNGKey(config.train.seed)
    # Every process reads the checkpoint's host copy and places its part on its devices.
    restored = checkpoints.restore_latest(trainer.abstract_carry(placed=False))
    distributed.barrier("vhr_jax_restored")
    if writer:
        # A kill between the two saves of a step leaves the parameter store one step ahead: drop it.
        param_checkpoints.discard_after(0 if restored is None else restored[0])
    if restored is None:
        carry = _device_call(trainer.initial, key, config=config)
        step = 0
        while int(distributed.to_host(carry.buffer.written)) < config.data.min_buffer_frames:
            carry, _ = _device_call(trainer.generate, carry, config=config)
        log(f"buffer filled: {min(int(distributed.to_host(carry.buffer.written)), config.data.buffer_frames)} frames")
    else:
        step, host_carry = restored
        carry = distributed.place(host_carry, trainer.carry_sharding)
        del host_carry
        log(f"resumed from step {step} ({run_dir / 'checkpoints'})")
    metrics_log = MetricsLog(run_dir / "metrics.jsonl", step) if writer else None
    progress = Progress(config.train.steps, config.train.progress and writer)
    chunk_steps = config.train.train_steps_per_chunk
    termination = _Termination()
    terminated = False
    try:
        termination.__enter__()
        while step < config.train.steps:
            t0 = time.perf_counter()
            carry, m = _device_call(trainer.chunk, carry, config=config)
            m = distributed.to_host(m)
            elapsed = time.perf_counter() - t0
            step += chunk_steps
            record = {"step": step, "loss": float(m.loss), "finite_steps": int(m.finite_steps),
                      "notfinite_total": int(m.notfinite_total), "frames": int(m.frames),
                      "valid_frames": int(m.valid_frames), "scenes_replaced": int(m.resets),
                      "blown_up": int(m.blown_up), "force_stops": int(m.force_stops), "buffer_frames": int(m.buffer_size),
                      "overflow_frames": int(m.overflow_frames),
                      "steps_per_s": chunk_steps / elapsed, "frames_per_s": int(m.frames) / elapsed}
            if writer:
                metrics_log.write(record)
            progress.update(step, record["loss"], record["steps_per_s"], record["frames_per_s"])
            if int(m.notfinite_in_a_row) >= config.train.max_consecutive_nonfinite:
                raise TrainingError(
                    f"{int(m.notfinite_in_a_row)} optimiser steps in a row had a non-finite loss or gradient "
                    f"(up to step {step}; train.max_consecutive_nonfinite={config.train.max_consecutive_nonfinite}); "
                    f"those updates were skipped, and checkpoint step {checkpoints.latest_step()} is the last good state")
            # Every process stops at the same step, whichever of them was told to.
            terminated = distributed.any_process(termination.requested)
            if step % config.train.checkpoint_every == 0 or step >= config.train.steps or terminated:
                val_loss = trainer.eval_loss(carry.train.params, validation)
                host = distributed.gather_to_host(carry)
                if writer:
                    metrics_log.write({"step": step, "val_loss": val_loss})
                    param_checkpoints.save(step, host.train.params, metrics={"val_loss": val_loss})
                    checkpoints.save(step, host, metrics={"val_loss": val_loss})
                del host
            if terminated:
                log(f"\nSIGTERM: stopped at step {step} after saving its checkpoint; the same command resumes")
                break
    finally:
        termination.__exit__()
        progress.close()
        if writer:
            metrics_log.close()
            checkpoints.wait()
            param_checkpoints.wait()
    distributed.barrier("vhr_jax_trained")
    best = checkpoints.best_step() if writer else None
    result = {"step": step, "best_step": best,
              "val_loss": checkpoints.metadata(best)["metrics"]["val_loss"] if best is not None else None,
              "terminated": terminated}
    checkpoints.close()
    if writer:
        param_checkpoints.close()
    if evaluate and not terminated:
        if alone:
            from vhr_jax import evaluate as evaluate_lib
            result["eval"] = evaluate_lib.evaluate_run(run_dir, log=log)
        elif writer:
            log(f"a multi-process run is evaluated by one process: python -m vhr_jax.evaluate {run_dir}")
    return result


# --- the command line -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m vhr_jax.train",
        description="Train a force or contact model on frames simulated, observed and labelled on the "
                    "device (the VHR paper's models: GNS, PointNet++, MLP). A run started again with the "
                    "same command resumes from its last checkpoint.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="bathing", choices=[c.value for c in config_lib.TaskChoice],
                        help="the task, or 'agnostic' for dressing + bathing + dish washing (default bathing)")
    parser.add_argument("--model", default="gnn", choices=[c.value for c in config_lib.ModelChoice],
                        help="the model family (default gnn)")
    parser.add_argument("--target", default="force", choices=[t.value for t in Target],
                        help="force (regression on contact points) or contact (classification) (default force)")
    parser.add_argument("--preset", default="smoke", choices=[p.value for p in config_lib.Preset],
                        help="smoke: minutes on a CPU; paper: the full run for a GPU (default smoke)")
    parser.add_argument("--particles", action="store_true",
                        help="the '-particle' variant: ground-truth cloth particles instead of the cloth cloud")
    parser.add_argument("--noise", type=float, default=None, metavar="METRES",
                        help="Gaussian noise on the observed point positions [m] (data.noise_m)")
    parser.add_argument("--steps", type=int, default=None, help="optimiser steps (train.steps)")
    parser.add_argument("--out", required=True, help="the run directory (created; resumed if it holds a run)")
    parser.add_argument("--allow-config-change", action="store_true",
                        help="resume a run directory even though its config differs")
    parser.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    parser.add_argument("--compile-cache", default=os.environ.get("JAX_COMPILATION_CACHE_DIR"), metavar="DIR",
                        help="keep compiled programs in DIR, so a resumed or repeated run skips most of its "
                             "compilation (default: $JAX_COMPILATION_CACHE_DIR, else none)")
    parallel = parser.add_argument_group(
        "devices and processes", "data-parallel training: scenes, buffer and batches split over devices")
    parallel.add_argument("--devices", type=int, default=None,
                          help="devices to train on (default: every device of jax.devices()); must divide "
                               "train.batch_size, data.envs and data.buffer_frames; a run may resume on another count")
    parallel.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                          help="several processes: the address of process 0's coordinator")
    parallel.add_argument("--num-processes", type=int, default=1, help="several processes: how many (default 1)")
    parallel.add_argument("--process-id", type=int, default=0, help="several processes: this one's index")
    parallel.add_argument("--process-timeout", type=int, default=120, metavar="SECONDS",
                          help="several processes: how long to wait for the others to join, or for a lost one "
                               "before the run stops (default 120)")
    cli.add_override_argument(parser, config_lib.Config)
    return parser


def config_from_args(args: argparse.Namespace) -> config_lib.Config:
    """The config of a command line: the preset, the named flags, then the dotted overrides."""
    config = config_lib.preset(args.preset, args.task)
    flags = [f"model.family={args.model}", f"model.target={args.target}"]
    if args.particles:
        flags.append("data.particles=true")
    if args.noise is not None:
        flags.append(f"data.noise_m={args.noise}")
    if args.steps is not None:
        flags.append(f"train.steps={args.steps}")
    config = cli.apply_overrides(config, flags + list(args.overrides))
    errors = config_lib.check_task_configs(config.data)
    if errors:
        raise cli.ConfigError(errors)
    return config


#: Exit status of a run stopped by SIGTERM after its final checkpoint (128 + 15, as a shell reports it).
TERMINATED_EXIT_CODE = 143


def main(args: argparse.Namespace) -> int:
    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", str(Path(args.compile_cache).absolute()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    if args.num_processes > 1:
        if not args.coordinator:
            raise cli.ConfigError(["--num-processes > 1 needs --coordinator HOST:PORT (process 0's address)"])
        distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                               timeout_s=args.process_timeout, heartbeat_timeout_s=args.process_timeout)
    config = config_from_args(args)
    result = train_and_evaluate(config, args.out, allow_config_change=args.allow_config_change,
                                evaluate=not args.no_eval, devices=args.devices)
    if result.get("terminated"):
        return TERMINATED_EXIT_CODE
    if "eval" in result and jax.process_index() == 0:
        print(result["eval"]["markdown"])
    return 0


if __name__ == "__main__":
    sys.exit(cli.run_cli(main, build_parser(), user_errors=(TrainingError, CheckpointError, splits.EvalSetError,
                                                                distributed.DistributedError)))
