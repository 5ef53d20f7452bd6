"""Labelled frames generated on the device: batches of task scenes stepped, observed and labelled, into a replay buffer.

Shape glossary: B scenes simulated together per task (``StreamConfig.envs``), R fresh scenes
made per generation step at most (``resets_per_step``), T frames of a task's trajectories, P
particles, N observation points, C buffer capacity in frames, S frames of a training batch.

A *source* is one task (with its configs) whose B scenes advance together: each generation step
simulates ``frame_stride`` frames of every scene (XPBD, ``vhr_jax.sim.xpbd.step``), renders and
labels the last of them (``vhr_jax.sense.scene_view.observe_frame``), and replaces scenes whose
trajectory ended (or that blew up, or that the robot's force limit stopped) by fresh random ones. The task-agnostic mix is several
sources writing into one buffer (their observation capacities must agree).

Which scenes come: fresh scene number ``i`` of a source has the key
``tasks.scene_keys(task, split, ..., seed)[i]``, its index in the split, so the stream is a
deterministic function of the seed and of how many steps ran: a run resumed from a checkpoint
of the ``StreamState`` produces the same frames as one that never stopped.

Everything here is pure and traceable; ``Stream.init`` / ``Stream.step`` are jitted by the
caller (``vhr_jax.train`` runs many steps of both generation and optimisation inside one
compiled program, so frames never visit the host).

Resets: finding the ended scenes is a ``lax.cond`` on "any scene ended" at the batch level (not
under ``vmap``, so the scene building and the object render run only in steps that need them),
and at most R scenes are replaced per step; more ended scenes wait a step (their frames are
marked not valid meanwhile). Scenes do not all end together (trajectories have 200 to 800 frames),
so R = 1 to 4 keeps up at any B.

Limitations: a source's B scenes start together at frame 0, so the first frames of the buffer
all come from the starts of trajectories; decorrelate by filling the buffer with at least one
trajectory length of generation before training (``vhr_jax.train`` does).
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
from flax import struct

from vhr_jax import labels as labels_lib
from vhr_jax import tasks
from vhr_jax.data import frames as frames_lib
from vhr_jax.data.frames import Frames
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import scene_view
from vhr_jax.sim import xpbd
from vhr_jax.tasks import registry


@dataclasses.dataclass(frozen=True)
class Source:
    """One task whose scenes a stream simulates (static; a change recompiles).

    Attributes:
      task: the task.
      task_config: its config (``tasks.smoke_config(task)``, ``tasks.default_config(task)``, ...).
      sense: the observation settings (its ``capacity`` N is the frames' point count).
      labels: eps and xi of the labels.
      split: the split the scenes are drawn from (training: ``Split.TRAIN``).
    """

    task: tasks.Task
    task_config: object
    sense: observe_lib.SenseConfig
    labels: labels_lib.LabelConfig = labels_lib.LabelConfig()
    split: tasks.Split = tasks.Split.TRAIN

    def __post_init__(self):
        errors = []
        for name, enum in (("task", tasks.Task), ("split", tasks.Split)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                errors.append(f"{name} must be a {enum.__name__}, got {getattr(self, name)!r}")
        if isinstance(self.task, tasks.Task):
            expected = type(tasks.default_config(self.task))
            if not isinstance(self.task_config, expected):
                errors.append(f"task_config of task {self.task.name} must be a {expected.__name__}, "
                              f"got {type(self.task_config).__name__}")
        if not isinstance(self.sense, observe_lib.SenseConfig):
            errors.append(f"sense must be a SenseConfig, got {type(self.sense).__name__}")
        if not isinstance(self.labels, labels_lib.LabelConfig):
            errors.append(f"labels must be a LabelConfig, got {type(self.labels).__name__}")
        if errors:
            raise ValueError("invalid Source: " + "; ".join(errors))


@dataclasses.dataclass(frozen=True)
class StreamConfig:
    """Static stream settings (a change recompiles).

    Attributes:
      envs: B, scenes of each source simulated together.
      frame_stride: frames simulated per observed frame (1 observes every frame).
      resets_per_step: R, the most scenes of a source replaced per generation step.
      seed: the seed of the scene keys (``tasks.scene_keys``).
      fresh_batch: fresh scenes made (sampled, their object rendered once, initialised) per vmapped
        pass, at the first step and at resets. Memory, not content: a scene's object render holds
        (pixel chunk x mesh triangles) temporaries, 0.7 GiB for a dish-washing scene at the paper's
        camera, so making all 256 scenes of a stream at once asked an H100 for 188 GiB.
    """

    envs: int = 8
    frame_stride: int = 1
    resets_per_step: int = 1
    seed: int = 0
    fresh_batch: int = 8

    def __post_init__(self):
        # Integers only: a float count would be truncated in some places and not others (a
        # non-integral envs gave jnp.arange and next_index different scene counts).
        def integer(value):
            return isinstance(value, numbers.Integral) and not isinstance(value, bool)

        errors = [f"{name} must be an int >= 1, got {getattr(self, name)!r}"
                  for name in ("envs", "frame_stride", "resets_per_step", "fresh_batch")
                  if not integer(getattr(self, name)) or getattr(self, name) < 1]
        if not integer(self.seed):
            errors.append(f"seed must be an int, got {self.seed!r}")
        if integer(self.envs) and integer(self.resets_per_step) and self.resets_per_step > self.envs:
            errors.append(f"resets_per_step ({self.resets_per_step}) cannot exceed envs ({self.envs})")
        if errors:
            raise ValueError("invalid StreamConfig: " + "; ".join(errors))


@struct.dataclass
class Envs:
    """The B scenes of one source in flight.

    Attributes:
      scenes: ``tasks.Scene`` with a leading B axis, without the cloth (``cloth=None``: every
        scene of a task shares one ``ClothModel``, which the stream closes over).
      state: ``xpbd.ClothState`` (B).
      view: ``scene_view.SceneView`` (B): the camera and the object cloud of each scene.
      scene_index: (B,) int32 index of each scene in its split (its key).
      next_index: () int32 index of the next fresh scene.
      completed: () int32 scenes that ran to their end (or blew up) and were replaced.
    """

    scenes: tasks.Scene
    state: xpbd.ClothState
    view: scene_view.SceneView
    scene_index: jax.Array
    next_index: jax.Array
    completed: jax.Array


@struct.dataclass
class StepInfo:
    """What one generation step did, per source (leading axis: sources).

    Attributes:
      frames: () int32 frames observed (B per source).
      valid_frames: () int32 of those, frames with usable labels.
      resets: () int32 scenes replaced.
      blown_up: () int32 scenes that blew up in this step.
      force_stops: () int32 scenes the robot's force limit stopped in this step
        (``SolverConfig.grasp_force_limit``; their trajectories end there).
    """

    frames: jax.Array
    valid_frames: jax.Array
    resets: jax.Array
    blown_up: jax.Array
    force_stops: jax.Array


class Stream:
    """Frames from one or more task sources (pure functions; jit them at the call site).

    Args:
      sources: the tasks (one for a task-specific model, several for the task-agnostic mix).
      config: the stream settings.
    """

    def __init__(self, sources, config: StreamConfig = StreamConfig()):
        self.sources = tuple(sources)
        if not self.sources:
            raise ValueError("a stream needs at least one source")
        capacities = {s.sense.capacity for s in self.sources}
        if len(capacities) > 1:
            raise ValueError(f"the sources' observation capacities differ ({sorted(capacities)}); "
                             "one buffer needs one capacity N: give every source the same SenseConfig.capacity")
        self.config = config
        self.capacity = capacities.pop()
        self._cloths = tuple(registry.cloth_model(s.task, s.task_config) for s in self.sources)

    @property
    def frames_per_step(self) -> int:
        """Frames observed per generation step (B per source)."""
        return len(self.sources) * self.config.envs

    # --- one source -------------------------------------------------------------------------------

    def _fresh(self, source: Source, indices):
        """Scenes, states and views of the split's scenes `indices` (R,) (vmapped, ``fresh_batch`` at a time)."""
        make = tasks.scene_maker(source.task, source.split, source.task_config)
        cloth = self._cloths[self.sources.index(source)]

        def one(index):
            key = _scene_key(source, self.config.seed, index)
            scene = make(key)
            meshes = scene_view.task_meshes(source.task, scene)
            view = scene_view.view_scene(source.sense, scene, meshes)
            state = xpbd.init_state(cloth, scene.gripper_start, x=scene.x0)
            return scene.replace(cloth=None), state, view

        return jax.lax.map(one, indices, batch_size=min(self.config.fresh_batch, indices.shape[0]))

    def _init_source(self, source: Source) -> Envs:
        indices = jnp.arange(self.config.envs, dtype=jnp.int32)
        scenes, state, view = self._fresh(source, indices)
        return Envs(scenes=scenes, state=state, view=view, scene_index=indices,
                    next_index=jnp.asarray(self.config.envs, jnp.int32), completed=jnp.zeros((), jnp.int32))

    def _reset(self, source: Source, envs: Envs) -> tuple[Envs, jax.Array]:
        """Replaces up to R ended scenes by the next fresh ones."""
        ended = (envs.state.frame >= envs.scenes.frame_count) | envs.state.blown_up | envs.state.stopped
        r = self.config.resets_per_step

        def replace(envs):
            slots = jnp.nonzero(ended, size=r, fill_value=self.config.envs)[0]
            count = jnp.sum(slots < self.config.envs).astype(jnp.int32)
            indices = envs.next_index + jnp.arange(r, dtype=jnp.int32)
            scenes, state, view = self._fresh(source, indices)
            put = lambda old, new: old.at[slots].set(new, mode="drop")  # noqa: E731 (slot B = no slot)
            return envs.replace(
                scenes=jax.tree.map(put, envs.scenes, scenes),
                state=jax.tree.map(put, envs.state, state),
                view=jax.tree.map(put, envs.view, view),
                scene_index=put(envs.scene_index, indices),
                next_index=envs.next_index + count,
                completed=envs.completed + count,
            ), count

        return jax.lax.cond(jnp.any(ended), replace, lambda e: (e, jnp.zeros((), jnp.int32)), envs)

    def _advance(self, source: Source, envs: Envs) -> tuple[Envs, Frames, jax.Array]:
        """Simulates ``frame_stride`` frames of every scene and observes the last."""
        cloth = self._cloths[self.sources.index(source)]
        solver = source.task_config.solver_config
        stride = self.config.frame_stride

        def one(scene, state, view):
            last = scene.max_frames - 1

            def frame(st, _):
                target = scene.gripper_path[jnp.minimum(st.frame, last)]
                return xpbd.step(cloth, scene.colliders, st, target, config=solver)

            state, contacts = jax.lax.scan(frame, state, None, length=stride)
            contacts = jax.tree.map(lambda leaf: leaf[-1], contacts)
            index = jnp.minimum(state.frame - 1, last)
            obs, _, labels = scene_view.observe_frame(source.sense, scene.replace(cloth=cloth), view,
                                                      state.x, contacts, index, source.labels)
            in_trajectory = state.frame <= scene.frame_count
            labels = labels.replace(valid=labels.valid & in_trajectory)
            return state, obs, labels, index

        was_blown, was_stopped = envs.state.blown_up, envs.state.stopped
        state, obs, labels, index = jax.vmap(one)(envs.scenes, envs.state, envs.view)
        frames = frames_lib.from_labels(obs, labels, envs.scene_index, index, int(source.task))
        blown = jnp.sum(state.blown_up & ~was_blown).astype(jnp.int32)
        stops = jnp.sum(state.stopped & ~was_stopped).astype(jnp.int32)
        return envs.replace(state=state), frames, (blown, stops)

    # --- the stream ---------------------------------------------------------------------------------

    def init(self) -> tuple[Envs, ...]:
        """The first B scenes of every source (indices 0..B-1 of the split)."""
        return tuple(self._init_source(s) for s in self.sources)

    def step(self, envs: tuple[Envs, ...]) -> tuple[tuple[Envs, ...], Frames, StepInfo]:
        """One generation step: reset ended scenes, simulate, observe and label.

        Returns:
          (new envs, Frames of B frames per source, concatenated in source order, StepInfo with a
          leading sources axis).
        """
        out_envs, out_frames, infos = [], [], []
        for source, e in zip(self.sources, envs):
            with jax.named_scope(f"reset_{source.task.name.lower()}"):
                e, resets = self._reset(source, e)
            with jax.named_scope(f"simulate_observe_{source.task.name.lower()}"):
                e, frames, (blown, stops) = self._advance(source, e)
            out_envs.append(e)
            out_frames.append(frames)
            infos.append(StepInfo(frames=jnp.asarray(frames.count, jnp.int32),
                                  valid_frames=jnp.sum(frames.valid).astype(jnp.int32),
                                  resets=resets, blown_up=blown, force_stops=stops))
        frames = out_frames[0] if len(out_frames) == 1 else frames_lib.concatenate(out_frames)
        info = jax.tree.map(lambda *leaves: jnp.stack(leaves), *infos)
        return tuple(out_envs), frames, info


def _scene_key(source: Source, seed: int, index) -> jax.Array:
    """The key of scene `index` of the source's split (``tasks.scene_keys``, traceable in index)."""
    base = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), int(source.task)), int(source.split))
    return jax.random.fold_in(base, index)


# --- the replay buffer ----------------------------------------------------------------------------


@struct.dataclass
class Buffer:
    """A ring buffer of C valid frames on the device.

    Attributes:
      frames: ``Frames`` with C slots.
      written: () int32 valid frames written so far (the newest sits at (written - 1) % C).
    """

    frames: Frames
    written: jax.Array

    @property
    def slots(self) -> int:
        """C, the capacity in frames."""
        return self.frames.count

    @property
    def size(self) -> jax.Array:
        """() int32 frames held (min(written, C))."""
        return jnp.minimum(self.written, self.slots)


def empty_buffer(slots: int, capacity: int) -> Buffer:
    """A buffer of C = `slots` frames of N = `capacity` points, holding nothing."""
    if int(slots) < 1:
        raise ValueError(f"buffer slots must be >= 1, got {slots}")
    return Buffer(frames=frames_lib.empty(int(slots), int(capacity)), written=jnp.zeros((), jnp.int32))


def add(buffer: Buffer, frames: Frames) -> Buffer:
    """Writes the valid ones of `frames` (F <= C) after the newest, overwriting the oldest.

    Invalid frames (blown-up scenes, overflow, past the trajectory end) are never written.
    """
    count, slots = frames.count, buffer.slots
    if frames.capacity != buffer.frames.capacity:
        raise ValueError(f"frames of {frames.capacity} points cannot go into a buffer of {buffer.frames.capacity}")
    if count > slots:
        raise ValueError(f"{count} frames per write exceed the buffer's {slots} slots: grow the buffer")
    rank = jnp.cumsum(frames.valid.astype(jnp.int32)) - 1
    position = jnp.where(frames.valid, (buffer.written + rank) % slots, slots)  # slot C = dropped
    stored = jax.tree.map(lambda old, new: old.at[position].set(new, mode="drop"), buffer.frames, frames)
    return Buffer(frames=stored, written=buffer.written + jnp.sum(frames.valid).astype(jnp.int32))


def sample(buffer: Buffer, key: jax.Array, count: int) -> tuple[Frames, jax.Array]:
    """S = `count` frames drawn uniformly, with replacement, from the frames held.

    Returns:
      (Frames (S), () bool the buffer holds at least one frame; if not, the frames are the
      empty slots and not valid).
    """
    size = buffer.size
    index = jax.random.randint(key, (int(count),), 0, jnp.maximum(size, 1))
    return jax.tree.map(lambda leaf: leaf[index], buffer.frames), size > 0
