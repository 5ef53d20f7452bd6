"""Evaluation like the paper: force MAE, relative error, contact F1 (beta from validation), combined MAE, and the baselines.

    python -m vhr_jax.evaluate runs/bathing-force runs/bathing-contact        # table of the test split
    python -m vhr_jax.evaluate runs/* --split validation --out results/        # Markdown + JSON files

Each run directory of ``python -m vhr_jax.train`` is evaluated on its fixed evaluation sets
(``vhr_jax.data.splits``, cached): a force run gives the force MAE on ground-truth contact points
[N] and the error relative to the mean ground-truth force; a contact run gives the contact F1 at
the threshold beta that maximises F1 on the validation set; a force run and a contact run of the
same task, family and input variant give the combined estimate's MAE over all cropped object
points. The baselines are fitted on a fixed set of training trajectories
(``data.fit_trajectories``): the constant force (median training force) and the neighbourhood
contact (nearest-cloth-distance threshold with the best training F1), and one not in the paper,
the gripper distance (the median training force by distance to the gripper point, in quantile
bins: ``baselines.make_gripper_distance``). Frames are grouped by task, so a task-agnostic run
fills one column per task.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import cli, metrics
from vhr_jax import config as config_lib
from vhr_jax.data.frames import Frames
from vhr_jax.models import baselines
from vhr_jax.models.common import Target
from vhr_jax.sense.observation import PointKind
from vhr_jax.tasks import Split, Task

#: Column names of the paper's tables, by task.
TASK_COLUMNS = {Task.DRESSING: "dressing", Task.BATHING: "bathing", Task.DISH_WASHING: "dish washing",
                Task.PRIMITIVE_SHAPES: "primitive shapes"}
#: Row name of the gripper-distance baseline (not in the paper's tables).
GRIPPER_DISTANCE_ROW = "Gripper distance"
#: The rows that are baselines (fitted on the training set, not trained).
BASELINE_ROWS = ("Constant", "Neighbourhood", GRIPPER_DISTANCE_ROW)
_FAMILY_NAMES = {config_lib.ModelChoice.GNN: "GNN", config_lib.ModelChoice.POINTNET2: "PointNet++",
                 config_lib.ModelChoice.MLP: "MLP"}


def model_name(config: config_lib.Config) -> str:
    """The paper's row name: "GNN-S", "PointNet++-A", "GNN-S-particle", ..."""
    suffix = "A" if config.data.task is config_lib.TaskChoice.AGNOSTIC else "S"
    name = f"{_FAMILY_NAMES[config.model.family]}-{suffix}"
    return name + ("-particle" if config.data.particles else "")


def object_mask(frames: Frames) -> np.ndarray:
    """(F, N) bool real object points."""
    return np.asarray(frames.obs.mask) & (np.asarray(frames.obs.kind) == int(PointKind.OBJECT))


def _by_task(frames: Frames):
    tasks = np.asarray(frames.task)
    return [(Task(int(t)), tasks == t) for t in np.unique(tasks)]


class RunEvaluation:
    """A trained run with its evaluation sets and predictions (computed on first use)."""

    def __init__(self, run_dir, *, log=print):
        from vhr_jax import train as train_lib

        self.run_dir = Path(run_dir)
        self.config = train_lib.load_config(self.run_dir)
        self.trainer = train_lib.trainer_for(self.config)
        self.model, self.params = train_lib.load_model(self.run_dir, trainer=self.trainer)
        self.root = train_lib.eval_root(self.config, self.run_dir)
        self.log = log
        self._frames, self._predictions = {}, {}

    @property
    def target(self) -> Target:
        return self.config.model.target

    def frames(self, split: Split) -> Frames:
        if split not in self._frames:
            trajectories = self.config.data.fit_trajectories if split == Split.TRAIN else None
            self._frames[split] = self.trainer.eval_frames(self.root, split, trajectories, log=self.log)
        return self._frames[split]

    def predictions(self, split: Split) -> tuple[np.ndarray, np.ndarray]:
        """(F, N) force [N] or contact probability, and (F, N) bool points to score."""
        if split not in self._predictions:
            frames = self.frames(split)
            value, usable = self.trainer.predictions(self.params, frames)
            if self.target is Target.CONTACT:
                value = np.where(usable, np.asarray(jax.nn.sigmoid(jnp.asarray(value))), 0.0)
            self._predictions[split] = (value, usable & object_mask(frames))
        return self._predictions[split]

    def beta(self) -> float:
        """The contact threshold with the best F1 on the validation set."""
        frames = self.frames(Split.VALIDATION)
        prob, mask = self.predictions(Split.VALIDATION)
        return metrics.choose_beta(prob, frames.force, mask, frames.valid)


def baseline_rows(run: RunEvaluation, split: Split) -> dict[str, dict[str, dict]]:
    """The baseline of the run's target fitted on its training set, scored on `split`, per task."""
    fit, frames = run.frames(Split.TRAIN), run.frames(split)
    fit_mask, mask = object_mask(fit), object_mask(frames)
    fit_valid = np.asarray(fit.valid)[:, None] & fit_mask
    rows = {}
    if run.target is Target.FORCE:
        def scored(pred):
            return {TASK_COLUMNS[t]: metrics.evaluate_predictions(
                pred[sel], None, np.asarray(frames.force)[sel], mask[sel], np.asarray(frames.valid)[sel])
                for t, sel in _by_task(frames)}

        params = baselines.fit_constant_force(fit.force, fit_valid)
        rows["Constant"] = scored(np.where(mask, float(params["force"]), 0.0))
        # Not in the paper: the median force by distance to the gripper (``baselines``), fitted on the
        # same training frames; what a model learns beyond it is more than "near the gripper".
        distance = jax.jit(jax.vmap(baselines.gripper_distance))
        params = baselines.fit_gripper_distance(distance(fit.obs), fit.force, fit_valid)
        model = baselines.make_gripper_distance()
        pred = jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))(params, frames.obs).value
        rows[GRIPPER_DISTANCE_ROW] = scored(np.where(mask, np.asarray(pred), 0.0))
    else:
        distance = jax.jit(jax.vmap(baselines.nearest_cloth_distance))
        params = baselines.fit_neighbourhood(distance(fit.obs), fit.force, fit_valid)
        near = (np.asarray(distance(frames.obs)) < float(params["threshold"])) & mask
        rows["Neighbourhood"] = {TASK_COLUMNS[t]: metrics.evaluate_predictions(
            None, near[sel].astype(np.float64), np.asarray(frames.force)[sel], mask[sel],
            np.asarray(frames.valid)[sel], beta=0.5) for t, sel in _by_task(frames)}
    return rows


def _split_rows(run: RunEvaluation, split: Split) -> tuple[dict, tuple[str, ...]]:
    frames = run.frames(split)
    value, mask = run.predictions(split)
    force, valid = np.asarray(frames.force), np.asarray(frames.valid)
    name = model_name(run.config)
    if run.target is Target.FORCE:
        ours = {TASK_COLUMNS[t]: metrics.evaluate_predictions(value[sel], None, force[sel], mask[sel], valid[sel])
                for t, sel in _by_task(frames)}
        metric_names = ("force_mae", "relative_error")
    else:
        beta = run.beta()
        ours = {TASK_COLUMNS[t]: metrics.evaluate_predictions(None, value[sel], force[sel], mask[sel], valid[sel],
                                                              beta=beta) for t, sel in _by_task(frames)}
        metric_names = ("f1", "precision", "recall")
    return {name: ours, **baseline_rows(run, split)}, metric_names


def evaluate_run(run_dir, splits=(Split.VALIDATION, Split.TEST), *, log=print, write: bool = True) -> dict:
    """Evaluates one run and its target's baseline on `splits`; writes ``eval.json`` and ``eval.md`` (if `write`).

    Args:
      run_dir: a run directory, or a ``RunEvaluation`` of one (its predictions are reused).

    Returns:
      {"model", "target", "beta" (contact runs, chosen on the validation split), "splits":
      {split name: {row name: {task column: metrics}}}, "markdown"}.
    """
    run = run_dir if isinstance(run_dir, RunEvaluation) else RunEvaluation(run_dir, log=log)
    record = {"model": model_name(run.config), "target": run.target.value, "splits": {}}
    if run.target is Target.CONTACT:
        record["beta"] = run.beta()
    parts = []
    for split in (Split(s) for s in splits):
        rows, metric_names = _split_rows(run, split)
        record["splits"][split.name.lower()] = rows
        columns = list(next(iter(rows.values())))
        parts += [f"{metrics.METRIC_LABELS.get(m, m)}, {split.name.lower()} split ({run.run_dir.name}):\n\n"
                  + metrics.results_table(rows, columns, m, digits=None) for m in metric_names]
    record["markdown"] = "\n\n".join(parts)
    if write:
        (run.run_dir / "eval.json").write_text(json.dumps(_jsonable(record), indent=2) + "\n")
        (run.run_dir / "eval.md").write_text(record["markdown"] + "\n")
    return record


def combined_rows(force_run: RunEvaluation, contact_run: RunEvaluation, split: Split) -> dict[str, dict]:
    """The combined estimate's metrics per task (force where the contact probability > beta)."""
    frames = force_run.frames(split)
    if frames.count != contact_run.frames(split).count:
        raise ValueError(f"{force_run.run_dir} and {contact_run.run_dir} were evaluated on different frames")
    force, fmask = force_run.predictions(split)
    prob, cmask = contact_run.predictions(split)
    mask = fmask & cmask
    beta = contact_run.beta()
    target, valid = np.asarray(frames.force), np.asarray(frames.valid)
    return {TASK_COLUMNS[t]: metrics.evaluate_predictions(force[sel], prob[sel], target[sel], mask[sel], valid[sel],
                                                          beta=beta) for t, sel in _by_task(frames)}


def evaluate_runs(run_dirs, split: Split = Split.TEST, *, log=print) -> dict:
    """The paper's tables over several runs: force MAE, relative error, contact F1, combined MAE.

    Returns:
      {"tables": {metric: results_json}, "markdown": str}.
    """
    runs = [RunEvaluation(d, log=log) for d in run_dirs]
    rows: dict[str, dict[str, dict]] = {}
    baseline: dict[str, dict[str, dict]] = {}
    for run in runs:
        record = evaluate_run(run, (split,), log=log, write=False)  # the run's own eval.json stays
        for name, cells in record["splits"][Split(split).name.lower()].items():
            table = baseline if name in BASELINE_ROWS else rows
            for column, values in cells.items():
                table.setdefault(name, {}).setdefault(column, {}).update(values)
    pairs = {}
    for run in runs:
        key = (run.config.model.family, run.config.data.task, run.config.data.particles, run.config.data.noise_m)
        pairs.setdefault(key, {})[run.target] = run
    for pair in pairs.values():
        if Target.FORCE in pair and Target.CONTACT in pair:
            name = model_name(pair[Target.FORCE].config)
            for column, cells in combined_rows(pair[Target.FORCE], pair[Target.CONTACT], split).items():
                rows[name][column]["combined_mae"] = cells["combined_mae"]
    everything = {**rows, **baseline}
    columns = [c for c in TASK_COLUMNS.values() if any(c in cells for cells in everything.values())]
    tables, parts = {}, []
    for metric in ("force_mae", "relative_error", "f1", "combined_mae"):
        present = {name: cells for name, cells in everything.items()
                   if any(metric in cells.get(c, {}) for c in columns)}
        if not present:
            continue
        reference = metrics.paper_reference(metric) if metric in ("force_mae", "f1", "relative_error") else None
        tables[metric] = metrics.results_json(present, columns, metric, reference=reference)
        label = metrics.METRIC_LABELS.get(metric, metric)
        note = " (the paper's in brackets)" if reference else ""
        parts.append(f"{label}, {Split(split).name.lower()} split{note}:\n\n"
                     + metrics.results_table(present, columns, metric, digits=None, reference=reference))
    return {"tables": tables, "markdown": "\n\n".join(parts)}


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return _jsonable(value.item())
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m vhr_jax.evaluate",
        description="Evaluate training runs like the paper: force MAE on contact points, relative error, "
                    "contact F1 with beta chosen on the validation set, the combined estimate's MAE, and "
                    "the constant-force and neighbourhood-contact baselines.")
    parser.add_argument("runs", nargs="+", help="run directories of python -m vhr_jax.train")
    parser.add_argument("--split", default="test", choices=["validation", "test"], help="the split scored (default test)")
    parser.add_argument("--out", default=None, help="a directory for results.md and results.json")
    return parser


def main(args: argparse.Namespace) -> int:
    for run in args.runs:
        if not (Path(run) / "config.json").exists():
            raise cli.ConfigError([f"{run} is not a run directory (no config.json)"])
    result = evaluate_runs(args.runs, Split[args.split.upper()])
    print(result["markdown"])
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.md").write_text(result["markdown"] + "\n")
        (out / "results.json").write_text(json.dumps(_jsonable(result["tables"]), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    from vhr_jax.checkpoint import CheckpointError
    from vhr_jax.data.splits import EvalSetError

    sys.exit(cli.run_cli(main, build_parser(), user_errors=(CheckpointError, EvalSetError)))
