"""The self-collision neighbour list on a task's real cloth states: occupancy figures and timings.

A task's scenes (default: dressing at the paper's size, the 4,638-particle gown) are simulated
with the neighbour list reading every slot (``candidate_capacity=None``); the cloth's positions
at the start of every ``--stride``-th frame are kept. On those states:

1. Occupancy (one ``"kind": "occupancy"`` line): per state the largest neighbour count, bucket
   occupancy and candidate count (``NeighborList.max_candidates``: the particles, at most C per
   bucket, of a particle's distinct neighbour buckets), as the maximum and quantiles over states,
   with the task's budgets (K, C, 27 C and the ``candidate_capacity`` the task uses);
   ``candidates_per_count`` is the largest ratio, over states, of a state's most candidates to its
   most neighbours (large where a state has few neighbours: the particle's own layer, excluded at
   rest, is read too).
2. Timing (one ``"kind": "timing"`` line per candidate capacity L): the list of a batch of
   ``--batch`` states under ``jax.vmap``, compile time apart, median of ``--repeats`` calls;
   how many of all states overflow at that L, and whether every state that does not gives the
   same list, bit for bit, as the all-slots read (the baseline of the same run, ``L = none``);
   each L with every ``--selections`` (how the K neighbours are picked: ``neighbors.SELECTIONS``).
3. Pairs (one ``"kind": "pairs"`` line per ``--pairs`` entry): the frame's distinct pairs as the
   solver gets them, from the neighbour table (``table:L``: ``neighbor_list`` over 27 cells, then
   ``xpbd.pair_list``) or over a half shell (``half:L``: ``neighbors.neighbor_pairs``, 14 cells,
   what a config with a ``pair_capacity`` uses); timed as above, with how many states overflow
   and whether every other state gives the same pair set as the first entry; the half shell's
   occupancy (most candidates and most pairs one particle found) rides along.

    python experiments/bench_neighbors.py                                 # GPU: dressing, paper size
    JAX_PLATFORMS=cpu python experiments/bench_neighbors.py --trajectories 1 --frames 160 --batch 4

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
from vhr_jax.sim import neighbors as neighbors_lib
from vhr_jax.sim import xpbd
from vhr_jax.tasks import registry
from vhr_jax.tasks import scene as scene_lib


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def emit(row: dict):
    print(json.dumps(row), flush=True)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="dressing", help="a task with self-collision (default dressing)")
    p.add_argument("--config", choices=("paper", "smoke"), default="paper", help="the task's config")
    p.add_argument("--trajectories", type=int, default=4, help="scenes simulated (train split, seed 0)")
    p.add_argument("--frames", type=int, default=0, help="frames per scene (0: the whole trajectory)")
    p.add_argument("--stride", type=int, default=4, help="keep the state of every stride-th frame")
    p.add_argument("--candidates", default="none,task,256,192",
                   help="candidate capacities L to time: none (all 27 C slots), task (the task's), integers")
    p.add_argument("--selections", default="compact,sort",
                   help="how a particle's K neighbours are picked from its candidates (neighbors.SELECTIONS)")
    p.add_argument("--pairs", default="table:416,half:task,half:none",
                   help="pair searches to time: table:L or half:L (L: none, task or an integer)")
    p.add_argument("--batch", type=int, default=0, help="states per timed call (0: 256 on a GPU, 4 on a CPU)")
    p.add_argument("--repeats", type=int, default=5)
    return p.parse_args(argv)


def cloth_states(task, config, args) -> tuple[xpbd.ClothModel, np.ndarray]:
    """(the cloth, (M, P, 3) positions at the start of every stride-th frame of the scenes)."""
    solver = dataclasses.replace(config.solver_config, candidate_capacity=None)
    keys = tasks.scene_keys(task, tasks.Split.TRAIN, args.trajectories, 0)

    @jax.jit
    def run(key):
        scene = registry.make_scene(key, task, tasks.Split.TRAIN, config)
        frames = scene.gripper_path.shape[0] if args.frames <= 0 else min(args.frames, scene.gripper_path.shape[0])
        _, rollout = scene_lib.simulate(scene, config=solver, frames=frames)
        starts = jnp.concatenate([scene.x0[None], rollout.x[:-1]])  # each frame's list is built here
        valid = scene.frame_mask[:frames] & ~rollout.neighbor_overflow
        return scene.cloth, starts[:: args.stride], valid[:: args.stride]

    states = []
    for i in range(args.trajectories):
        t = time.perf_counter()
        cloth, x, valid = jax.device_get(run(keys[i]))
        states.append(x[valid])
        log(f"scene {i}: {int(valid.sum())} states kept ({time.perf_counter() - t:.1f} s)")
    return cloth, np.concatenate(states)


def builder(cloth, solver, candidate_capacity, selection="compact"):
    config = dataclasses.replace(solver, candidate_capacity=candidate_capacity)
    return jax.jit(jax.vmap(lambda x: xpbd.self_collision_neighbors(cloth, config, x, selection=selection)))


def compile_and_time(build, x, repeats: int):
    """(compiled `build` for x, its compile seconds, median ms of `repeats` calls after a warm one)."""
    t = time.perf_counter()
    compiled = build.lower(x).compile()
    compile_s = time.perf_counter() - t
    jax.block_until_ready(compiled(x))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(x))
        times.append(time.perf_counter() - t)
    return compiled, compile_s, 1e3 * float(np.median(times))


def pair_builder(cloth, solver, search: str, candidate_capacity):
    config = dataclasses.replace(solver, candidate_capacity=candidate_capacity)
    if search == "table":
        def pairs(x):
            nl = xpbd.self_collision_neighbors(cloth, config, x)
            i, j, count, over = xpbd.pair_list(nl, config.pair_capacity)
            return dict(i=i, j=j, count=count, overflow=over | nl.overflow, max_candidates=nl.max_candidates,
                        max_pairs=jnp.zeros((), jnp.int32))
    elif search == "half":
        def pairs(x):
            found = xpbd.self_collision_pairs(cloth, config, x)
            return dict(i=found.i, j=found.j, count=found.count, overflow=found.overflow,
                        max_candidates=found.max_candidates, max_pairs=found.max_pairs)
    else:
        raise SystemExit(f"--pairs entries are table:L or half:L, got {search!r}")
    return jax.jit(jax.vmap(pairs))


def time_pairs(args, cloth, solver, states, batch, info):
    """The ``--pairs`` rows: each search timed on the first batch, its pair sets compared with the
    first entry's on every state."""
    m, p = states.shape[0], states.shape[1]
    reference = None
    for entry in args.pairs.split(","):
        search, _, name = entry.partition(":")
        cap = None if name in ("", "none") else solver.candidate_capacity if name == "task" else int(name)
        build = pair_builder(cloth, solver, search, cap)
        x = jnp.asarray(states[:batch])
        compiled, compile_s, ms = compile_and_time(build, x, args.repeats)
        sets, overflow, most_candidates, most_pairs = [], np.zeros(0, bool), 0, 0
        for i in range(0, m - batch + 1, batch):
            got = jax.device_get(compiled(jnp.asarray(states[i:i + batch])))
            overflow = np.concatenate([overflow, np.asarray(got["overflow"])])
            most_candidates = max(most_candidates, int(np.max(got["max_candidates"])))
            most_pairs = max(most_pairs, int(np.max(got["max_pairs"])))
            for a, b in zip(np.asarray(got["i"]), np.asarray(got["j"])):
                keep = b < p
                sets.append(set(zip(a[keep].tolist(), b[keep].tolist())))
        if reference is None:
            reference = (sets, overflow)
        unequal = sum(1 for s, r, o, ro in zip(sets, reference[0], overflow, reference[1]) if s != r and not (o or ro))
        emit(dict(info, kind="pairs", search=search, candidate_capacity=cap if cap is not None else "none", batch=batch,
                  ms_per_call=round(ms, 3), lists_per_s=round(batch / ms * 1e3, 1), compile_s=round(compile_s, 2),
                  overflow_states=int(overflow.sum()), unequal_states=int(unequal), states=len(sets),
                  max_candidates=most_candidates, max_pairs=most_pairs if search == "half" else None,
                  max_pair_count=max(len(s) for s in sets)))
        log(f"pairs {entry:>12}: {ms:9.2f} ms per {batch} frames  overflow {int(overflow.sum())}  unequal {unequal}  "
            f"most candidates {most_candidates}  (compile {compile_s:.1f} s)")


def main(argv=None) -> int:
    args = parse_args(argv)
    task = tasks.Task[args.task.upper()]
    config = registry.default_config(task) if args.config == "paper" else registry.smoke_config(task)
    solver = config.solver_config
    if not solver.self_collision:
        raise SystemExit(f"task {task.name} ({args.config}) simulates without self-collision: no neighbour list")
    device = jax.devices()[0]
    info = {"backend": jax.default_backend(), "device_kind": device.device_kind, "jax": jax.__version__,
            "task": task.name.lower(), "config": args.config}
    cloth, states = cloth_states(task, config, args)
    m = states.shape[0]
    batch = args.batch or (256 if jax.default_backend() == "gpu" else 4)
    batch = min(batch, m)

    full = builder(cloth, solver, None)
    lists = [jax.device_get(full(jnp.asarray(states[i:i + batch]))) for i in range(0, m - batch + 1, batch)]
    stats = {f: np.concatenate([np.asarray(getattr(nl, f)).reshape(len(nl.overflow), -1).max(1) for nl in lists])
             for f in ("count", "max_cell_count", "max_candidates")}
    quant = lambda v: {q: int(np.quantile(v, float(q))) for q in ("0.5", "0.9", "0.99")}  # noqa: E731
    emit(dict(info, kind="occupancy", states=int(len(stats["count"])), particles=int(states.shape[1]),
              neighbor_capacity=solver.neighbor_capacity, cell_capacity=solver.cell_capacity,
              all_slots=27 * solver.cell_capacity, task_candidate_capacity=solver.candidate_capacity,
              max_count=int(stats["count"].max()), max_cell=int(stats["max_cell_count"].max()),
              max_candidates=int(stats["max_candidates"].max()),
              count_quantiles=quant(stats["count"]), candidates_quantiles=quant(stats["max_candidates"]),
              candidates_per_count=round(float(np.max(stats["max_candidates"] / np.maximum(stats["count"], 1))), 2)))

    x = jnp.asarray(states[:batch])
    runs = [(name, selection) for name in args.candidates.split(",") for selection in args.selections.split(",")]
    for name, selection in runs:
        cap = None if name == "none" else solver.candidate_capacity if name == "task" else int(name)
        build = builder(cloth, solver, cap, selection)
        compiled, compile_s, ms = compile_and_time(build, x, args.repeats)
        overflow, unequal = 0, 0
        for i, ref in zip(range(0, m - batch + 1, batch), lists):
            got = jax.device_get(compiled(jnp.asarray(states[i:i + batch])))
            over = np.asarray(got.overflow)
            overflow += int(over.sum())
            same = np.all(np.asarray(got.idx) == np.asarray(ref.idx), axis=(1, 2)) & np.all(
                np.asarray(got.count) == np.asarray(ref.count), axis=1)
            unequal += int(np.sum(~same & ~over))
        emit(dict(info, kind="timing", candidate_capacity=cap if cap is not None else "none", selection=selection, batch=batch,
                  ms_per_call=round(ms, 3), lists_per_s=round(batch / ms * 1e3, 1), compile_s=round(compile_s, 2),
                  overflow_states=overflow, unequal_states=unequal, states=int(len(stats["count"]))))
        log(f"L={name:>5} {selection:>7}: {ms:9.2f} ms per {batch} lists  overflow {overflow}  unequal {unequal}  "
            f"(compile {compile_s:.1f} s)")
    if args.pairs:
        time_pairs(args, cloth, solver, states, batch, info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
