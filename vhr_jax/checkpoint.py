"""Training checkpoints over orbax: atomic saves, checksums, own retention, fallback on restore.

On-disk layout of ``directory``: one folder per committed step, ``<step>/`` (a plain integer),
written by orbax into ``<step>.orbax-checkpoint-tmp`` and renamed when complete, so a killed
save never leaves a folder that looks committed. Inside it, ``state/`` is the pytree as an
orbax OCDBT/zarr array store (data files under ``state/ocdbt.process_0/d/``) and
``meta/metadata`` is our JSON record of the step: ``step``, ``config_hash``, ``metrics``,
``sha256`` (of the bytes of every leaf, in tree-flatten order) and ``leaves`` (dtype and shape
of each); both items sit in the same atomic commit. Next to the steps, ``best.json`` names the
step with the lowest ``metrics["val_loss"]`` (replaced atomically), and ``rejected/<step>/``
holds checkpoints that failed to restore and were then superseded by a newer save.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

#: Marks a step folder orbax has not committed: ``<step>.orbax-checkpoint-tmp`` in orbax 0.12,
#: ``<step>.orbax-checkpoint-tmp-<timestamp>`` in older releases; matched as a substring.
TMP_SUFFIX = ".orbax-checkpoint-tmp"
#: Composite item names inside a step folder.
STATE_ITEM = "state"
META_ITEM = "meta"
#: File in ``directory`` naming the best step; ``rejected/`` holds superseded bad steps.
BEST_FILE = "best.json"
REJECTED_DIR = "rejected"
#: A step folder is renamed to this before deletion, so a kill mid-delete leaves no half step.
TRASH_SUFFIX = ".deleting"
#: Version of the JSON record in ``meta/metadata``.
FORMAT_VERSION = 1
#: Metric that ranks steps for ``best_step`` (lower is better).
BEST_METRIC = "val_loss"
#: Longest reason quoted per step in warnings and errors; the full chain is in ``__cause__``.
REASON_MAX_CHARS = 500

_STEP_NAME = re.compile(r"\d+")
_HEX = re.compile(r"[0-9a-fA-F]+")


class CheckpointError(RuntimeError):
    """A checkpoint cannot be saved or restored; the message names the step(s) and why."""


class ConfigMismatchError(CheckpointError):
    """A checkpoint was written by a different config than this run's."""


class CheckpointWarning(UserWarning):
    """A checkpoint was skipped, removed or set aside, or could not be fully verified."""


class Checkpoints:
    """Saves and restores one training run's pytree state at integer steps.

    Each ``save`` writes the whole ``state`` pytree (params, optax state, raw ``uint32`` PRNG
    keys from ``jax.random.key_data`` or typed keys, int counters, ``flax.struct`` dataclasses)
    plus a JSON record through one orbax ``Checkpointer`` over a ``CompositeCheckpointHandler``
    per step folder. Retention and the best-step record are ours, not orbax's: orbax's
    ``max_to_keep`` with ``best_fn`` can delete the newest step (see the project's NOTES).

    Retention: after each committed save the newest ``keep`` steps and the best step by
    ``metrics["val_loss"]`` (lower is better; steps without a finite val_loss are never best)
    are kept and every other step is deleted.

    Restore: ``restore_latest`` tries steps from newest to oldest and returns the first that
    restores against the target with a matching checksum, warning about each one skipped. A
    step written by another config raises ``ConfigMismatchError`` at once (a warning with
    ``allow_config_change=True``), because silently resuming across a config change is the
    error we most want to avoid.

    Limitations:
        One writer: the JSON files and deletions are not coordinated across hosts, so in a
        multi-process run only process 0 writes (host copies of the state) and the others open
        the store with ``writer=False`` after it, to restore.
        The checksum costs one host copy and one sha256 pass over the state per save and per
        restore. It is verified only when every restored leaf has its stored dtype (orbax casts
        to the target's dtype otherwise; that case warns). Python scalars in the state restore
        as Python scalars only if the target holds a Python scalar there.
    """

    def __init__(
        self,
        *,
        directory: str | os.PathLike,
        config_hash: str,
        keep: int = 2,
        async_save: bool = False,
        allow_config_change: bool = False,
        writer: bool = True,
    ):
        """Opens (creating if needed) a checkpoint directory and removes killed saves' leftovers.

        Args:
            directory: folder holding this run's step folders.
            config_hash: hex string identifying the run's config, stored with every step and
                compared on restore.
            keep: number of newest steps kept (>= 1), in addition to the best step.
            async_save: write array data in a background thread; ``save`` returns after the
                device-to-host copy. Call ``wait`` or ``close`` before exiting.
            allow_config_change: restore steps written by another config with a warning
                instead of raising ``ConfigMismatchError``.
            writer: False opens the store read-only (no clean-up, no saves): the other
                processes of a multi-process run, which restore what process 0 writes. In a
                multi-process run every process's orbax calls act alone (no cross-host barrier),
                so save host copies of the state on the writer only.

        Raises:
            ValueError: ``keep`` < 1 or ``config_hash`` not a non-empty hex string.
        """
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"keep must be an int >= 1, got {keep!r}")
        if not isinstance(config_hash, str) or not _HEX.fullmatch(config_hash):
            raise ValueError(f"config_hash must be a non-empty hex string, got {config_hash!r}")
        self._directory = Path(directory).absolute()
        self._config_hash = config_hash.lower()
        self._keep = keep
        self._async = async_save
        self._allow_config_change = allow_config_change
        self._writer = bool(writer)
        if self._writer:
            self._directory.mkdir(parents=True, exist_ok=True)
            self._remove_leftovers()
        elif not self._directory.is_dir():
            raise CheckpointError(f"{self._directory} does not exist (a read-only store opens an existing one)")
        if jax.process_count() > 1:
            # Each process on its own: process 0 writes host copies, the others only read.
            me = jax.process_index()
            mp = ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me},
                                                    barrier_sync_key_prefix=f"vhr_jax_ckpt_{me}")
            handler = ocp.CompositeCheckpointHandler(
                composite_options=ocp.CompositeOptions(multiprocessing_options=mp),
                **{STATE_ITEM: ocp.StandardCheckpointHandler(multiprocessing_options=mp),
                   META_ITEM: ocp.JsonCheckpointHandler(multiprocessing_options=mp)})
            kwargs = {"multiprocessing_options": mp}
        else:
            handler, kwargs = ocp.CompositeCheckpointHandler(), {}
        self._checkpointer = (ocp.AsyncCheckpointer(handler, **kwargs) if async_save
                              else ocp.Checkpointer(handler, **kwargs))
        # Steps that failed to restore in this session: a later save at or before them may
        # set them aside instead of refusing to overwrite.
        self._failed: set[int] = set()
        # (step, metrics) of a save that may still be in flight; finalised once committed.
        self._pending: tuple[int, dict[str, float]] | None = None
        self._best = self._scan_best()
        if self._writer:
            self._write_best()

    @property
    def directory(self) -> Path:
        """The checkpoint directory (absolute)."""
        return self._directory

    # Saving ------------------------------------------------------------------------------------

    def save(self, step: int, state: Any, *, metrics: Mapping[str, float]) -> None:
        """Saves ``state`` as step ``step``, then applies retention (after commit, if async).

        Args:
            step: training step, larger than every committed step except ones that failed to
                restore in this session (those are moved to ``rejected/`` with a warning).
            state: any pytree orbax's ``StandardSave`` accepts.
            metrics: scalar metrics of this step, stored in the JSON record; a finite
                ``val_loss`` makes the step a candidate for ``best_step``.

        Raises:
            CheckpointError: ``step`` is not after the latest good committed step.
            TypeError, ValueError: a bad ``step`` or a non-scalar metric.
        """
        self._check_writer("save")
        step = _check_step(step)
        metrics = _check_metrics(metrics)
        self._finish_pending()
        self._set_aside_superseded(step)
        host_leaves = _host_leaves(state)
        record = {
            "format_version": FORMAT_VERSION,
            "step": step,
            "config_hash": self._config_hash,
            "metrics": metrics,
            "sha256": _sha256(host_leaves),
            "leaves": [[str(leaf.dtype), list(leaf.shape)] for leaf in host_leaves],
        }
        args = ocp.args.Composite(
            **{STATE_ITEM: ocp.args.StandardSave(state), META_ITEM: ocp.args.JsonSave(record)}
        )
        self._checkpointer.save(self._step_dir(step), args=args)
        self._pending = (step, metrics)
        if not self._async:
            self._finish_pending()

    def discard_after(self, step: int) -> list[int]:
        """Deletes the committed steps newer than ``step``: call it on a store resumed at ``step``.

        A run that resumes from ``step`` of one store must drop what a second store (saved at
        the same steps, e.g. parameters only) wrote after it before the kill, or the resumed
        run's next save there is refused as not increasing.

        Args:
            step: the step training resumes from (0 for a fresh start).

        Returns:
            The deleted steps, ascending.
        """
        self._check_writer("discard steps")
        step = _check_step(step)
        self._finish_pending()
        newer = [s for s in self.steps() if s > step]
        for s in newer:
            self._delete(s)
            self._failed.discard(s)
        if self._best is not None and self._best[0] in newer:
            self._best = self._scan_best()
            self._write_best()
        return newer

    def wait(self) -> None:
        """Blocks until an async save has committed, then applies retention."""
        self._finish_pending()

    def close(self) -> None:
        """Waits for pending saves and releases orbax's resources."""
        self._finish_pending()
        self._checkpointer.close()

    def __enter__(self) -> Checkpoints:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # Listing -----------------------------------------------------------------------------------

    def steps(self) -> list[int]:
        """Committed steps on disk, ascending (uncommitted orbax tmp folders never appear)."""
        return sorted(
            int(p.name) for p in self._directory.iterdir() if _STEP_NAME.fullmatch(p.name) and p.is_dir()
        )

    def latest_step(self) -> int | None:
        """Newest committed step (whether or not it restores), or None if there is none."""
        steps = self.steps()
        return steps[-1] if steps else None

    def best_step(self) -> int | None:
        """Committed step with the lowest finite ``val_loss``, or None if no step has one."""
        return None if self._best is None else self._best[0]

    def metadata(self, step: int) -> dict[str, Any]:
        """The JSON record saved with ``step``.

        Returns:
            dict with ``step``, ``config_hash``, ``metrics``, ``sha256``, ``leaves`` and
            ``format_version``.

        Raises:
            CheckpointError: the step does not exist or its record is missing or unreadable.
        """
        step = _check_step(step)
        path = self._step_dir(step)
        if not path.is_dir():
            raise CheckpointError(f"no {self._where(step)}; steps: {self.steps()}")
        args = ocp.args.Composite(**{META_ITEM: ocp.args.JsonRestore()})
        try:
            record = self._checkpointer.restore(path, args=args)[META_ITEM]
            missing = {"step", "config_hash", "metrics", "sha256", "leaves"} - set(record)
        except Exception as e:
            raise CheckpointError(f"{self._where(step)}: metadata unreadable: {_reason(e)}") from e
        if missing:
            raise CheckpointError(f"{self._where(step)}: metadata lacks {sorted(missing)}")
        if record["step"] != step:
            raise CheckpointError(f"{self._where(step)}: metadata says step {record['step']}")
        return dict(record)

    # Restoring ---------------------------------------------------------------------------------

    def restore(self, step: int, abstract_state: Any) -> Any:
        """Restores ``step`` into the structure, shapes and dtypes of ``abstract_state``.

        Args:
            step: a committed step.
            abstract_state: target pytree of ``jax.ShapeDtypeStruct`` or concrete arrays, with
                the saved state's structure (without a target, orbax turns optax states into
                lists). Non-array leaves (static dataclass fields) come from the target.

        Returns:
            The restored pytree, bitwise equal to what was saved. Arrays whose target names no
            placement (a ``ShapeDtypeStruct`` without sharding, an uncommitted array) come back
            uncommitted on the default device, like freshly computed ones: orbax returns
            committed arrays, which jit keys apart from uncommitted ones and so compiles again.

        Raises:
            ConfigMismatchError: the step was written by another config (unless allowed).
            CheckpointError: the step is missing, its metadata is missing, orbax fails
                (truncated data, shape or structure mismatch: orbax's message is quoted) or
                the checksum differs.
        """
        step = _check_step(step)
        record = self.metadata(step)
        self._check_config(step, record)
        args = ocp.args.Composite(**{STATE_ITEM: ocp.args.StandardRestore(abstract_state)})
        try:
            state = self._checkpointer.restore(self._step_dir(step), args=args)[STATE_ITEM]
        except Exception as e:
            raise CheckpointError(f"{self._where(step)} does not restore: {_reason(e)}") from e
        host_leaves = self._verify(step, record, state)
        return _uncommit_unplaced(abstract_state, state, host_leaves)

    def restore_latest(self, abstract_state: Any) -> tuple[int, Any] | None:
        """Restores the newest step that restores cleanly, warning about each newer one skipped.

        Args:
            abstract_state: target pytree, as for ``restore``.

        Returns:
            ``(step, state)``, or None if the directory holds no committed step.

        Raises:
            ConfigMismatchError: the newest readable step was written by another config.
            CheckpointError: steps exist but none restores; lists every step and its reason.
        """
        self._finish_pending()
        failures = []
        for step in reversed(self.steps()):
            try:
                return step, self.restore(step, abstract_state)
            except ConfigMismatchError:
                raise
            except CheckpointError as e:
                self._failed.add(step)
                failures.append(str(e))
                warnings.warn(f"{e}; skipping this step", CheckpointWarning, stacklevel=2)
        if not failures:
            return None
        tried = "\n  ".join(failures)
        raise CheckpointError(f"no checkpoint in {self._directory} restores ({len(failures)} tried):\n  {tried}")

    # Internals ---------------------------------------------------------------------------------

    def _check_writer(self, what: str) -> None:
        if not self._writer:
            raise CheckpointError(f"{self._directory} is open read-only (writer=False): cannot {what}")

    def _step_dir(self, step: int) -> Path:
        return self._directory / str(step)

    def _where(self, step: int) -> str:
        return f"checkpoint step {step} in {self._directory}"

    def _check_config(self, step: int, record: Mapping[str, Any]) -> None:
        stored = str(record["config_hash"]).lower()
        if stored == self._config_hash:
            return
        message = f"{self._where(step)} was written by config {stored}, this run's config is {self._config_hash}"
        if not self._allow_config_change:
            raise ConfigMismatchError(f"{message}; use a new output directory or pass allow_config_change=True")
        warnings.warn(f"{message}; restoring it as allow_config_change=True", CheckpointWarning, stacklevel=3)

    def _verify(self, step: int, record: Mapping[str, Any], state: Any) -> list[np.ndarray]:
        """Checks leaf count, dtypes, shapes and checksum; returns the host copies of the leaves."""
        where = self._where(step)
        try:
            stored = [[str(dtype), list(shape)] for dtype, shape in record["leaves"]]
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{where}: malformed 'leaves' in metadata: {_reason(e)}") from e
        host_leaves = _host_leaves(state)
        restored = [[str(leaf.dtype), list(leaf.shape)] for leaf in host_leaves]
        if len(stored) != len(restored):
            raise CheckpointError(f"{where} restored {len(restored)} leaves, its metadata lists {len(stored)}")
        if stored != restored:
            # Orbax casts to the target's dtype; the stored bytes can no longer be compared.
            warnings.warn(
                f"{where}: checksum not verified, the target's dtypes differ from the stored ones",
                CheckpointWarning,
                stacklevel=3,
            )
            return host_leaves
        digest = _sha256(host_leaves)
        if digest != record["sha256"]:
            raise CheckpointError(
                f"{where}: checksum mismatch, the restored data differ from what was saved "
                f"(sha256 {digest[:12]}..., saved {str(record['sha256'])[:12]}...)"
            )
        return host_leaves

    def _finish_pending(self) -> None:
        """Once the last save has committed: update the best record, then delete old steps."""
        if self._pending is None:
            return
        step, metrics = self._pending
        # Cleared first: if the background commit failed, the error is raised once, not forever.
        self._pending = None
        if self._async:
            self._checkpointer.wait_until_finished()
        steps = self.steps()
        loss = metrics.get(BEST_METRIC)
        improves = loss is not None and math.isfinite(loss) and (self._best is None or loss < self._best[1])
        if improves and step in steps:
            self._best = (step, loss)
            self._write_best()
        kept = set(steps[-self._keep:])
        if self._best is not None:
            kept.add(self._best[0])
        for old in steps:
            if old not in kept:
                self._delete(old)

    def _delete(self, step: int) -> None:
        path = self._step_dir(step)
        trash = path.with_name(path.name + TRASH_SUFFIX)
        # The rename takes the step off the list atomically; the rmtree may be interrupted.
        os.replace(path, trash)
        shutil.rmtree(trash)

    def _set_aside_superseded(self, step: int) -> None:
        """Moves steps >= ``step`` that failed to restore into ``rejected/``; refuses good ones."""
        later = [s for s in self.steps() if s >= step]
        if not later:
            return
        good = [s for s in later if s not in self._failed]
        if good:
            raise CheckpointError(
                f"cannot save step {step} in {self._directory}: committed step(s) {good} are not "
                "older and did not fail to restore; steps must increase (resume with "
                "restore_latest() or discard_after(), or use a new output directory)"
            )
        rejected = self._directory / REJECTED_DIR
        rejected.mkdir(exist_ok=True)
        for s in later:
            target = rejected / str(s)
            if target.exists():
                shutil.rmtree(target)
            os.replace(self._step_dir(s), target)
            self._failed.discard(s)
            warnings.warn(
                f"{self._where(s)} failed to restore and is superseded by step {step}; moved it to {target}",
                CheckpointWarning,
                stacklevel=3,
            )
        if self._best is not None and self._best[0] in later:
            self._best = self._scan_best()
            self._write_best()

    def _scan_best(self) -> tuple[int, float] | None:
        """Best step from the records on disk; survives a kill between a commit and best.json."""
        best = None
        for step in self.steps():
            try:
                loss = self.metadata(step)["metrics"].get(BEST_METRIC)
            except (CheckpointError, AttributeError):
                continue  # an unreadable record cannot make its step the best
            if isinstance(loss, (int, float)) and math.isfinite(loss) and (best is None or loss < best[1]):
                best = (step, float(loss))
        return best

    def _write_best(self) -> None:
        path = self._directory / BEST_FILE
        if self._best is None:
            path.unlink(missing_ok=True)
            return
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w") as f:
            f.write(json.dumps({"step": self._best[0], BEST_METRIC: self._best[1]}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def _remove_leftovers(self) -> None:
        """Deletes orbax tmp folders of killed saves and our own interrupted deletions."""
        for path in self._directory.iterdir():
            if TMP_SUFFIX in path.name and path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
                warnings.warn(
                    f"removed {path}: an uncommitted checkpoint left by an interrupted save",
                    CheckpointWarning,
                    stacklevel=3,
                )
            elif path.name.endswith(TRASH_SUFFIX) and path.is_dir():
                shutil.rmtree(path)
            elif path.name == BEST_FILE + ".tmp":
                path.unlink()


def _check_step(step: Any) -> int:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)):
        raise TypeError(f"step must be an int, got {type(step).__name__} {step!r}")
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    return int(step)


def _check_metrics(metrics: Any) -> dict[str, float]:
    if not isinstance(metrics, Mapping):
        raise TypeError(f"metrics must be a mapping of str to float, got {type(metrics).__name__}")
    checked = {}
    for name, value in metrics.items():
        if not isinstance(name, str):
            raise TypeError(f"metric names must be str, got {name!r}")
        try:
            checked[name] = float(value)
        except (TypeError, ValueError) as e:
            raise TypeError(f"metrics[{name!r}] must be a scalar, got {value!r}") from e
    return checked


def _host_leaves(tree: Any) -> list[np.ndarray]:
    """Leaves in tree-flatten order as contiguous host arrays (typed PRNG keys as key data)."""
    leaves = []
    for leaf in jax.tree.leaves(tree):
        if _is_prng_key(leaf):
            leaf = jax.random.key_data(leaf)
        leaves.append(np.asarray(leaf, order="C"))  # not ascontiguousarray: it makes 0-d arrays 1-d
    return leaves


def _is_prng_key(leaf: Any) -> bool:
    return isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _uncommit_unplaced(target: Any, state: Any, host_leaves: list[np.ndarray]) -> Any:
    """Re-creates, from their host copies, the committed leaves whose target names no placement."""
    target_leaves = jax.tree.leaves(target)
    leaves, treedef = jax.tree.flatten(state)
    if len(target_leaves) != len(leaves):
        return state
    out = []
    for want, leaf, host in zip(target_leaves, leaves, host_leaves):
        unplaced = (isinstance(want, jax.ShapeDtypeStruct) and want.sharding is None) or (
            isinstance(want, jax.Array) and not want.committed
        )
        if unplaced and isinstance(leaf, jax.Array) and leaf.committed and not _is_prng_key(leaf):
            leaf = jax.device_put(host)
        out.append(leaf)
    return jax.tree.unflatten(treedef, out)


def _sha256(host_leaves: list[np.ndarray]) -> str:
    digest = hashlib.sha256()
    for leaf in host_leaves:
        digest.update(leaf.tobytes())
    return digest.hexdigest()


def _reason(error: BaseException) -> str:
    """First line of the innermost cause: TensorStore's outer message is a multi-page spec dump."""
    root = error
    while root.__cause__ is not None:
        root = root.__cause__
    lines = str(root).strip().splitlines() or [""]
    return f"{type(root).__name__}: {lines[0][:REASON_MAX_CHARS]}"
