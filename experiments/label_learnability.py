"""How much of a task's force labels simple geometric features explain: k-nearest-neighbour medians.

For every observed object point in contact (force label > 0) of a task's fixed sets, a few
features a model could compute from the observation: its distance to the gripper point, its
height above the gripper, its distance to the nearest cloth point, the cloth points within the
GNS radius (3.75 cm) and within 2 cm, and the gripper speed. The training frames (a fixed set of
``--fit-trajectories`` training trajectories, as the baselines are fitted on) are the reference;
every validation contact point gets the median label of its k nearest training contact points in
a feature subset (standardised features), the MAE-optimal estimate of a local label law. The
validation MAE beside the median constant's says whether the labels follow the features at all:
well below it, a model has something to learn from; at par, the labels are not a function of
what these features see (noise, or information beyond them).

One JSON line per (feature subset, k), the constant first; a table on stderr. Smoke preset by
default (CPU minutes); ``--preset paper`` builds full-size sets (a GPU's job).

    JAX_PLATFORMS=cpu python experiments/label_learnability.py --task bathing
    JAX_PLATFORMS=cpu python experiments/label_learnability.py --task dressing --fit-trajectories 16
    python experiments/label_learnability.py --task dressing --preset paper data.val_trajectories=10   # GPU
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from vhr_jax import cli
from vhr_jax import config as config_lib
from vhr_jax import train as train_lib
from vhr_jax.sense.observation import PointKind
from vhr_jax.tasks.splits import Split

FEATURES = ("gripper_distance", "height_above_gripper", "nearest_cloth", "cloth_within_3.75cm",
            "cloth_within_2cm", "gripper_speed")
#: Feature subsets tried (indices into FEATURES).
SUBSETS = ((0,), (1,), (2,), (3,), (0, 1), (0, 2, 3), (0, 1, 2, 3, 4, 5))


def contact_features(frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, 6) features, (M,) labels [N] and (M,) trajectory of every valid object point in contact."""
    points, kind, mask = (np.asarray(a) for a in (frames.obs.points, frames.obs.kind, frames.obs.mask))
    force, valid = np.asarray(frames.force), np.asarray(frames.valid)
    speed = np.linalg.norm(np.asarray(frames.obs.gripper_velocity), axis=-1)
    rows, labels, trajectory = [], [], []
    for f in np.nonzero(valid)[0]:
        obj, cloth, grip = (mask[f] & (kind[f] == int(k)) for k in (PointKind.OBJECT, PointKind.CLOTH, PointKind.GRIPPER))
        contact = np.nonzero(obj & (force[f] > 0))[0]
        if contact.size == 0 or not grip.any() or not cloth.any():
            continue
        g = points[f][grip][0]
        p = points[f][contact]
        d = np.linalg.norm(p[:, None, :] - points[f][cloth][None], axis=-1)
        rows.append(np.stack([np.linalg.norm(p - g, axis=-1), p[:, 2] - g[2], d.min(1), (d < 0.0375).sum(1),
                              (d < 0.02).sum(1), np.full(len(p), speed[f])], axis=1))
        labels.append(force[f][contact])
        trajectory.append(np.full(len(p), np.asarray(frames.trajectory)[f]))
    if not rows:
        return np.zeros((0, len(FEATURES))), np.zeros(0), np.zeros(0, int)
    return np.concatenate(rows), np.concatenate(labels), np.concatenate(trajectory)


def knn_median(train_x, train_y, query_x, k: int, chunk: int = 512) -> np.ndarray:
    """The median label of the k nearest training rows (Euclidean) of every query row."""
    out = np.empty(len(query_x))
    k = min(k, len(train_x))
    for start in range(0, len(query_x), chunk):
        q = query_x[start:start + chunk]
        d = ((q[:, None, :] - train_x[None]) ** 2).sum(-1)
        nearest = np.argpartition(d, k - 1, axis=1)[:, :k]
        out[start:start + chunk] = np.median(train_y[nearest], axis=1)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="bathing", choices=[t.value for t in config_lib.TaskChoice if t.value != "agnostic"])
    p.add_argument("--preset", default="smoke", choices=[x.value for x in config_lib.Preset])
    p.add_argument("--fit-trajectories", type=int, default=16, help="training trajectories of the reference")
    p.add_argument("--k", default="16,64,256", help="neighbour counts")
    p.add_argument("--eval-dir", default=None, help="where the fixed sets are cached (default: a temporary one)")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, as python -m vhr_jax.train takes them")
    args = p.parse_args(argv)
    config = cli.apply_overrides(config_lib.preset(args.preset, args.task), args.overrides)
    trainer = train_lib.trainer_for(config)
    root = Path(args.eval_dir or tempfile.mkdtemp(prefix="label_learnability-"))
    log = lambda s: print(s, file=sys.stderr)  # noqa: E731
    fit = trainer.eval_frames(root, Split.TRAIN, args.fit_trajectories, log=log)
    val = trainer.eval_frames(root, Split.VALIDATION, log=log)
    train_x, train_y, _ = contact_features(fit)
    val_x, val_y, _ = contact_features(val)
    if len(train_y) == 0 or len(val_y) == 0:
        raise SystemExit(f"no contact points to compare: {len(train_y)} training, {len(val_y)} validation")
    base = {"task": args.task, "preset": args.preset, "fit_trajectories": args.fit_trajectories,
            "train_contact_points": int(len(train_y)), "val_contact_points": int(len(val_y))}
    median = float(np.median(train_y))
    constant = float(np.abs(val_y - median).mean())
    rows = [{**base, "estimate": "constant", "features": [], "k": None, "val_mae_n": constant, "ratio_to_constant": 1.0,
             "train_median_n": median, "val_mean_n": float(val_y.mean()),
             "val_top1pct_share_of_squared": float(np.sort(val_y ** 2)[::-1][:max(1, len(val_y) // 100)].sum()
                                                   / (val_y ** 2).sum())}]
    mu, sd = train_x.mean(0), train_x.std(0) + 1e-12
    a, b = (train_x - mu) / sd, (val_x - mu) / sd
    for subset in SUBSETS:
        for k in (int(s) for s in args.k.split(",")):
            mae = float(np.abs(val_y - knn_median(a[:, subset], train_y, b[:, subset], k)).mean())
            rows.append({**base, "estimate": "knn_median", "features": [FEATURES[i] for i in subset], "k": k,
                         "val_mae_n": mae, "ratio_to_constant": mae / constant})
    for r in rows:
        print(json.dumps(r))
    print(f"{args.task} ({args.preset}): {base['train_contact_points']} training / {base['val_contact_points']} "
          f"validation contact points, constant {constant:.4f} N", file=sys.stderr)
    for r in rows[1:]:
        print(f"  k={r['k']:4d} {'+'.join(r['features']):70s} {r['val_mae_n']:.4f} N ({r['ratio_to_constant']:.2f})",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
