"""Pictures of each task at three frames (start, middle, end of one trajectory): experiments/figures/.

Needs matplotlib (the ``notebooks`` extra). Contact particles are drawn in red, sized by force.

    python experiments/task_figures.py                         # paper-sized cloth
    python experiments/task_figures.py --config smoke --tasks dressing
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import numpy as np

from vhr_jax import tasks, viz
from vhr_jax.tasks import scene as scene_lib


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="dressing,bathing,dish_washing,primitive_shapes")
    parser.add_argument("--config", choices=["default", "smoke"], default="default")
    parser.add_argument("--spacing-scale", type=float, default=1.0, help="multiply the cloth particle spacing")
    parser.add_argument("--index", type=int, default=0, help="which training scene to draw")
    parser.add_argument("--out", default="experiments/figures")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.tasks.split(","):
        task = tasks.Task[name.strip().upper()]
        config = tasks.default_config(task) if args.config == "default" else tasks.smoke_config(task)
        if args.spacing_scale != 1.0:
            config = tasks.scaled_config(config, spacing_scale=args.spacing_scale)
        key = tasks.scene_keys(task, tasks.Split.TRAIN, args.index + 1)[args.index]
        scene = jax.jit(tasks.scene_maker(task, tasks.Split.TRAIN, config))(key)
        solver = config.solver_config
        final, rollout = jax.jit(lambda s: scene_lib.simulate(s, config=solver))(scene)
        n = int(scene.frame_count)
        path = out / f"{task.name.lower()}.png"
        viz.save_scene_figure(str(path), scene, np.asarray(rollout.x), frames=[0, n // 2, n - 1],
                              force=np.asarray(rollout.contacts.force),
                              title=f"{task.name.lower().replace('_', ' ')}: {int(scene.cloth.mask.sum())} particles, "
                                    f"{n} frames")
        print(f"{path} ({n} frames, blown up: {bool(final.blown_up)})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
