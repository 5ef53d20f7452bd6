"""Throughput and accuracy benchmark of the XPBD cloth solver (CPU or GPU, unchanged).

Throughput mode (default): square cloths of N x N particles dropped onto a sphere over a floor
box, B scenes under ``jax.vmap`` (each scene its own drop height and sphere radius, so the batch
is real), for each projection method. One JSON line per (N, B, method) on stdout, a readable
table on stderr. Compile time (``lower().compile()``) is reported apart from the steady-state
time, which is the median of ``--repeats`` calls of the compiled rollout after one warm-up call,
each ended with ``block_until_ready``.

Minimum traffic of one substep (``bytes_per_substep``, for the whole batch): read and write
positions and velocities (4 x P x 3 floats per scene), and read every array a substep's
projection uses once per iteration: constraint ``idx``, ``rest``, ``compliance``, ``aux``,
``mask`` (and the colour tables for Gauss-Seidel), particle ``inv_mass`` and ``mask``, the grasp
arrays and the colliders. With the cloth shared by all scenes (the default) the cloth arrays are
counted once per batch, with ``--model-per-scene`` once per scene. The bandwidth floor is that
byte count over ``--bandwidth-gbs`` (default on a GPU: the card's, 3350 GB/s for an H100 SXM, 4800 for an H200); the
``floor_fraction`` is floor time / measured time (1 = at the memory-bandwidth roofline).
``bytes_rows_every_scene`` is what a sweep that runs one scene a block (the ``kernel`` and ``cuda``
colour updates) reads of the cloth's arrays: all of them for every scene, from L2 where the scenes
share them (the floor counts them once).

The SM-side floor (GPU): a sweep moves each active row's constraint data and, through shared memory,
each of its particles' three floats read and written (``sweep_sm_bytes``, per scene, not shared by
the batch) through the SMs' L1 / shared-memory data path, 128 bytes a clock an SM on Hopper.
``sm_floor_us_per_substep`` is that byte count over the SMs' peak rate (``core_count`` SMs at the
boost clock of ``DEVICE_BOOST_GHZ``), and ``floor_fraction_ceiling`` is the memory-bandwidth floor
over it: the highest ``floor_fraction`` a substep of this sweep can reach, were everything else in
it free and the data path busy every clock.

Accuracy mode (``--accuracy``): the peers' scenarios (the CPU peer harnesses' MuJoCo and Newton scripts: 0.5 m cloth,
0.1 kg, N x N; table = box top at z = 0.30, cloth 2 cm above; sphere r = 0.15 m, top at 0.45, cloth
2 cm above; hang = vertical sheet held along its top row), one scene each, with force / weight
averaged over the last ``--avg-time`` seconds, edge strain and speed at the end, and wall time
per simulated second. Keys follow the peers' JSON lines where they mean the same thing.

Run from the repository root, e.g.:
  python experiments/bench_sim.py                              # small CPU default
  python experiments/bench_sim.py --sizes 25,50,100 --batches 1,64,1024 --max-particles 0
  python experiments/bench_sim.py --accuracy --sizes 32,64 --sim-time 1.5

The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.sim import cuda_sweep, validation, xpbd
from vhr_jax.sim.colliders import Colliders, GeomType

#: The peers' cloth: 0.5 m x 0.5 m, 0.1 kg in total.
CLOTH_SIZE_M = 0.5
CLOTH_MASS_KG = 0.1
DENSITY_KG_M2 = CLOTH_MASS_KG / CLOTH_SIZE_M**2
#: H100 SXM (HBM3) peak memory bandwidth [GB/s], the default floor on a GPU.
H100_SXM_GBS = 3350.0
#: Peak memory bandwidth [GB/s] by device kind (a substring of ``device_kind``), the floor's default.
DEVICE_GBS = {"H200": 4800.0, "H100": H100_SXM_GBS}


def device_bandwidth_gbs(device_kind: str) -> float:
    """The card's peak memory bandwidth [GB/s]: ``DEVICE_GBS``'s entry, else the H100 SXM's."""
    return next((gbs for name, gbs in DEVICE_GBS.items() if name in device_kind), H100_SXM_GBS)


#: Bytes an SM's L1 / shared-memory data path moves a clock (Hopper: 128, so 33.5 TB/s over an H100 SXM's
#: 132 SMs at 1.98 GHz), and the boost clock [GHz] by device kind: the SM-side floor of a sweep.
SM_BYTES_PER_CLOCK = 128
DEVICE_BOOST_GHZ = {"H200": 1.98, "H100": 1.98}

#: Default particle x batch budget per combination on CPU (0 = no limit, the GPU default).
CPU_MAX_PARTICLES = 50_000


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def emit(row: dict):
    print(json.dumps(row), flush=True)


def device_info() -> dict:
    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device_kind": dev.device_kind,
            "device_count": jax.device_count(), "jax": jax.__version__,
            "cpu_count": os.cpu_count(), "machine": platform.machine()}


# --- bytes of one substep ---------------------------------------------------------------------


def _nbytes(tree) -> int:
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree.leaves(tree)))


def substep_bytes(model, colliders_one, config: xpbd.SolverConfig, batch: int, model_per_scene: bool) -> dict:
    """Minimum bytes one substep of `batch` scenes must move (see the module docstring)."""
    p = model.particle_count
    state = 2 * 2 * p * 3 * np.dtype(np.float32).itemsize  # x, v: read + write
    cloth = 0
    for cs in (model.stretch, model.shear, model.bend):
        cloth += _nbytes((cs.idx, cs.rest, cs.compliance, cs.aux, cs.mask))
        if config.method == "gauss_seidel":
            cloth += _nbytes(cs.colors)
    cloth += _nbytes((model.inv_mass, model.mask, model.grasp))
    cloth *= config.iterations
    world = _nbytes((colliders_one.pos, colliders_one.rot, colliders_one.size, colliders_one.friction))
    per_scene_world_state = state + world
    total = batch * per_scene_world_state + (batch if model_per_scene else 1) * cloth
    # A sweep that runs a scene a block (the Pallas and CUDA kernels) reads the whole cloth's rows for every
    # scene, from L2 where the scenes share them: bytes beyond the floor, which counts them once.
    return {"bytes_per_substep": int(total), "bytes_state_per_scene": int(state),
            "bytes_cloth_arrays": int(cloth), "bytes_colliders_per_scene": int(world),
            "bytes_rows_every_scene": int(batch * cloth)}


def sweep_sm_bytes(model, config: xpbd.SolverConfig) -> int:
    """Bytes one scene's sweep moves through an SM's L1 / shared-memory data path a substep, at the least:
    each active row's constraint data (idx and w of each particle, rest, compliance, the aux entries, mask:
    4 bytes each) loaded once, and each of its particles' three floats read from and written to shared
    memory once (24 bytes a particle of a row). Rows of a colour share no particle, so no row reuses
    another's loads; the bytes do not shrink with the batch."""
    shapes = {"stretch": (2, 0), "shear": (3, 4), "bend": (4, 4)}  # arity, aux entries (cuda_sweep.cu's KindShape)
    total = 0
    for name in shapes:
        arity, n_aux = shapes[name]
        rows = int(np.asarray(getattr(model, name).mask).sum())
        total += rows * (4 * (2 * arity + 3 + n_aux) + 24 * arity)
    return total * config.iterations


# --- throughput scenes ------------------------------------------------------------------------


def bench_scenes(n: int, batch: int, seed: int, config: xpbd.SolverConfig):
    """One cloth (shared), B start positions and B sphere-over-floor colliders.

    Every scene has the same geom types (static): a sphere of radius 0.14..0.16 m centred at
    z = 0.3 m over a floor box whose top is z = 0; the cloth starts 0..1 cm above touching.
    """
    rng = np.random.default_rng(seed)
    radius = 0.15 + 0.01 * rng.uniform(-1.0, 1.0, batch)
    gap = 0.01 * rng.uniform(0.0, 1.0, batch)
    centre_z = 0.3
    model = validation.flat_cloth(n, CLOTH_SIZE_M, 0.0, density_kg_m2=DENSITY_KG_M2)
    start_z = centre_z + radius + config.contact_distance + gap
    x0 = np.asarray(model.rest_positions)[None] + np.stack(
        [np.zeros(batch), np.zeros(batch), start_z], axis=1)[:, None, :]
    pos = np.zeros((batch, 2, 3), np.float32)
    pos[:, 0, 2] = centre_z
    pos[:, 1, 2] = -0.05
    size = np.zeros((batch, 2, 3), np.float32)
    size[:, 0, 0] = radius
    size[:, 1] = (0.5, 0.5, 0.05)
    colliders = Colliders(
        geom_type=(int(GeomType.SPHERE), int(GeomType.BOX)),
        mesh_id=(-1, -1),
        pos=jnp.asarray(pos),
        rot=jnp.asarray(np.broadcast_to(np.eye(3), (batch, 2, 3, 3)), jnp.float32),
        size=jnp.asarray(size),
        friction=jnp.full((batch, 2), validation.GEOM_FRICTION, jnp.float32),
    )
    return model, colliders, jnp.asarray(x0, jnp.float32)


def throughput_row(n, batch, method, args, info, update="scatter", layout="components", cuda_x0="auto",
                   cuda_threads=None, cuda_group=None):
    config = xpbd.SolverConfig(substeps=args.substeps[0], iterations=args.iterations, method=method,
                               color_unroll=args.color_unroll, color_update=update,
                               kernel_rows=args.kernel_rows, kernel_warps=args.kernel_warps,
                               kernel_layout=layout, cuda_x0=cuda_x0, cuda_threads=cuda_threads,
                               cuda_scenes_per_block=cuda_group)
    model, colliders, x0 = bench_scenes(n, batch, args.seed, config)
    p = model.particle_count
    frames = args.frames
    path = jnp.zeros((batch, frames, 3), jnp.float32)

    def one(m, col, x, pth):
        state = xpbd.init_state(m, jnp.zeros(3, jnp.float32), x=x)
        return xpbd.rollout(m, col, state, pth, config=config)

    if args.model_per_scene:
        models = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), model)
        fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0)))
        call_args = (models, colliders, x0, path)
    else:
        fn = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))
        call_args = (model, colliders, x0, path)

    t0 = time.perf_counter()
    compiled = fn.lower(*call_args).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled(*call_args))
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*call_args))
        times.append(time.perf_counter() - t0)
    steady = statistics.median(times)
    final, roll = out
    profile = []
    if args.profile:
        import kernel_profile  # experiments/, beside this script

        profile = kernel_profile.top_ops(lambda: compiled(*call_args), compiled.as_text(), repeats=2)
        log(f"  top ops, {n}x{n} B={batch} {method} ({config.color_update}):\n" + kernel_profile.format_rows(profile))
    substeps_total = frames * config.substeps
    per_substep = steady / substeps_total
    one_col = jax.tree.map(lambda a: a[0], colliders)
    row = {
        "kind": "throughput", "size": n, "particles": p, "batch": batch, "method": method,
        "frames": frames, "substeps": config.substeps, "iterations": config.iterations, "color_unroll": config.color_unroll,
        "color_update": config.color_update, "kernel_rows": config.kernel_rows,
        "kernel_warps": config.kernel_warps, "kernel_layout": config.kernel_layout,
        "cuda_x0": config.cuda_x0, "cuda_threads": config.cuda_threads,
        "cuda_scenes_per_block": config.cuda_scenes_per_block, "model_per_scene": bool(args.model_per_scene),
        "compile_s": round(compile_s, 3), "first_call_s": round(first_s, 4),
        "steady_s": round(steady, 5), "steady_s_all": [round(t, 5) for t in times],
        "particle_substeps_per_s": round(batch * p * substeps_total / steady, 1),
        "us_per_substep": round(1e6 * per_substep, 3),
        "blown_up_scenes": int(np.asarray(final.blown_up).sum()),
        "finite": bool(np.isfinite(np.asarray(final.x)).all()),
        "touching_frac_end": round(float(np.asarray(roll.contacts.touching)[:, -1].mean()), 4),
    }
    row.update(substep_bytes(model, one_col, config, batch, args.model_per_scene))
    bw = args.bandwidth_gbs
    if bw is None and info["backend"] in ("gpu", "cuda"):
        bw = device_bandwidth_gbs(info["device_kind"])
    if bw:
        floor = row["bytes_per_substep"] / (bw * 1e9)
        row.update(bandwidth_gbs=bw, floor_us_per_substep=round(1e6 * floor, 4),
                   floor_fraction=round(floor / per_substep, 6),
                   achieved_gbs=round(row["bytes_per_substep"] / per_substep / 1e9, 3))
    sms = getattr(jax.devices()[0], "core_count", None)
    ghz = next((g for name, g in DEVICE_BOOST_GHZ.items() if name in info["device_kind"]), None)
    if bw and sms and ghz:
        # The sweep alone at the SMs' peak L1 / shared-memory rate: no substep is faster, so floor time over it
        # bounds the floor fraction a substep can reach (were the rest of the substep free).
        sm_bytes = batch * sweep_sm_bytes(model, config)
        sm_floor = sm_bytes / (sms * SM_BYTES_PER_CLOCK * ghz * 1e9)
        row.update(sm_count=int(sms), sm_bytes_per_substep=int(sm_bytes),
                   sm_floor_us_per_substep=round(1e6 * sm_floor, 4),
                   floor_fraction_ceiling=round(floor / sm_floor, 4))
    row.update(info)
    if profile:
        row["top_ops"] = profile
    if args.device_label:
        row["device_label"] = args.device_label
    return row


def run_throughput(args, info):
    budget = args.max_particles
    if budget is None:
        budget = CPU_MAX_PARTICLES if info["backend"] == "cpu" else 0
    skipped, rows = [], []
    header = (f"{'N':>4} {'P':>6} {'B':>5} {'method':>26} {'compile s':>9} {'steady s':>9} "
              f"{'p-substeps/s':>12} {'us/substep':>10} {'MB/substep':>10} {'floor frac':>10} {'ceiling':>8}")
    log(header)
    for n in args.sizes:
        for batch in args.batches:
            for method, update, layout, cuda_x0, threads, group in itertools.product(
                    args.methods, args.color_update, args.kernel_layout, args.cuda_x0, args.cuda_threads,
                    args.cuda_group):
                if method == "jacobi" and update != args.color_update[0]:
                    continue  # the colour update is a Gauss-Seidel setting
                if layout != args.kernel_layout[0] and (method == "jacobi" or update != "kernel"):
                    continue  # the layout is a setting of the kernel sweep
                cuda_variant = (cuda_x0, threads, group) != (args.cuda_x0[0], args.cuda_threads[0], args.cuda_group[0])
                if cuda_variant and (method == "jacobi" or update != "cuda"):
                    continue  # the layout, threads and group are settings of the cuda sweep
                if update == "cuda" and method != "jacobi" and (threads or group):
                    try:  # a block of `group` scenes must fit 1,024 threads and a block's shared memory
                        cuda_sweep._launch_shape(n * n, threads or None, None if cuda_x0 == "auto" else cuda_x0,
                                                 group or None)
                    except ValueError as e:
                        log(f"  skipped {n}x{n}, {threads or 'auto'} threads, {group or 'auto'} scenes a block: {e}")
                        continue
                if budget and n * n * batch > budget:
                    skipped.append({"size": n, "batch": batch, "method": method,
                                    "particles_x_batch": n * n * batch})
                    continue
                row = throughput_row(n, batch, method, args, info, update, layout, cuda_x0, threads or None,
                                     group or None)
                rows.append(row)
                emit(row)
                frac = row.get("floor_fraction")
                label = method if method == "jacobi" else f"gs/{update}" + (f"/{layout}" if update == "kernel" else "")
                if update == "cuda" and method != "jacobi":
                    label += f"/{cuda_x0}/t{threads or 'auto'}/g{group or 'auto'}"
                log(f"{n:>4} {row['particles']:>6} {batch:>5} {label:>26} {row['compile_s']:>9.2f} "
                    f"{row['steady_s']:>9.4f} {row['particle_substeps_per_s']:>12.3e} "
                    f"{row['us_per_substep']:>10.1f} {row['bytes_per_substep'] / 1e6:>10.3f} "
                    f"{'-' if frac is None else f'{frac:.3g}':>10} {row.get('floor_fraction_ceiling', '-'):>8}")
    if skipped:
        emit({"kind": "skipped", "max_particles": budget,
              "reason": "particles x batch above --max-particles", "combos": skipped, **info})
        log(f"skipped (particles x batch > {budget}): "
            + ", ".join(f"{s['size']}x{s['size']} B={s['batch']} {s['method']}" for s in skipped))


# --- accuracy on the peers' scenarios ---------------------------------------------------------


def peer_scenario(scenario: str, n: int, config: xpbd.SolverConfig, tethers: bool = False):
    """(model, colliders, gripper) of the peers' scenario (geometry of mujoco_cloth.py).

    `tethers` adds long-range attachments to the grasp (hang only: the others have no grasp)."""
    if scenario == "table":
        colliders = validation.colliders_of([(GeomType.BOX, (0.0, 0.0, 0.25), (0.4, 0.4, 0.05))])
        model = validation.flat_cloth(n, CLOTH_SIZE_M, 0.32, density_kg_m2=DENSITY_KG_M2)
        return model, colliders, np.zeros(3)
    if scenario == "sphere":
        colliders = validation.colliders_of([(GeomType.SPHERE, (0.0, 0.0, 0.3), (0.15, 0.0, 0.0))])
        model = validation.flat_cloth(n, CLOTH_SIZE_M, 0.47, density_kg_m2=DENSITY_KG_M2)
        return model, colliders, np.zeros(3)
    if scenario == "hang":
        model, grip = validation.hanging_cloth(n, CLOTH_SIZE_M, 1.0, density_kg_m2=DENSITY_KG_M2,
                                               tethers=tethers)
        return model, None, grip
    raise ValueError(f"unknown scenario {scenario!r}")


def accuracy_row(scenario, n, method, substeps, args, info, tethers=False):
    config = xpbd.SolverConfig(substeps=substeps, iterations=args.iterations, method=method)
    model, colliders, grip = peer_scenario(scenario, n, config, tethers)
    frames = int(round(args.sim_time / config.frame_dt))
    navg = max(1, int(round(args.avg_time / config.frame_dt)))
    grip = jnp.asarray(grip, jnp.float32)
    state = xpbd.init_state(model, grip)
    path = jnp.tile(grip, (frames, 1))
    fn = jax.jit(lambda s, pth: xpbd.rollout(model, colliders, s, pth, config=config))
    t0 = time.perf_counter()
    compiled = fn.lower(state, path).compile()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(args.repeats_accuracy):
        t0 = time.perf_counter()
        final, out = jax.block_until_ready(compiled(state, path))
        walls.append(time.perf_counter() - t0)
    wall = statistics.median(walls)
    p = model.particle_count
    mass = float(model.total_mass)
    mg = mass * xpbd.STANDARD_GRAVITY
    c = out.contacts
    x = np.asarray(final.x)
    v = np.asarray(final.v)
    e = np.asarray(model.stretch.idx)
    strain = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1) / np.asarray(model.stretch.rest) - 1.0
    row = {
        "peer": "vhr_jax", "kind": "accuracy", "solver": method + ("+tethers" if tethers else ""),
        "tethers": tethers, "scenario": scenario, "n": n,
        "nparticles": p, "dt": config.h, "frame_dt": config.frame_dt, "substeps": substeps,
        "iterations": config.iterations, "damping": config.damping,
        "contact_distance": config.contact_distance, "friction": validation.GEOM_FRICTION,
        "stretch_modulus_n_m": "default", "sim_time_s": frames * config.frame_dt, "frames": frames,
        "repeats": args.repeats_accuracy, "compile_s": round(compile_s, 3),
        "wall_s_median": round(wall, 4), "wall_s_all": [round(w, 4) for w in walls],
        "wall_per_sim_s": round(wall / (frames * config.frame_dt), 4),
        "ms_per_step": round(1e3 * wall / frames, 4),
        "ms_per_substep": round(1e3 * wall / (frames * substeps), 5),
        "particle_steps_per_s": round(p * frames * substeps / wall, 1),
        "particle_frames_per_s": round(p * frames / wall, 1),
        "avg_frames": navg, "mass_kg": round(mass, 6),
    }
    if scenario == "hang":
        anchor = np.asarray(c.anchor_force)[-navg:].mean(axis=0)
        row.update(pin_force_z_over_mg=round(float(anchor[2] / mg), 5),
                   pin_force_norm_over_mg=round(float(np.linalg.norm(anchor) / mg), 5))
    else:
        force = np.asarray(c.force)[-navg:]
        normal = np.asarray(c.normal)[-navg:]
        total = validation.total_contact_force(c)[-navg:].mean(axis=0)
        row.update(sum_normal_over_mg=round(float(force.sum(-1).mean() / mg), 5),
                   normal_z_over_mg=round(float((force * normal[..., 2]).sum(-1).mean() / mg), 5),
                   total_contact_z_over_mg=round(float(total[2] / mg), 5),
                   touching_end=int(np.asarray(c.touching)[-1].sum()))
    speed = np.linalg.norm(v, axis=1)
    row.update(vmax_end=round(float(speed.max()), 6),
               edge_strain_max=round(float(np.nanmax(strain)), 5),
               edge_strain_mean=round(float(np.nanmean(np.abs(strain))), 6),
               finite=bool(np.isfinite(x).all() and np.isfinite(v).all()),
               blown_up=bool(final.blown_up), valid_frames=int(np.asarray(c.valid).sum()),
               zmin=round(float(x[:, 2].min()), 4))
    row.update(info)
    if args.device_label:
        row["device_label"] = args.device_label
    return row


def run_accuracy(args, info):
    log(f"{'scenario':>8} {'N':>4} {'method':>12} {'subst':>5} {'wall/sim s':>10} {'p-steps/s':>10} "
        f"{'F/mg':>8} {'strain max':>10} {'mean':>9} {'vmax':>8}")
    for scenario in args.scenarios:
        for n in args.sizes:
            for method in args.methods:
                variants = [False, True] if args.tethers and scenario == "hang" else [False]
                for substeps, tethers in ((s, t) for t in variants for s in args.substeps):
                    row = accuracy_row(scenario, n, method, substeps, args, info, tethers)
                    emit(row)
                    force = row.get("total_contact_z_over_mg", row.get("pin_force_z_over_mg"))
                    log(f"{scenario:>8} {n:>4} {row['solver']:>12} {substeps:>5} {row['wall_per_sim_s']:>10.3f} "
                        f"{row['particle_steps_per_s']:>10.3e} {force:>8.4f} {row['edge_strain_max']:>10.5f} "
                        f"{row['edge_strain_mean']:>9.6f} {row['vmax_end']:>8.4f}")


def _ints(text):
    return [int(t) for t in text.split(",") if t]


def _strs(text):
    return [t for t in text.split(",") if t]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=_ints, default=None,
                    help="cloth sizes N (N x N particles); default 25,50,100 (accuracy: 32,64)")
    ap.add_argument("--batches", type=_ints, default=[1, 64, 1024], help="scenes per vmap")
    ap.add_argument("--methods", type=_strs, default=["gauss_seidel", "jacobi"])
    ap.add_argument("--frames", type=int, default=1, help="frames per timed rollout")
    ap.add_argument("--substeps", type=_ints, default=[40],
                    help="substeps per frame (accuracy mode: a comma list is swept)")
    ap.add_argument("--iterations", type=int, default=1)
    ap.add_argument("--color-unroll", type=int, default=1,
                    help="unroll factor of the Gauss-Seidel colour loop (SolverConfig.color_unroll)")
    ap.add_argument("--profile", action="store_true",
                    help="trace two calls of every throughput program and add its top ops (kernel_profile.py)")
    ap.add_argument("--color-update", default="scatter",
                    help="how a colour's corrections reach the particles (SolverConfig.color_update: scatter, "
                         "gather, kernel (the whole sweep as one Pallas kernel), coalesced (particle-major "
                         "under vmap), cuda (the shared-memory CUDA kernel, a GPU only)); a comma list times each "
                         "in the same process")
    ap.add_argument("--kernel-layout", type=_strs, default=["vec4"],
                    help="'kernel' sweep particle layouts, comma-separated: vec4 (the default), components "
                         "(SolverConfig.kernel_layout)")
    ap.add_argument("--kernel-rows", type=int, default=1024,
                    help="rows a 'kernel' sweep projects at once (SolverConfig.kernel_rows)")
    ap.add_argument("--kernel-warps", type=int, default=4,
                    help="GPU warps of a 'kernel' sweep's program (SolverConfig.kernel_warps)")
    ap.add_argument("--cuda-x0", type=_strs, default=["auto"],
                    help="what the 'cuda' sweep holds in shared memory, comma-separated (SolverConfig.cuda_x0: auto, "
                         "shared, global, positions)")
    ap.add_argument("--cuda-threads", type=_ints, default=[0],
                    help="CUDA threads of a scene's block in the 'cuda' sweep, comma-separated (0: the kernel's "
                         "choice; SolverConfig.cuda_threads)")
    ap.add_argument("--cuda-group", type=_ints, default=[0],
                    help="scenes a block of the 'cuda' sweep holds, comma-separated (0: the kernel's choice; "
                         "SolverConfig.cuda_scenes_per_block)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls after the warm-up")
    ap.add_argument("--max-particles", type=int, default=None,
                    help=f"skip combos with N*N*batch above this (default {CPU_MAX_PARTICLES} on CPU, "
                         "no limit on GPU; 0 = no limit)")
    ap.add_argument("--model-per-scene", action="store_true",
                    help="give every scene its own copy of the cloth arrays (vmapped, not shared)")
    ap.add_argument("--bandwidth-gbs", type=float, default=None,
                    help=f"memory bandwidth for the floor (default on GPU: the card's, DEVICE_GBS; else {H100_SXM_GBS})")
    ap.add_argument("--device-label", default="", help="free text copied into every row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--accuracy", action="store_true", help="run the peers' scenarios instead")
    ap.add_argument("--scenarios", type=_strs, default=["table", "sphere", "hang"])
    ap.add_argument("--tethers", action="store_true",
                    help="accuracy: also run the hang scenario with tethers to the grasp")
    ap.add_argument("--sim-time", type=float, default=1.5, help="accuracy: simulated seconds")
    ap.add_argument("--avg-time", type=float, default=0.1,
                    help="accuracy: forces averaged over the last T seconds (MuJoCo peer: 0.1)")
    ap.add_argument("--repeats-accuracy", type=int, default=1,
                    help="accuracy: timed runs (median), after compile; the peers used 1 here")
    args = ap.parse_args(argv)
    args.color_update = _strs(args.color_update)
    if args.sizes is None:
        args.sizes = [32, 64] if args.accuracy else [25, 50, 100]
    info = device_info()
    log(f"jax {info['jax']} backend {info['backend']} device {info['device_kind']} "
        f"({info['device_count']} devices), {info['cpu_count']} CPUs")
    if args.accuracy:
        run_accuracy(args, info)
    else:
        run_throughput(args, info)


if __name__ == "__main__":
    main()
