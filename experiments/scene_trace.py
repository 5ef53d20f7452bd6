"""Frame-by-frame trace of one task scene: speed, edge stretch, penetration and forces.

For looking into one trajectory that ``task_stats.py`` flags (a blown-up scene, a large stretch):
the scene of ``tasks.scene_keys(task, split, scene + 1)[scene]`` is simulated with the task's
default (paper-sized) config, frame by frame, and every ``--every``-th frame is printed as one
JSON line: `frame`, `max_speed_m_s`, `stretch_max` / `stretch_mean` (L / L0 - 1 of the cloth's
edges), `penetration_mm`, `contact_force_n` (summed normal force), `anchor_force_n` (the grasp's
reaction), `blown_up`, `stopped` (the robot's force limit, ``SolverConfig.grasp_force_limit``); a
last line per scene gives the largest grasp force over all frames and its frame, the stop
frame and, with self-collision, the most distinct self-collision pairs of a frame (`max_pairs`,
against `pair_capacity`; per frame `pairs`). ``--tether-slack`` overrides the tethers of the gown or the towel (``none``: off),
``--grasp-force-limit`` the dressing robot's force limit (``none``: off).

    python experiments/scene_trace.py --task dressing --scene 0 --frames 320
    python experiments/scene_trace.py --task dressing --scene 0 --frames 320 --tether-slack none

The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax import tasks
from vhr_jax.sim import xpbd
from vhr_jax.tasks import registry
from vhr_jax.tasks import scene as scene_lib


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="dressing", choices=[t.name.lower() for t in tasks.Task])
    ap.add_argument("--split", default="train", choices=[s.name.lower() for s in tasks.Split])
    ap.add_argument("--scene", type=int, default=0, help="index into the split's scene keys")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=None, help="simulate this many frames (default: all)")
    ap.add_argument("--every", type=int, default=20, help="print every k-th frame")
    ap.add_argument("--tether-slack", default=None, help="tether slack (dressing, primitive shapes), or 'none'")
    ap.add_argument("--grasp-force-limit", default=None, help="the dressing robot's force limit [N], or 'none'")
    args = ap.parse_args(argv)

    task, split = tasks.Task[args.task.upper()], tasks.Split[args.split.upper()]
    config = tasks.default_config(task)
    if args.tether_slack is not None:
        if not hasattr(config, "tether_slack"):
            ap.error("--tether-slack applies to the tasks with tethers only (dressing, primitive shapes)")
        slack = None if args.tether_slack == "none" else float(args.tether_slack)
        config = dataclasses.replace(config, tether_slack=slack)
    if args.grasp_force_limit is not None:
        if not hasattr(config, "grasp_force_limit_n"):
            ap.error("--grasp-force-limit applies to dressing only")
        limit = None if args.grasp_force_limit == "none" else float(args.grasp_force_limit)
        config = dataclasses.replace(config, grasp_force_limit_n=limit)
    solver = config.solver_config
    key = tasks.scene_keys(task, split, args.scene + 1, seed=args.seed)[args.scene]
    scene = jax.jit(tasks.scene_maker(task, split, config))(key)
    cloth = registry.cloth_model(task, config)
    frames = int(scene.frame_count) if args.frames is None else min(args.frames, int(scene.frame_count))
    state = xpbd.init_state(cloth, scene.gripper_start, x=scene.x0)

    def pair_count(x):
        if not solver.self_collision:
            return jnp.zeros((), jnp.int32)
        return xpbd.pair_list(xpbd.self_collision_neighbors(cloth, solver, x), 1)[2]  # the count, any capacity

    def body(st, target):
        pairs = pair_count(st.x)  # the frame's list is built from its start
        st, contacts = xpbd.step(cloth, scene.colliders, st, target, config=solver)
        speed = jnp.max(jnp.where(cloth.mask, jnp.linalg.norm(st.v, axis=-1), 0.0))
        stretch_max, stretch_mean = scene_lib.edge_stretch(cloth, st.x)
        depth = scene_lib.penetration_depth(scene.colliders, st.x, cloth.mask)
        return st, (speed, stretch_max, stretch_mean, depth, jnp.sum(contacts.force),
                    jnp.linalg.norm(contacts.anchor_force), st.blown_up, st.stopped, pairs,
                    contacts.valid)

    t0 = time.perf_counter()
    final, out = jax.jit(lambda s, p: jax.lax.scan(body, s, p))(state, scene.gripper_path[:frames])
    speed, s_max, s_mean, depth, force, anchor, blown, stopped, pairs, live = map(np.asarray, out)
    run_s = time.perf_counter() - t0
    print(f"{args.task} {args.split} scene {args.scene}: {frames} frames, {int(np.asarray(cloth.mask).sum())} "
          f"particles, {run_s:.0f} s (compile included)", file=sys.stderr)
    base = {"task": args.task, "split": args.split, "scene": args.scene,
            "tether_slack": getattr(config, "tether_slack", None),
            "grasp_force_limit_n": solver.grasp_force_limit, "device": jax.devices()[0].device_kind}
    for f in list(range(0, frames, args.every)) + ([frames - 1] if (frames - 1) % args.every else []):
        print(json.dumps({**base, "frame": f, "max_speed_m_s": round(float(speed[f]), 4),
                          "stretch_max": round(float(s_max[f]), 4), "stretch_mean": round(float(s_mean[f]), 5),
                          "penetration_mm": round(float(depth[f]) * 1e3, 3), "contact_force_n": round(float(force[f]), 4),
                          "anchor_force_n": round(float(anchor[f]), 4), "blown_up": bool(blown[f]),
                          "stopped": bool(stopped[f]), "pairs": int(pairs[f])}), flush=True)
    peak = int(np.argmax(np.where(live, anchor, -1.0)))
    print(json.dumps({**base, "summary": True, "frames": frames, "valid_frames": int(live.sum()),
                      "max_anchor_force_n": round(float(anchor[peak]), 4), "max_anchor_frame": peak,
                      "max_stretch": round(float(np.where(live, s_max, 0.0).max()), 4),
                      "max_penetration_mm": round(float(np.where(live, depth, 0.0).max()) * 1e3, 3),
                      "stop_frame": int(final.stop_frame), "blowup_frame": int(final.blowup_frame),
                      "max_pairs": int(pairs.max()), "mean_pairs": round(float(pairs.mean()), 1),
                      "pair_capacity": solver.pair_capacity}), flush=True)


if __name__ == "__main__":
    main()
