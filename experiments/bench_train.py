"""Throughput of the training program: labelled frames generated per second and optimiser steps per second.

One JSON line per (task, model, envs) row on stdout, a readable table on stderr. Per row, in one
process: a ``vhr_jax.train.Trainer`` of the preset's config (task, model family, ``--envs``
scenes per task); *generation* times ``Trainer.generate`` (``data.generation_steps_per_chunk``
steps: every scene simulates ``frame_stride`` frames and its newest frame is rendered, voxel
filtered, cropped and labelled, then written into the device buffer; ended trajectories are
replaced); *training* times ``Trainer.train_only`` (``train.train_steps_per_chunk`` Adam steps of
``--batch-size`` frames sampled from the filled buffer, the radius graph / FPS built inside);
generation is timed once per task and batch (it does not depend on the model; ``--models none``
times generation alone, with a GNS trainer's stream, and leaves the training keys out). Minimum over
``--repeats`` calls after a compiling call (its time is ``*_compile_s``).

Keys: `task`, `model`, `preset`, `envs`, `particles` (per scene), `substeps`, `frame_stride`,
`capacity` (N), `gen_frames_per_s` (observed, labelled frames per second), `gen_valid_frames_per_s`
(those usable for training), `sim_frames_per_s` (simulated frames: x frame_stride),
`train_steps_per_s`, `train_frames_per_s` (x batch size), `gen_s`, compile times, `device`.

    python experiments/bench_train.py                                   # paper sizes (GPU)
    python experiments/bench_train.py --preset smoke --tasks bathing --envs 4 --repeats 1   # CPU
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
import time

import jax
import numpy as np

from vhr_jax import cli
from vhr_jax import config as config_lib
from vhr_jax import train as train_lib


def timed(fn, carry, repeats):
    t0 = time.perf_counter()
    carry, out = fn(carry)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry, out = fn(carry)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    return carry, out, compile_s, min(times)


def make_trainer(task, model, envs, args):
    overrides = [f"model.family={model}", f"data.envs={envs}", f"train.batch_size={args.batch_size}",
                 f"data.generation_steps_per_chunk={args.gen_steps}", f"train.train_steps_per_chunk={args.train_steps}",
                 f"train.steps={args.train_steps}", f"train.checkpoint_every={args.train_steps}",
                 f"data.resets_per_step={min(args.resets, envs)}", f"data.frame_stride={args.frame_stride}",
                 f"data.buffer_frames={max(4096, 2 * envs * len(config_lib.TaskChoice(task).tasks))}",
                 "data.min_buffer_frames=0", *args.override]
    return train_lib.Trainer(cli.apply_overrides(config_lib.preset(args.preset, task), overrides))


def progress(task, model, what, t0=None):
    """A stderr line per stage, so a run stopped at a time limit shows where its time went."""
    took = "" if t0 is None else f" ({time.perf_counter() - t0:.1f} s)"
    print(f"  [{task} {model}] {what}{took}", file=sys.stderr, flush=True)


#: The named scopes a generation step's op time is summed over (innermost wins).
GEN_SCOPES = ("predict", "cloth_constraints", "self_collision", "neighbor_list", "grasp", "tethers", "contacts",
              "render_cloth", "compact_cloth_pixels", "voxel_cloth", "crop", "labels", "render_object",
              "object_cloud", "cast_geoms")


#: The named scopes a training step's op time is summed over (innermost wins): the buffer sample,
#: the position noise, the models' graph / sampling stages and layers, the optimiser update.
TRAIN_SCOPES = ("sample", "noise", "radius_graph", "compact_batch_edges", "encode", "process", "decode",
                "farthest_point_sampling", "ball_query", "interpolate", "optimizer")


def profile_call(fn, carry, groups, task, model, what):
    """Trace two calls of the jitted `fn` (carry -> (carry, out); it donates the carry, which goes on):
    the top ops and the op time per named scope of `groups`, per phase (forward / backward) and per op kind."""
    import kernel_profile  # experiments/, beside this script
    hlo = fn.lower(carry).compile().as_text()
    state = [carry]

    def call():
        state[0], out = fn(state[0])
        return out

    out = kernel_profile.profile(call, hlo, groups, repeats=2)
    progress(task, model, f"{what} op time (ms per call):\n  per scope:\n" + kernel_profile.format_view(out["scopes"], "scope")
             + "\n  per phase:\n" + kernel_profile.format_view(out["phases"], "phase")
             + "\n  per kind:\n" + kernel_profile.format_view(out["kinds"], "kind")
             + "\n  top ops:\n" + kernel_profile.format_rows(out["top_ops"])
             + "".join(f"\n  top ops of {scope}:\n" + kernel_profile.format_rows(rows)
                       for scope, rows in list(out["scope_ops"].items())[:6]))
    return state[0], out


def profile_generation(trainer, carry, task, model):
    """Two generation calls profiled (``GEN_SCOPES``, plus ``reset_*`` / ``simulate_observe_*``)."""
    groups = GEN_SCOPES + tuple(f"{p}_{s.task.name.lower()}" for s in trainer.sources for p in ("reset", "simulate_observe"))
    return profile_call(trainer.generate, carry, groups, task, model, "generation")


def profile_training(trainer, carry, task, model):
    """Two training calls (``train.train_steps_per_chunk`` steps each) profiled (``TRAIN_SCOPES``)."""
    return profile_call(trainer.train_only, carry, TRAIN_SCOPES, task, model, "training")


def run_task(task, envs, args):
    """Rows of one task and batch: generation timed once (it does not depend on the model)."""
    rows, buffer, generation = [], None, None
    for model in args.models.split(","):
        t0 = time.perf_counter()
        trainer = make_trainer(task, "gnn" if model == "none" else model, envs, args)
        progress(task, model, "trainer built", t0)
        config = trainer.config
        t0 = time.perf_counter()
        carry = trainer.initial(jax.random.PRNGKey(0))  # placed as generate returns it: one compile
        jax.block_until_ready(carry)
        init_s = time.perf_counter() - t0
        progress(task, model, "carry initialised", t0)
        if buffer is None:
            t0 = time.perf_counter()
            carry, info, gen_compile_s, gen_s = timed(trainer.generate, carry, args.repeats)
            progress(task, model, f"generation compiled in {gen_compile_s:.1f} s, timed", t0)
            info = jax.device_get(info)
            frames = int(info.frames)
            generation = {"gen_frames_per_s": frames / gen_s, "gen_valid_frames_per_s": int(info.valid_frames) / gen_s,
                          "sim_frames_per_s": frames * config.data.frame_stride / gen_s, "gen_s": gen_s,
                          "gen_compile_s": gen_compile_s}
            buffer = carry.buffer
            if args.profile:
                carry, generation["gen_profile"] = profile_generation(trainer, carry, task, model)
        else:
            carry = carry.replace(buffer=buffer)
        training = {}
        if model != "none":
            t0 = time.perf_counter()
            carry, (_, overflowed), train_compile_s, train_s = timed(trainer.train_only, carry, args.repeats)
            progress(task, model, f"training compiled in {train_compile_s:.1f} s, timed", t0)
            buffer = carry.buffer
            training = {"train_steps_per_s": args.train_steps / train_s,
                        "train_frames_per_s": args.train_steps * config.train.batch_size / train_s,
                        "train_compile_s": train_compile_s,
                        # sampled frames the last timed call's loss left out for a model overflow (batch edge budget)
                        "train_overflow_frames": int(np.sum(np.asarray(overflowed)))}
            if args.profile_train:
                carry, training["train_profile"] = profile_training(trainer, carry, task, model)
                buffer = carry.buffer
        source = trainer.sources[0]
        rows.append({
            "task": task, "model": model, "preset": args.preset, "envs": envs,
            "particles": int(np.asarray(trainer.stream._cloths[0].mask).sum()),
            "substeps": source.task_config.solver_config.substeps, "frame_stride": config.data.frame_stride,
            "capacity": trainer.stream.capacity, "batch_size": config.train.batch_size, **generation,
            **training, "init_s": init_s, "color_update": source.task_config.solver_config.color_update,
            "device": args.device_label or jax.devices()[0].device_kind,
        })
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", default="dressing,bathing,dish_washing,primitive_shapes")
    parser.add_argument("--models", default="gnn,pointnet2", help="comma list of gnn, pointnet2, mlp, none (generation only)")
    parser.add_argument("--preset", default="paper", choices=[p.value for p in config_lib.Preset])
    parser.add_argument("--envs", default="256", help="comma list of scenes per task")
    parser.add_argument("--frame-stride", type=int, default=1)
    parser.add_argument("--gen-steps", type=int, default=4, help="generation steps per timed call")
    parser.add_argument("--train-steps", type=int, default=20, help="optimiser steps per timed call")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--resets", type=int, default=4, help="data.resets_per_step")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device-label", default=None)
    parser.add_argument("--profile", action="store_true",
                        help="trace two generation calls: op time per named scope and the top ops (gen_profile key)")
    parser.add_argument("--profile-train", action="store_true",
                        help="trace two training calls: op time per named scope, phase and op kind, and the top ops "
                             "(train_profile key)")
    parser.add_argument("--override", action="append", default=[], help="a dotted config override (repeatable)")
    parser.add_argument("--dump-hlo", default=None, metavar="DIR",
                        help="write each task's compiled generation program (XLA's optimised HLO text, gzipped) "
                             "into DIR and time nothing")
    args = parser.parse_args(argv)
    if args.dump_hlo:
        return dump_hlo(args)
    rows = []
    for task in args.tasks.split(","):
        for envs in (int(e) for e in args.envs.split(",")):
            rows += run_task(task, envs, args)
    print_table(rows)


def dump_hlo(args):
    """The optimised HLO of each task's generation program, compiled for the abstract carry (no scene is
    simulated), as DIR/<task>_<envs>_generate.hlo.txt.gz; one JSON line per program."""
    os.makedirs(args.dump_hlo, exist_ok=True)
    for task in args.tasks.split(","):
        for envs in (int(e) for e in args.envs.split(",")):
            trainer = make_trainer(task, "gnn", envs, args)
            t0 = time.perf_counter()
            text = trainer.generate.lower(trainer.abstract_carry()).compile().as_text()
            path = os.path.join(args.dump_hlo, f"{task}_{envs}_generate.hlo.txt.gz")
            with gzip.open(path, "wt") as f:
                f.write(text)
            print(json.dumps({"task": task, "envs": envs, "hlo": path, "chars": len(text),
                              "compile_s": time.perf_counter() - t0, "device": jax.devices()[0].device_kind}), flush=True)


def print_table(rows, out=sys.stderr):
    header = (f"{'task':>17} {'model':>9} {'envs':>5} {'P':>5} {'gen fr/s':>9} {'valid fr/s':>10} "
              f"{'train st/s':>10} {'gen s':>8} {'compile s (gen/train)':>22}")
    print(header, file=out)
    for r in rows:
        print(f"{r['task']:>17} {r['model']:>9} {r['envs']:>5} {r['particles']:>5} {r['gen_frames_per_s']:>9.0f} "
              f"{r['gen_valid_frames_per_s']:>10.0f} {r.get('train_steps_per_s', float('nan')):>10.1f} {r['gen_s']:>8.3f} "
              f"{r['gen_compile_s']:>10.1f}/{r.get('train_compile_s', float('nan')):<10.1f}", file=out)


if __name__ == "__main__":
    main()
