"""The observed point cloud of one frame per task, like the VHR paper's figures: experiments/figures/.

Left: the observation coloured by kind (object, cloth, gripper). Right: the object points coloured
by their ground-truth force label (cloth points faint for context). The frame drawn is the one
with the largest total contact force of training scene ``--index``. Needs matplotlib.

    python experiments/observe_figures.py                      # CPU-sized (smoke) scenes
    python experiments/observe_figures.py --tasks bathing --index 3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from vhr_jax import tasks, viz
from vhr_jax.sense import scene_view
from vhr_jax.sense.observation import PointKind
from vhr_jax.tasks import scene as scene_lib

KIND_COLORS = {PointKind.OBJECT: viz.OBJECT_COLOR, PointKind.CLOTH: viz.CLOTH_COLOR,
               PointKind.GRIPPER: viz.GRIPPER_COLOR}


def observe_task(task, config, index: int):
    """(scene, frame, Observation, Labels) of the most-pressed frame of one scene."""
    sense = scene_view.smoke_config()
    key = tasks.scene_keys(task, tasks.Split.TRAIN, index + 1)[index]
    scene = jax.jit(tasks.scene_maker(task, tasks.Split.TRAIN, config))(key)
    _, rollout = jax.jit(lambda s: scene_lib.simulate(s, config=config.solver_config))(scene)
    count = int(scene.frame_count)
    total = np.asarray(jax.device_get(rollout.contacts.force.sum(axis=1)))[:count]
    frame = int(np.argmax(total))

    @jax.jit
    def run(scene, rollout):
        view = scene_view.view_scene(sense, scene, scene_view.task_meshes(task, scene))
        x = rollout.x[frame]
        contacts = jax.tree.map(lambda leaf: leaf[frame], rollout.contacts)
        return scene_view.observe_frame(sense, scene, view, x, contacts, frame)

    obs, info, labels = jax.device_get(run(scene, rollout))
    return scene, frame, obs, info, labels


def draw(path: Path, task, scene, frame, obs, info, labels) -> None:
    plt, _ = viz._matplotlib()
    mask, kind = np.asarray(obs.mask), np.asarray(obs.kind)
    points = np.asarray(obs.points)
    real = points[mask]
    centre = 0.5 * (real.min(axis=0) + real.max(axis=0))
    half = 0.5 * float(np.max(real.max(axis=0) - real.min(axis=0)))
    elev, azim = viz._view(scene)
    force = np.asarray(labels.force)
    fig = plt.figure(figsize=(10, 4.8))
    axes = [fig.add_subplot(1, 2, i + 1, projection="3d") for i in range(2)]
    for k, colour in KIND_COLORS.items():
        on = mask & (kind == int(k))
        axes[0].scatter(*points[on].T, s=40 if k == PointKind.GRIPPER else 5, c=colour,
                        depthshade=False, label=f"{k.name.lower()} ({int(on.sum())})")
    axes[0].legend(loc="upper left", fontsize=7)
    axes[0].set_title("observation by kind", fontsize=9)
    cloth = mask & (kind == int(PointKind.CLOTH))
    axes[1].scatter(*points[cloth].T, s=3, c="#cccccc", alpha=0.3, depthshade=False)
    on = mask & (kind == int(PointKind.OBJECT))
    art = axes[1].scatter(*points[on].T, s=8, c=force[on], cmap="inferno_r", vmin=0.0,
                          vmax=max(float(force.max()), 1e-6), depthshade=False)
    fig.colorbar(art, ax=axes[1], shrink=0.6, label="force label [N]")
    axes[1].set_title(f"object points by force: sum {force.sum():.2f} N, "
                      f"unassigned {float(labels.unassigned_force):.2f} N", fontsize=9)
    for ax in axes:
        viz.frame_axis(ax, centre, half, elev, azim)
    fig.suptitle(f"{task.name.lower().replace('_', ' ')}: frame {frame}, {int(info.object_kept)} of "
                 f"{int(info.object_count)} object voxels kept by the crop, {int(info.cloth_count)} cloth voxels")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="dressing,bathing,dish_washing,primitive_shapes")
    parser.add_argument("--index", type=int, default=0, help="which training scene to draw")
    parser.add_argument("--out", default="experiments/figures")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.tasks.split(","):
        task = tasks.Task[name.strip().upper()]
        scene, frame, obs, info, labels = observe_task(task, tasks.smoke_config(task), args.index)
        path = out / f"observation_{task.name.lower()}.png"
        draw(path, task, scene, frame, obs, info, labels)
        print(f"{path} (frame {frame}, {int(np.asarray(obs.mask).sum())} points, "
              f"force {float(np.asarray(labels.force).sum()):.3f} of {float(labels.total_force):.3f} N)",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
