"""``Frames``: labelled observations, the unit the replay buffer, the evaluation sets and training share.

Shape glossary: F frames, N points (the observation capacity), B frames of a training batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vhr_jax.labels import Labels
from vhr_jax.sense.observation import Observation


@struct.dataclass
class Frames:
    """F labelled frames (one frame under ``jax.tree.map(lambda a: a[i], frames)``).

    Attributes:
      obs: ``Observation`` with a leading F axis (points (F, N, 3) [m]).
      force: (F, N) float32 force label of every point [N] (0 off the object; contact = > 0).
      valid: (F,) bool, the frame is usable (simulation healthy, no overflow, in the trajectory).
      trajectory: (F,) int32 index of the scene the frame comes from (within its task and split).
      frame: (F,) int32 frame index within that scene's trajectory.
      task: (F,) int32 ``vhr_jax.tasks.Task`` of the frame (the task-agnostic mix has several).
    """

    obs: Observation
    force: jax.Array
    valid: jax.Array
    trajectory: jax.Array
    frame: jax.Array
    task: jax.Array

    @property
    def count(self) -> int:
        """F, the number of frames."""
        return self.force.shape[0]

    @property
    def capacity(self) -> int:
        """N, the points per frame."""
        return self.force.shape[-1]


def from_labels(obs: Observation, labels: Labels, trajectory, frame, task) -> Frames:
    """``Frames`` from an observation and its labels (any leading shape; pure)."""
    shape = labels.valid.shape
    return Frames(
        obs=obs,
        force=jnp.where(labels.mask, labels.force, 0.0).astype(jnp.float32),
        valid=jnp.asarray(labels.valid, bool),
        trajectory=jnp.broadcast_to(jnp.asarray(trajectory, jnp.int32), shape),
        frame=jnp.broadcast_to(jnp.asarray(frame, jnp.int32), shape),
        task=jnp.broadcast_to(jnp.asarray(task, jnp.int32), shape),
    )


def concatenate(parts) -> Frames:
    """Frames of several sets one after another (their capacities N must agree)."""
    parts = list(parts)
    capacities = {p.capacity for p in parts}
    if len(capacities) > 1:
        raise ValueError(f"frames with different point capacities cannot be joined: {sorted(capacities)}")
    return jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *parts)


def select(frames: Frames, index) -> Frames:
    """The frames at `index` (an int array or a boolean mask over F)."""
    index = np.asarray(index)
    return jax.tree.map(lambda leaf: leaf[index], frames)


def to_numpy(frames: Frames) -> dict[str, np.ndarray]:
    """A flat dict of host arrays (``obs.points`` -> ``"obs.points"``) for saving."""
    flat = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(frames):
        name = ".".join(str(getattr(k, "name", k)) for k in path)
        flat[name] = np.asarray(leaf)
    return flat


def from_numpy(arrays) -> Frames:
    """The inverse of ``to_numpy``; raises ValueError naming a missing or misshapen field."""
    template = jax.eval_shape(lambda: _empty(1, 1))
    names = list(to_numpy(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), template)))
    missing = [n for n in names if n not in arrays]
    if missing:
        raise ValueError(f"frame arrays lack fields {missing}")
    leaves = [jnp.asarray(arrays[n]) for n in names]
    frames = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), leaves)
    f, n = frames.force.shape
    expect = {"obs.points": (f, n, 3), "obs.kind": (f, n), "obs.mask": (f, n), "obs.gripper_velocity": (f, 3),
              "obs.overflow": (f,), "force": (f, n), "valid": (f,), "trajectory": (f,), "frame": (f,), "task": (f,)}
    for name, shape in expect.items():
        if tuple(arrays[name].shape) != shape:
            raise ValueError(f"frame field {name} has shape {tuple(arrays[name].shape)}, expected {shape}")
    return frames


def _empty(count: int, capacity: int) -> Frames:
    return Frames(
        obs=Observation(points=jnp.zeros((count, capacity, 3), jnp.float32),
                        kind=jnp.zeros((count, capacity), jnp.int32),
                        mask=jnp.zeros((count, capacity), bool),
                        gripper_velocity=jnp.zeros((count, 3), jnp.float32),
                        overflow=jnp.zeros((count,), bool)),
        force=jnp.zeros((count, capacity), jnp.float32),
        valid=jnp.zeros((count,), bool),
        trajectory=jnp.zeros((count,), jnp.int32),
        frame=jnp.zeros((count,), jnp.int32),
        task=jnp.zeros((count,), jnp.int32),
    )


def empty(count: int, capacity: int) -> Frames:
    """F = `count` all-invalid frames of N = `capacity` points (a buffer's initial contents)."""
    return _empty(count, capacity)
