"""Contact statistics of the four tasks: one JSON line per task, a table on stderr, force plots.

Per task, N trajectories of one split are built and simulated under one ``jax.vmap`` (one
compilation per task; chunks of ``--batch`` scenes reuse it), frame by frame with the figures
reduced on the fly (``tasks.scene.simulate_summary``), so memory does not grow with T x P.

Keys of each line: `task`, `trajectories`, `mean_frames`, `contact_trajectory_fraction` (share
of trajectories whose cloth touches the object in at least a quarter of their frames; the issue
asks for >= 0.8), `contact_frame_fraction` (mean share of frames in contact),
`mean_contact_force_n` (mean normal force per contact particle and frame), then the particle
count, substeps, blow-ups (with the indices of the scenes, to reproduce them), the robot's force
limit (`grasp_force_limit_n`; dressing) with the scenes it stopped (`force_stops`,
`force_stop_scenes`, `mean_valid_frames`), the frames lost to a full self-collision list
(`overflow_frames`, in trajectories neither stopped nor blown up) and the grasp force (`max_grasp_force_n`, the largest
over all trajectories, `median_max_grasp_force_n`, the median of each trajectory's largest), the deepest
penetration, the cloth's edge stretch L / L0 - 1 (`max_edge_stretch`, the largest over all
frames; `mean_edge_stretch`, the mean over frames and trajectories of the mean stretch of the
edges; `stretch_over_1_scenes`, the scenes with an edge at more than twice its length) and the timings. The paper's Table 1 columns come from frames 0, s, 2 s, ... (s =
``--observe-stride``) observed through ``sense.scene_view``: with ``--observe-pass same`` (the
default on a GPU) every trajectory is observed inside the statistics pass, nothing simulated
twice; with ``separate`` (the default elsewhere, where observing is the slow part) a second pass
rolls out the first ``--observe-trajectories`` scenes. Columns: `mean_cloth_points` (cloth voxels after the filter),
`mean_object_points` (object points after the crop), `mean_object_points_before_crop`,
`observed_frames`, `observe_overflow_frames` (frames past a capacity), `label_force_fraction`
(share of the contact force the labels put on observed points), `mean_label_force_n` (mean force
label of the observed object points in contact: the paper's "mean ground-truth force", implied
0.57 / 0.08 / 0.15 / 1.4 N for dressing / bathing / dish washing / primitive shapes),
`mean_contact_points` (observed object points in contact per frame), `max/mean_raster_pairs`,
`max/mean_cloth_pixels` and `max/mean_label_contacts` (the packed observation's and labels' counts
against their capacities), `max_points` (valid points of a frame), `max/mean/p99_gns_edges` (the paper
GNS's radius-graph edges of a frame, against its per-frame and batch edge budgets), `p50/p99/p999/max_batch_mean_gns_edges`
and `batch_overflow_share` (the mean edges of 100,000 training batches drawn from those frames, and the share above the
paper preset's shared batch budget, and above three quarters of it), `max/p99_gns_candidates`
(the most candidates a point's cell-list buckets held in a frame, against ``GNSConfig.cell_candidates``), the camera size and, per
trajectory, the mean object points after and before the crop (`object_points_per_trajectory`,
`object_points_before_crop_per_trajectory`). A plot of the total contact force over time of trajectory 0 of
every task goes to ``--out``.

    python experiments/task_stats.py                                  # paper sizes (GPU)
    python experiments/task_stats.py --config smoke --trajectories 8 --max-frames 120   # CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import config as config_lib
from vhr_jax import tasks
from vhr_jax.models import gns
from vhr_jax.sense import observe as observe_lib
from vhr_jax.sense import scene_view
from vhr_jax.tasks import registry
from vhr_jax.tasks import scene as scene_lib

#: A trajectory counts as in contact if the cloth touches the object in this share of its frames.
CONTACT_FRAME_SHARE = 0.25
#: The paper preset's GNS (its radius and graph construction), whose edges each observed frame counts.
PAPER_GNS = config_lib.preset("paper").model.gns


def task_config(task, args):
    base = tasks.default_config(task) if args.config == "default" else tasks.smoke_config(task)
    if args.tether_slack is not None and hasattr(base, "tether_slack"):
        base = dataclasses.replace(base, tether_slack=None if args.tether_slack == "none" else float(args.tether_slack))
    if args.spacing_scale == 1.0 and args.max_frames is None and args.substeps is None:
        return base
    return tasks.scaled_config(base, spacing_scale=args.spacing_scale, max_frames=args.max_frames,
                               substeps=args.substeps)


def frame_counts(sense, scene, view, x, contacts, frame):
    """The Table 1 figures of one observed frame (the scalars ``table1_columns`` reads)."""
    obs, info, labels = scene_view.observe_frame(sense, scene, view, x, contacts, frame)
    edges = gns.count_edges(PAPER_GNS, obs)
    overflow = (info.object_overflow | info.cloth_overflow | info.cloth_pixel_overflow
                | info.raster_pair_overflow | (info.dropped > 0) | (info.raster_overflow > 0))
    return {"cloth": info.cloth_count, "object": info.object_kept, "object_before_crop": info.object_count,
            "overflow": overflow, "label_force": labels.total_force - labels.unassigned_force,
            "total_force": labels.total_force, "contact_points": jnp.sum(labels.contact & labels.mask),
            "in_trajectory": scene.frame_mask[frame], "raster_pairs": info.raster_pair_count,
            "cloth_pixels": info.cloth_pixel_count, "label_contacts": labels.contact_count,
            "points": jnp.sum(obs.mask), "gns_edges": edges.count, "gns_candidates": edges.max_candidates}


#: Training batches drawn (with replacement, seeded) from the counted frames to estimate what a batch's shared
#: edge budget (``GNSConfig.batch_edges_per_frame``) must hold: a batch overflows when its frames' mean exceeds it.
BATCH_DRAWS = 100_000


def batch_edge_columns(edges: np.ndarray, task, batch: int = config_lib.TrainConfig().batch_size, seed: int = 0) -> dict:
    """The mean GNS edges of `batch` frames drawn from the counted frames' `edges`, against the paper preset's
    budget for `task`: the median, 99th and 99.9th percentile and largest mean of ``BATCH_DRAWS`` draws, and the
    share of draws above the budget and above three quarters of it."""
    if edges.size == 0:
        return {}
    budget = config_lib.paper_gns(task.name.lower()).batch_edges_per_frame
    means = edges[np.random.default_rng(seed).integers(0, edges.size, (BATCH_DRAWS, batch))].mean(axis=1)
    return {"batch_size": batch, "p50_batch_mean_gns_edges": float(np.percentile(means, 50)),
            "p99_batch_mean_gns_edges": float(np.percentile(means, 99)),
            "p999_batch_mean_gns_edges": float(np.percentile(means, 99.9)),
            "max_batch_mean_gns_edges": float(means.max()), "batch_edge_budget": int(budget),  # the preset sets one per task
            "batch_overflow_share": float(np.mean(means > budget)),
            "batch_overflow_share_at_0.75_budget": float(np.mean(means > 0.75 * budget))}


def table1_columns(counts, used, trajectories, sense, args) -> dict:
    """Table 1 columns from ``frame_counts`` of the observed frames and their (..., K) `used` mask."""
    intr = sense.camera.intrinsics
    return {
        "mean_cloth_points": float(counts["cloth"][used].mean()),
        "mean_object_points": float(counts["object"][used].mean()),
        "mean_object_points_before_crop": float(counts["object_before_crop"][used].mean()),
        "observed_frames": int(used.sum()),
        "observe_trajectories": int(trajectories),
        "observe_stride": int(args.observe_stride),
        "observe_overflow_frames": int((counts["overflow"] & used).sum()),
        "label_force_fraction": float(counts["label_force"][used].sum()
                                      / max(float(counts["total_force"][used].sum()), 1e-12)),
        "mean_label_force_n": float(counts["label_force"][used].sum()
                                    / max(float(counts["contact_points"][used].sum()), 1.0)),
        "mean_contact_points": float(counts["contact_points"][used].mean()),
        "camera_px": [intr.width, intr.height],
        # What the render and the voxel filter must hold (camera.raster_pair_capacity, cloth_pixel_capacity).
        "max_raster_pairs": int(counts["raster_pairs"][used].max(initial=0)),
        "mean_raster_pairs": float(counts["raster_pairs"][used].mean()) if used.any() else 0.0,
        "max_cloth_pixels": int(counts["cloth_pixels"][used].max(initial=0)),
        "mean_cloth_pixels": float(counts["cloth_pixels"][used].mean()) if used.any() else 0.0,
        "max_label_contacts": int(counts["label_contacts"][used].max(initial=0)),
        "mean_label_contacts": float(counts["label_contacts"][used].mean()) if used.any() else 0.0,
        # The GNS's radius-graph edges of a frame (what its per-frame and batch edge budgets must hold).
        "max_points": int(counts["points"][used].max(initial=0)),
        "max_gns_edges": int(counts["gns_edges"][used].max(initial=0)),
        "mean_gns_edges": float(counts["gns_edges"][used].mean()) if used.any() else 0.0,
        "p99_gns_edges": float(np.percentile(counts["gns_edges"][used], 99)) if used.any() else 0.0,
        # The most candidates a point's cell-list buckets held in a frame (what GNSConfig.cell_candidates must hold).
        "max_gns_candidates": int(counts["gns_candidates"][used].max(initial=0)),
        "p99_gns_candidates": float(np.percentile(counts["gns_candidates"][used], 99)) if used.any() else 0.0,
        # Per trajectory (the mean over its observed frames), to compare runs trajectory by trajectory.
        "object_points_per_trajectory": [round(float(o[u].mean()), 1) if u.any() else None
                                         for o, u in zip(counts["object"], used)],
        "object_points_before_crop_per_trajectory": [round(float(o[u].mean()), 1) if u.any() else None
                                                     for o, u in zip(counts["object_before_crop"], used)],
    }


def observe_in_pass(args) -> bool:
    """Whether the Table 1 frames are observed inside the statistics pass (``--observe-pass``)."""
    if args.observe_trajectories == 0:
        return False
    return args.observe_pass == "same" or (args.observe_pass == "auto" and jax.default_backend() == "gpu")


def run_task(task, args):
    config = task_config(task, args)
    solver = config.solver_config
    make = tasks.scene_maker(task, tasks.Split[args.split.upper()], config)
    cloth = registry.cloth_model(task, config)  # the same in every scene: shared, not batched
    in_pass = observe_in_pass(args)
    sense = sense_config(task, args)

    def one(key):
        scene = make(key)
        if not in_pass:
            return scene_lib.simulate_summary(scene, config=solver, cloth=cloth), scene.frame_count
        view = scene_view.view_scene(sense, scene, scene_view.task_meshes(task, scene))
        summary, counts, valid = scene_lib.simulate_summary(
            scene, config=solver, cloth=cloth, observe_stride=args.observe_stride,
            observe=lambda x, contacts, frame: frame_counts(sense, scene, view, x, contacts, frame))
        return (summary, counts, valid), scene.frame_count

    run = jax.jit(jax.vmap(one))
    keys = tasks.scene_keys(task, tasks.Split[args.split.upper()], args.trajectories, seed=args.seed)
    batch = min(args.batch, args.trajectories)
    chunks = -(-args.trajectories // batch)
    padded = jnp.concatenate([keys, jnp.repeat(keys[-1:], chunks * batch - args.trajectories, axis=0)])
    t0 = time.perf_counter()
    compiled = run.lower(padded[:batch]).compile()
    compile_s = time.perf_counter() - t0
    outputs = []
    t0 = time.perf_counter()
    for c in range(chunks):
        outputs.append(jax.device_get(compiled(padded[c * batch:(c + 1) * batch])))
    run_s = time.perf_counter() - t0
    result, frame_count = jax.tree.map(lambda *a: np.concatenate(a)[: args.trajectories], *outputs)
    summary, table1 = result, None
    if in_pass:
        summary, counts, valid = result
        table1 = table1_columns(counts, valid & counts["in_trajectory"], args.trajectories, sense, args)
        table1.update(batch_edge_columns(counts["gns_edges"][valid & counts["in_trajectory"]], task))
        table1["observe_pass"] = "same"

    frames = summary.frames.astype(np.float64)
    share = summary.contact_frames / np.maximum(frames, 1)
    blown = np.flatnonzero(summary.blown_up)
    stops = np.flatnonzero(summary.stopped)
    particle_frames = float(summary.contact_particle_frames.sum())
    particles = int(np.asarray(cloth.mask).sum())
    row = {
        "task": task.name.lower(),
        "trajectories": int(args.trajectories),
        "mean_frames": float(frame_count.mean()),
        "contact_trajectory_fraction": float(np.mean(share >= CONTACT_FRAME_SHARE)),
        "contact_frame_fraction": float(share.mean()),
        "mean_contact_force_n": float(summary.force_sum.sum() / max(particle_frames, 1.0)),
        "mean_total_contact_force_n": float(summary.total_force.sum() / max(frames.sum(), 1.0)),
        "particles": particles,
        "substeps": solver.substeps,
        "self_collision": solver.self_collision,
        "split": args.split,
        "blown_up": int(len(blown)),
        "blown_up_scenes": blown.tolist(),
        "grasp_force_limit_n": solver.grasp_force_limit,
        "force_stops": int(len(stops)),
        "force_stop_scenes": stops.tolist(),
        "force_stop_frames": summary.stop_frame[stops].tolist(),
        "mean_valid_frames": float(frames.mean()),
        # Frames the solver flagged invalid in trajectories it neither stopped nor saw blow up:
        # a self-collision neighbour or pair list past its capacity in that frame.
        "overflow_frames": int(np.where(summary.stopped | summary.blown_up, 0, frame_count - frames).sum()),
        "max_grasp_force_n": float(summary.grasp_force_max.max()),
        "median_max_grasp_force_n": float(np.median(summary.grasp_force_max)),
        "stretch_over_1_scenes": np.flatnonzero(summary.stretch_max > 1.0).tolist(),
        "max_penetration_m": float(summary.penetration.max()),
        "max_edge_stretch": float(summary.stretch_max.max()),
        "mean_edge_stretch": float(summary.stretch_mean.mean()),
        "particle_substeps_per_s": float(particles * frame_count.sum() * solver.substeps / run_s),
        "compile_s": round(compile_s, 2),
        "run_s": round(run_s, 2),
        "device": jax.devices()[0].device_kind,
    }
    if table1 is not None:
        row.update(table1)
    for i in blown:
        print(f"warning: {task.name.lower()} scene {i} of split {args.split} (seed {args.seed}) blew up; "
              f"reproduce with tasks.scene_keys({int(task)}, Split.{args.split.upper()}, {i + 1}, seed={args.seed})[{i}]",
              file=sys.stderr)
    return row, summary.total_force[0][: int(frame_count[0])], solver.frame_dt


def sense_config(task, args) -> observe_lib.SenseConfig:
    """The observation settings of the Table 1 pass: CPU-sized for smoke scenes, else the paper preset's for
    `task` (``vhr_jax.config.sense_config``: the 320 x 240 camera and its raster window, the task's point
    capacity ``config.PAPER_CAPACITY``, as in training)."""
    if args.config == "smoke":
        return scene_view.smoke_config()
    choice = config_lib.TaskChoice[tasks.Task(task).name]
    return config_lib.sense_config(config_lib.DataConfig(task=choice, preset=config_lib.Preset.PAPER))


def observe_task(task, args):
    """Table 1 columns: mean cloth and object points per frame, on every stride-th frame."""
    config = task_config(task, args)
    solver = config.solver_config
    sense = sense_config(task, args)
    split = tasks.Split[args.split.upper()]
    make = tasks.scene_maker(task, split, config)
    count = min(args.observe_trajectories, args.trajectories)
    frames = np.arange(0, config.trajectory.max_frames, args.observe_stride)

    def one(key):
        scene = make(key)
        _, rollout = scene_lib.simulate(scene, config=solver)
        view = scene_view.view_scene(sense, scene, scene_view.task_meshes(task, scene))
        contacts = jax.tree.map(lambda leaf: leaf[frames], rollout.contacts)
        counts = jax.vmap(lambda x, c, f: frame_counts(sense, scene, view, x, c, f))(
            rollout.x[frames], contacts, jnp.asarray(frames, jnp.int32))
        return counts, counts["in_trajectory"] & contacts.valid

    keys = tasks.scene_keys(task, split, count, seed=args.seed)
    t0 = time.perf_counter()
    counts, used = jax.device_get(jax.jit(jax.vmap(one))(keys))
    observe_s = time.perf_counter() - t0
    return dict(table1_columns(counts, used, count, sense, args), **batch_edge_columns(counts["gns_edges"][used], task),
                observe_pass="separate", observe_s=round(observe_s, 2))


def save_force_plot(path: Path, traces) -> None:
    """Total contact force over time of one trajectory per task (PNG; CSV if matplotlib is missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        csv = path.with_suffix(".csv")
        with open(csv, "w") as f:
            f.write("task,time_s,total_contact_force_n\n")
            for name, (force, dt) in traces.items():
                for t, value in enumerate(force):
                    f.write(f"{name},{(t + 1) * dt:.5f},{value:.6g}\n")
        print(f"matplotlib missing: wrote {csv} instead of a plot", file=sys.stderr)
        return
    fig, axes = plt.subplots(len(traces), 1, figsize=(7, 2.2 * len(traces)), squeeze=False)
    for ax, (name, (force, dt)) in zip(axes[:, 0], traces.items()):
        ax.plot((np.arange(len(force)) + 1) * dt, force, linewidth=1.0)
        ax.set_title(f"{name}: total contact normal force, trajectory 0", fontsize=9)
        ax.set_ylabel("force [N]")
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectories", type=int, default=50, help="trajectories per task (default 50)")
    parser.add_argument("--tasks", default="dressing,bathing,dish_washing,primitive_shapes")
    parser.add_argument("--split", choices=["train", "validation", "test"], default="train")
    parser.add_argument("--config", choices=["default", "smoke"], default="default",
                        help="paper-sized cloth (default) or the CPU-sized test config")
    parser.add_argument("--spacing-scale", type=float, default=1.0,
                        help="multiply the cloth particle spacing (2: about a quarter of the particles)")
    parser.add_argument("--max-frames", type=int, default=None,
                        help="squeeze trajectories into at most this many frames (faster gripper)")
    parser.add_argument("--substeps", type=int, default=None, help="solver substeps per frame")
    parser.add_argument("--batch", type=int, default=50, help="scenes per vmapped call (default 50)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tether-slack", default=None,
                        help="tether slack of the tasks that have tethers (dressing, primitive shapes), or 'none'")
    parser.add_argument("--observe-trajectories", type=int, default=4,
                        help="scenes observed for the Table 1 point counts (0: skip that pass)")
    parser.add_argument("--observe-stride", type=int, default=20, help="observe every n-th frame (default 20)")
    parser.add_argument("--observe-pass", choices=["auto", "same", "separate"], default="auto",
                        help="observe every trajectory inside the statistics pass (same), or the first "
                             "--observe-trajectories in a second pass (separate); auto: same on a GPU")
    parser.add_argument("--out", default="experiments/out/task_stats", help="directory of the force plot")
    args = parser.parse_args(argv)
    if args.trajectories < 1 or args.batch < 1:
        parser.error("--trajectories and --batch must be >= 1")
    if args.observe_trajectories < 0 or args.observe_stride < 1:
        parser.error("--observe-trajectories must be >= 0 and --observe-stride >= 1")

    if args.tether_slack not in (None, "none"):
        try:
            float(args.tether_slack)
        except ValueError:
            parser.error(f"--tether-slack must be a number or 'none', got {args.tether_slack!r}")
    rows, traces = [], {}
    for name in args.tasks.split(","):
        task = tasks.Task[name.strip().upper()]
        row, force, dt = run_task(task, args)
        if args.observe_trajectories > 0 and not observe_in_pass(args):
            row.update(observe_task(task, args))
        if row["overflow_frames"]:
            print(f"warning: {row['task']}: {row['overflow_frames']} simulated frames overflowed a "
                  "self-collision list (SolverConfig.neighbor_capacity / pair_capacity)", file=sys.stderr)
        if row.get("observe_overflow_frames"):
            print(f"warning: {row['task']}: {row['observe_overflow_frames']} observed frames exceeded a "
                  "capacity of the observation settings", file=sys.stderr)
        print(json.dumps(row), flush=True)
        rows.append(row)
        traces[row["task"]] = (force, dt)
    save_force_plot(Path(args.out) / "contact_force.png", traces)

    header = ("task", "traj", "frames", "contact traj", "contact frames", "N/particle", "particles", "blown", "stopped",
              "grasp N max", "pen mm",
              "stretch max / mean", "cloth pts", "object pts", "label N/pt", "run s")
    print(" | ".join(header), file=sys.stderr)
    for r in rows:
        print(" | ".join([r["task"], str(r["trajectories"]), f"{r['mean_frames']:.0f}",
                          f"{r['contact_trajectory_fraction']:.2f}", f"{r['contact_frame_fraction']:.2f}",
                          f"{r['mean_contact_force_n']:.3f}", str(r["particles"]), str(r["blown_up"]),
                          str(r["force_stops"]), f"{r['max_grasp_force_n']:.1f}",
                          f"{1e3 * r['max_penetration_m']:.2f}",
                          f"{r['max_edge_stretch']:.3f} / {r['mean_edge_stretch']:.4f}",
                          f"{r.get('mean_cloth_points', float('nan')):.0f}",
                          f"{r.get('mean_object_points', float('nan')):.0f}",
                          f"{r.get('mean_label_force_n', float('nan')):.3f}", f"{r['run_s']:.1f}"]), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
