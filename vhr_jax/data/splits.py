"""Fixed evaluation sets: the validation and test frames of a task, built once, saved, reloaded by content hash.

Shape glossary: B scenes of one simulated batch, T frames (the task's ``max_frames``), K frames
observed per scene (stride-1, 2*stride-1, ... < T), F frames of the set, N points.

An ``EvalSetSpec`` names everything that determines a set's content (task, split, trajectory
count, frame stride, seed and the task, sense and label configs); ``spec_hash`` digests it.
``build`` simulates scenes ``scene_keys(task, split, trajectories, seed)`` in batches of
``spec.batch`` under one jitted ``vmap`` (one compilation; the last batch is padded by repeating
its last key and the padding dropped), observes frames stride-1, 2*stride-1, ... with
``scene_view.observe_rollout`` and keeps the frames inside each trajectory
(``frame < scene.frame_count``), scene-major, in frame order.

Invalid frames are kept, flagged: a blown-up scene's frames from its blow-up on, a scene's
frames after the robot's force limit stopped it (``SolverConfig.grasp_force_limit``), and (with
``on_overflow="record"``) frames past an observation capacity, have ``valid`` False, and
evaluation skips them. Errors, checked on the host after each batch:

- a self-collision neighbour-list overflow raises ``SimulationError`` (``xpbd.check_rollout``):
  pairs were missed, so even the frames flagged valid are suspect;
- an observation overflow (a voxel, pixel, point or raster capacity) raises ``CapacityError``
  naming the count and the capacity (``check_observation_info``) when ``on_overflow="raise"``
  (the default: an evaluation set should not silently lose frames to a too-small capacity);
  with ``"record"`` the frames are flagged invalid and counted instead. Only frames inside the
  trajectory and before any blow-up are checked (a blown-up cloth is invalid anyway).

On-disk format (``FORMAT_VERSION`` 2), one directory per set::

    <root>/<task>-<split>-<hash>/      e.g. evalsets/bathing-validation-3f2a9c0d1b7e4a55/
        frames.npz   ``frames.to_numpy(frames)``: uncompressed ``np.savez``, one array per field
                     ("obs.points" (F, N, 3) float32, "obs.kind", "obs.mask",
                     "obs.gripper_velocity", "obs.overflow", "force", "valid", "trajectory",
                     "frame", "task")
        meta.json    {"format_version", "spec": {"task", "split", "trajectories",
                     "frame_stride", "seed", "task_config", "sense", "labels" (the configs'
                     reprs)}, "spec_hash", "frames_sha256" (of frames.npz), "frame_count",
                     "valid_frame_count", "created" (UTC, ISO 8601), "jax_version", "backend"}

with `<task>` and `<split>` the enum names in lower case and `<hash>` ``spec_hash(spec)``. A set
is written into a temporary directory ``<root>/.tmp-<name>-*`` and renamed to its final name
only when complete, so a killed build leaves at most a temporary directory, which ``load``
never looks at (and nothing removes: a concurrent build may own it).

Limitations: the hash covers the spec, not the code. A change to the simulator, the renderer or
the labels that changes their output must bump ``FORMAT_VERSION``, or stale sets load. The
content also depends on the backend (CPU and GPU float results differ in the last bits); the
backend that built a set is recorded in meta.json, not hashed.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import json
import os
import shutil
import tempfile
import time
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.data import frames as frames_lib
from vhr_jax.data.frames import Frames
from vhr_jax.labels import LabelConfig
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import scene_view
from vhr_jax.sense.observe import SenseConfig
from vhr_jax.sim import xpbd
from vhr_jax.tasks import registry
from vhr_jax.tasks import scene as scene_lib
from vhr_jax.tasks.registry import Task, TaskConfig
from vhr_jax.tasks.splits import PAPER_PRIMITIVE_TRAJECTORIES, PAPER_TRAJECTORIES, Split, held_out, scene_keys

#: Version of the on-disk format and of the content recipe; part of every hash. 2: the body's hand
#: is a capsule (``tasks.body``), which changes every dressing and bathing scene.
FORMAT_VERSION = 2
#: Hex digits of ``spec_hash`` (64 bits: no collision among any plausible number of sets).
HASH_DIGITS = 16
FRAMES_FILE = "frames.npz"
META_FILE = "meta.json"
#: Prefix of the temporary directories a set is written into before its rename.
TMP_PREFIX = ".tmp-"
#: Frames between two observed frames of the paper presets: consecutive 60 Hz frames are nearly
#: the same (a departure: the paper does not say which frames it evaluates).
PAPER_FRAME_STRIDE = 10
#: Scenes per vmapped call of the paper presets (B x T x P positions live at once).
PAPER_BATCH = 8
#: Frames of each scene observed at once (``EvalSetSpec.observe_batch``). All 160 frames of a
#: dressing trajectory at stride 5 at once, for 10 scenes, asked an H100 for 138 GiB.
OBSERVE_BATCH = 16
#: The smoke preset: frames per trajectory (bathing's fastest smoke speed allows no fewer),
#: trajectories and stride.
SMOKE_MAX_FRAMES = 40
SMOKE_TRAJECTORIES = 2
SMOKE_FRAME_STRIDE = 10
ON_OVERFLOW = ("raise", "record")
#: Compiled batch observers kept per process (one per spec content and batch size).
COMPILED_CACHE_SIZE = 8


class EvalSetError(ValueError):
    """An evaluation set on disk that cannot be used (unreadable, or not what meta.json says)."""


@dataclasses.dataclass(frozen=True)
class EvalSetSpec:
    """What an evaluation set holds (static; every field but `batch` and `on_overflow` is content).

    Attributes:
      task: the task.
      split: the split (validation or test; train is allowed).
      trajectories: scenes 0..trajectories-1 of the split.
      frame_stride: observe every k-th frame of each trajectory, from frame k-1 on.
      seed: the seed of ``scene_keys``.
      task_config: the task's config (its ``trajectory.max_frames`` is T).
      sense: observation settings.
      labels: label settings.
      batch: scenes simulated per vmapped call (memory ~ batch x T x P; not content).
      observe_batch: frames of a scene observed at once (memory ~ batch x observe_batch x one
        frame's rendering, some 90 MB at dressing size; not content: the same frames either way,
        to float32 rounding, as for `batch`).
      on_overflow: "raise" (default) or "record" an observation overflow (not content: a set
        that raised has no content).
    """

    task: Task
    split: Split
    trajectories: int
    frame_stride: int
    seed: int
    task_config: TaskConfig
    sense: SenseConfig
    labels: LabelConfig = LabelConfig()
    batch: int = PAPER_BATCH
    on_overflow: Literal["raise", "record"] = "raise"
    observe_batch: int = OBSERVE_BATCH

    def __post_init__(self):
        object.__setattr__(self, "task", Task(self.task))
        object.__setattr__(self, "split", Split(self.split))
        errors = []
        for name in ("trajectories", "frame_stride", "batch", "observe_batch"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                errors.append(f"{name} must be an int >= 1, got {value!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            errors.append(f"seed must be an int >= 0, got {self.seed!r}")
        expected = type(registry.default_config(self.task))
        if not isinstance(self.task_config, expected):
            errors.append(f"task_config of task {self.task.name} must be a {expected.__name__}, "
                          f"got {type(self.task_config).__name__}")
        elif isinstance(self.frame_stride, int) and self.frame_stride > self.max_frames:
            errors.append(f"frame_stride {self.frame_stride} exceeds the task's max_frames {self.max_frames}: "
                          "no frame would be observed")
        if not isinstance(self.sense, SenseConfig):
            errors.append(f"sense must be a SenseConfig, got {type(self.sense).__name__}")
        if not isinstance(self.labels, LabelConfig):
            errors.append(f"labels must be a LabelConfig, got {type(self.labels).__name__}")
        if self.on_overflow not in ON_OVERFLOW:
            errors.append(f"on_overflow must be one of {ON_OVERFLOW}, got {self.on_overflow!r}")
        if errors:
            raise ValueError("invalid EvalSetSpec: " + "; ".join(errors))

    @property
    def max_frames(self) -> int:
        """T, the padded trajectory length of the task config."""
        return int(self.task_config.trajectory.max_frames)

    @property
    def frames(self) -> np.ndarray:
        """(K,) int32 frames observed in every trajectory: stride-1, 2*stride-1, ... < T."""
        return np.arange(self.frame_stride - 1, self.max_frames, self.frame_stride, dtype=np.int32)

    @property
    def name(self) -> str:
        """The set's directory name, ``<task>-<split>-<hash>``."""
        return f"{self.task.name.lower()}-{self.split.name.lower()}-{spec_hash(self)}"


def _config_repr(config) -> str:
    text = repr(config)
    if " at 0x" in text:  # an object's default repr holds its address: not the same next run
        raise ValueError(f"config repr is not deterministic (holds an object address): {text}")
    return text


def spec_fields(spec: EvalSetSpec) -> dict:
    """The content fields of a spec as JSON-ready values (configs as their reprs)."""
    return {
        "task": spec.task.name.lower(),
        "split": spec.split.name.lower(),
        "trajectories": int(spec.trajectories),
        "frame_stride": int(spec.frame_stride),
        "seed": int(spec.seed),
        "task_config": _config_repr(spec.task_config),
        "sense": _config_repr(spec.sense),
        "labels": _config_repr(spec.labels),
    }


def spec_hash(spec: EvalSetSpec) -> str:
    """Hex digest of the spec's content fields and ``FORMAT_VERSION`` (not `batch`, `observe_batch`,
    `on_overflow`).

    The configs enter through their reprs: frozen dataclasses of floats (shortest round-trip
    repr), ints, strings, tuples and nested such dataclasses, the same in every run.
    """
    text = json.dumps({"format_version": FORMAT_VERSION, **spec_fields(spec)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:HASH_DIGITS]


def set_path(root, spec: EvalSetSpec) -> Path:
    """``<root>/<task>-<split>-<hash>``, the directory of the spec's set."""
    return Path(root) / spec.name


def make_batch_observer(spec: EvalSetSpec) -> Callable:
    """``keys (B, 2) -> batch outputs``: make, simulate, view and observe B scenes (pure; jit it).

    Returns a function of B keys giving a dict of
      frames: ``Frames`` (B, K) of the observed frames (``valid`` from the labels);
      info: ``ObservationInfo`` (B, K);
      healthy: (B, K) bool, the simulation was healthy at the frame (not blown up);
      frame_count: (B,) int32 frames of each trajectory;
      state: the final ``ClothState`` (B, ...);
      neighbor_overflow: (B, T) bool (``Rollout.neighbor_overflow``).
    """
    task, split, config = spec.task, spec.split, spec.task_config
    solver = registry.solver_config(task, config)
    make = registry.scene_maker(task, split, config)
    cloth = registry.cloth_model(task, config)  # the same in every scene: shared, not batched
    frames = jnp.asarray(spec.frames)

    def one(key, index):
        scene = make(key)
        state, rollout = scene_lib.simulate(scene, config=solver, cloth=cloth)
        view = scene_view.view_scene(spec.sense, scene, scene_view.task_meshes(task, scene))
        obs, info, labels = scene_view.observe_rollout(spec.sense, scene, view, rollout, frames, spec.labels,
                                                       frames_at_once=spec.observe_batch)
        record = frames_lib.from_labels(obs, labels, index, frames, int(task))
        return {"frames": record, "info": info, "healthy": rollout.contacts.valid[frames],
                "frame_count": scene.frame_count, "state": state,
                "neighbor_overflow": rollout.neighbor_overflow}

    return jax.vmap(one)


@functools.lru_cache(maxsize=COMPILED_CACHE_SIZE)
def _compiled(spec: EvalSetSpec):
    """The compiled batch observer of B = ``spec.batch`` scenes (cached: a rebuild in the same
    process, another seed or another `on_overflow` does not compile again)."""
    keys = jax.eval_shape(lambda: scene_keys(spec.task, spec.split, spec.batch, spec.seed))
    index = jax.ShapeDtypeStruct((spec.batch,), jnp.int32)
    return jax.jit(make_batch_observer(spec)).lower(keys, index).compile()


def _overflowed(info) -> np.ndarray:
    """Frames past some observation capacity (what ``check_observation_info`` raises on)."""
    return np.asarray(info.object_overflow | info.cloth_overflow | info.cloth_pixel_overflow
                      | info.raster_pair_overflow | (info.dropped > 0) | (info.raster_overflow > 0))


def build(spec: EvalSetSpec, *, log: Callable[[str], None] | None = None) -> Frames:
    """Simulates and observes every scene of the spec (see the module docstring).

    Args:
      spec: the set.
      log: called with progress lines (None: silent).

    Returns:
      ``Frames`` (F, N): scene-major, frames in order, only frames inside their trajectory.

    Raises:
      SimulationError: a self-collision neighbour list overflowed.
      CapacityError: an observation overflowed and ``spec.on_overflow == "raise"``.
    """
    log = log or (lambda line: None)
    count = int(spec.trajectories)
    batch = min(int(spec.batch), count)
    chunks = -(-count // batch)
    keys = scene_keys(spec.task, spec.split, count, spec.seed)
    padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], chunks * batch - count, axis=0)])
    indices = jnp.concatenate([jnp.arange(count), jnp.full((chunks * batch - count,), count - 1)]).astype(jnp.int32)
    solver = registry.solver_config(spec.task, spec.task_config)

    t0 = time.perf_counter()
    # What the compiled code depends on: not the seed, the scene count or `on_overflow`, and of the
    # split only whether it is held out (the keys are inputs): training-fit and validation sets
    # share one program.
    program_split = Split.TEST if held_out(spec.split) else Split.TRAIN
    run = _compiled(dataclasses.replace(spec, split=program_split, trajectories=batch, seed=0, batch=batch,
                                        on_overflow="raise"))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    parts, blown, stopped, overflow_frames = [], [], [], 0
    for c in range(chunks):
        real = min(batch, count - c * batch)  # rows past it repeat the last key: padding
        out = jax.device_get(run(padded[c * batch:(c + 1) * batch], indices[c * batch:(c + 1) * batch]))
        out = jax.tree.map(lambda leaf: leaf[:real], out)
        # check_rollout reads only the neighbour overflow of the rollout: the (B, T, P, 3)
        # positions and contacts are not brought to the host.
        overflow_only = xpbd.Rollout(x=None, max_speed=None, contacts=None, neighbor_overflow=out["neighbor_overflow"])
        seeds = np.arange(c * batch, c * batch + real)
        report = xpbd.check_rollout(out["state"], overflow_only, solver, seeds=seeds)
        blown += report["blown_up_scenes"]
        stopped += [(int(seeds[i]), int(out["state"].stop_frame[i])) for i in np.flatnonzero(out["state"].stopped)]
        inside = spec.frames[None, :] < np.asarray(out["frame_count"])[:, None]  # (B, K)
        checked = inside & np.asarray(out["healthy"])
        overflowed = _overflowed(out["info"]) & checked
        if overflowed.any():
            if spec.on_overflow == "raise":
                observe_lib.check_observation_info(jax.tree.map(lambda a: np.asarray(a)[checked], out["info"]),
                                                   spec.sense)
            overflow_frames += int(overflowed.sum())
        record = out["frames"]
        parts.append(jax.tree.map(lambda leaf: np.asarray(leaf)[inside], record))
    run_s = time.perf_counter() - t0
    flat = {name: np.concatenate([frames_lib.to_numpy(p)[name] for p in parts]) for name in frames_lib.to_numpy(parts[0])}
    result = frames_lib.from_numpy(flat)
    valid = int(np.sum(flat["valid"]))
    log(f"{spec.name}: {result.count} frames of {count} trajectories, {valid} valid; "
        f"{len(blown)} scenes blew up {blown}; {len(stopped)} stopped by the force limit (scene, frame) "
        f"{stopped}; {overflow_frames} frames overflowed; "
        f"compile {compile_s:.1f} s, run {run_s:.1f} s")
    return result


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync_write(path: Path, write: Callable) -> None:
    with open(path, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())


def save(root, spec: EvalSetSpec, frames: Frames) -> Path:
    """Writes a set atomically (temporary directory, then rename); replaces an existing one.

    Returns:
      The set's directory.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = set_path(root, spec)
    tmp = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{final.name}-", dir=root))
    try:
        arrays = frames_lib.to_numpy(frames)
        _fsync_write(tmp / FRAMES_FILE, lambda f: np.savez(f, **arrays))
        meta = {
            "format_version": FORMAT_VERSION,
            "spec": spec_fields(spec),
            "spec_hash": spec_hash(spec),
            "frames_sha256": _sha256(tmp / FRAMES_FILE),
            "frame_count": int(frames.count),
            "valid_frame_count": int(np.sum(arrays["valid"])),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "jax_version": jax.__version__,
            "backend": jax.default_backend(),
        }
        _fsync_write(tmp / META_FILE, lambda f: f.write(json.dumps(meta, indent=2).encode()))
        old = None
        if final.exists():
            # rename() cannot replace a non-empty directory: move the old set aside first.
            old = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{final.name}-old-", dir=root))
            os.replace(final, old / final.name)
        try:
            os.replace(tmp, final)
        except OSError:
            if not final.is_dir():
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # a concurrent build of the same spec got there first
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load(root, spec: EvalSetSpec) -> Frames | None:
    """The spec's set from `root`, or None if it was never written.

    Raises:
      EvalSetError: naming the path, if meta.json or frames.npz is missing or unreadable, the
        sha256 of frames.npz is not the one in meta.json, or the contents disagree with it.
    """
    path = set_path(root, spec)
    if not path.is_dir():
        return None
    meta_path, frames_path = path / META_FILE, path / FRAMES_FILE
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise EvalSetError(f"evaluation set {path}: cannot read {META_FILE}: {e}") from e
    if meta.get("spec_hash") != spec_hash(spec) or meta.get("format_version") != FORMAT_VERSION:
        raise EvalSetError(f"evaluation set {path}: {META_FILE} names spec hash {meta.get('spec_hash')!r} "
                           f"(format {meta.get('format_version')!r}), expected {spec_hash(spec)!r} "
                           f"(format {FORMAT_VERSION})")
    try:
        digest = _sha256(frames_path)
    except OSError as e:
        raise EvalSetError(f"evaluation set {path}: cannot read {FRAMES_FILE}: {e}") from e
    if digest != meta.get("frames_sha256"):
        raise EvalSetError(f"evaluation set {path}: {frames_path} has sha256 {digest}, "
                           f"{META_FILE} says {meta.get('frames_sha256')}: the file is corrupt")
    try:
        with np.load(frames_path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        frames = frames_lib.from_numpy(arrays)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise EvalSetError(f"evaluation set {path}: cannot load {frames_path}: {e}") from e
    if frames.count != meta.get("frame_count"):
        raise EvalSetError(f"evaluation set {path}: {frames.count} frames, {META_FILE} says {meta.get('frame_count')}")
    return frames


def load_or_build(root, spec: EvalSetSpec, *, log: Callable[[str], None] = print) -> Frames:
    """The spec's set from `root`; built and saved if absent, rebuilt (with a warning) if corrupt."""
    try:
        frames = load(root, spec)
    except EvalSetError as e:
        warnings.warn(f"{e}; rebuilding it", RuntimeWarning, stacklevel=2)
        frames = None
    if frames is not None:
        log(f"loaded {set_path(root, spec)} ({frames.count} frames)")
        return frames
    frames = build(spec, log=log)
    path = save(root, spec, frames)
    log(f"saved {path}")
    return frames


def paper_trajectories(task: Task, split: Split) -> int:
    """The paper's trajectory count of a task's split (primitive shapes has its own table)."""
    table = PAPER_PRIMITIVE_TRAJECTORIES if Task(task) == Task.PRIMITIVE_SHAPES else PAPER_TRAJECTORIES
    return table[Split(split)]


def paper_spec(task: Task, split: Split, *, frame_stride: int = PAPER_FRAME_STRIDE, seed: int = 0,
               batch: int = PAPER_BATCH, on_overflow: Literal["raise", "record"] = "raise") -> EvalSetSpec:
    """The paper-sized set: 60 validation / 30 test trajectories (primitive shapes 200 / 90).

    Full-resolution task config (``default_config``), the default camera and capacities.
    """
    return EvalSetSpec(task=Task(task), split=Split(split), trajectories=paper_trajectories(task, split),
                       frame_stride=frame_stride, seed=seed, task_config=registry.default_config(task),
                       sense=SenseConfig(), labels=LabelConfig(), batch=batch, on_overflow=on_overflow)


def smoke_spec(task: Task, split: Split, *, trajectories: int = SMOKE_TRAJECTORIES,
               frame_stride: int = SMOKE_FRAME_STRIDE, max_frames: int = SMOKE_MAX_FRAMES,
               seed: int = 0) -> EvalSetSpec:
    """A CPU-sized set: the smoke task config squeezed into `max_frames` frames, the smoke camera."""
    config = registry.scaled_config(registry.smoke_config(task), max_frames=max_frames)
    return EvalSetSpec(task=Task(task), split=Split(split), trajectories=trajectories, frame_stride=frame_stride,
                       seed=seed, task_config=config, sense=scene_view.smoke_config(), labels=LabelConfig(),
                       batch=trajectories)


__all__ = ["EvalSetSpec", "EvalSetError", "FORMAT_VERSION", "spec_hash", "spec_fields", "set_path",
           "make_batch_observer", "build", "save", "load", "load_or_build", "paper_spec", "paper_trajectories",
           "smoke_spec"]
