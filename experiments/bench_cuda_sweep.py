"""The constraint sweep as a shared-memory CUDA kernel (``vhr_jax.sim.cuda_sweep``) against the Pallas one.

For each cloth (the dressing gown, or an N x N grid sheet) and scene count B: one sweep from the
same displaced state by the XLA sweep (the reference), the Pallas kernel (``gs_kernel.sweep``,
what the solver runs) and the CUDA kernel, the largest difference of each from the reference
beside the largest displacement the sweep made; then the time of ``--sweeps`` sweeps in a row
(one jitted ``fori_loop``, median of ``--repeats`` calls after a warm-up) of each kernel. The
sweep's own bandwidth floor: every scene's x0 and dx read and dx written once as (P, 3) rows, the
shared constraint arrays read once, over ``--bandwidth-gbs``. One JSON line per (cloth, B,
kernel) on stdout, a table on stderr. Needs a CUDA GPU and nvcc (the kernel is compiled on first
use, ``cuda_sweep.build``); ``--host-check`` runs the kernel's arithmetic on the host instead.

With ``--pairs`` each kernel also runs cloth self-collision over a pair list per scene (the cloth
squashed to half its width along x, a few thousand pairs for the gown, found as the dressing
solver finds them): the Pallas sweep then the Pallas pair kernel (what ``color_update="kernel"``
runs), the CUDA sweep then the Pallas pair kernel, and the CUDA sweep with its pair pass in the
same kernel (``cuda_sweep.sweep_pairs``, what ``"cuda"`` runs), each against the XLA sweep then the
XLA pair solve.

With ``--search`` the script times the frame's pair search instead, on the same squashed gowns under
the dressing solver's settings: the XLA search (``neighbors.neighbor_pairs``, what ``"kernel"``
runs) and the CUDA one (``cuda_sweep.find_pairs``, what ``"cuda"`` runs), each ``--sweeps`` times in
a row, and whether the two lists are the same, slot for slot, in every scene.

  python experiments/bench_cuda_sweep.py --cloths gown,68 --scenes 256 --sweeps 40
  python experiments/bench_cuda_sweep.py --cloths gown --scenes 256 --pairs
  python experiments/bench_cuda_sweep.py --scenes 64,256 --search
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench_sim import device_bandwidth_gbs

from vhr_jax.sim import cloth as cloth_lib
from vhr_jax.sim import cuda_sweep, gs_kernel, neighbors, pair_kernel, xpbd


def make_cloth(name: str):
    if name == "gown":
        from vhr_jax.tasks import dressing

        c = dressing.default()
        return dressing.gown_cloth(c.gown, c.material, c.pose, c.tether_slack)[0]
    n = int(name)
    mesh = cloth_lib.grid_mesh(0.5, 0.5, n, n, z=0.4)
    return cloth_lib.make_cloth(mesh, grasp_particles=[0, n - 1], grasp_point=np.asarray(mesh.vertices)[n // 2])


def packed_cloth(name: str):
    """The cloth `name`, its rows in the kernels' packed layout, the colour counts and zero multipliers."""
    model = make_cloth(name)
    blocks = {k: xpbd._color_blocks(cs, model.inv_mass) for k, cs, _, _ in xpbd._sets(model)}
    packed, colors = xpbd._kernel_blocks(blocks, 1024, 4)
    zero = {k: jnp.zeros((n, packed[k].rest.shape[0]), jnp.float32) for k, _, n in gs_kernel.KINDS}
    return model, packed, colors, zero


def dressing_solver():
    """The dressing task's solver settings (its pair list's capacity and search)."""
    from vhr_jax.tasks import dressing

    return dressing.default().solver_config


def timed(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def host_check(args) -> None:
    """The kernel's arithmetic (``VhrXpbdSweepHost``, the same device functions run on the host) against
    the XLA sweep, one displaced scene per cloth: one JSON line each."""
    lib = cuda_sweep.build_host(args.build_dir)
    alpha = (60.0 * args.substeps) ** 2
    for name in args.cloths.split(","):
        model, packed, colors, zero = packed_cloth(name)
        rng = np.random.default_rng(0)
        x0 = jnp.asarray(model.rest_positions, jnp.float32)
        dx = jnp.asarray(rng.normal(size=x0.shape) * 5e-3, jnp.float32)
        want = np.asarray(jax.jit(lambda x, d: xpbd._kernel_sweep_reference(model, colors, alpha, packed, x, d, zero)[0])(x0, dx))
        moved = float(np.abs(want - np.asarray(dx)).max())
        for where in args.x0.split(","):
            got = cuda_sweep.host_sweep(lib, packed, colors, x0, dx, alpha, layout=where)
            row = {"cloth": name, "particles": model.particle_count, "check": "host_vs_xla", "x0": where,
                   "max_abs_diff": float(np.abs(got - want).max()), "moved": moved, "colors": dict(colors)}
            print(json.dumps(row), flush=True)


def squashed_gowns(model, b: int, rng) -> jax.Array:
    """B gowns squashed to half their width along x, each with its own 1 mm jitter: (B, P, 3)."""
    rest = np.asarray(model.rest_positions)
    rest = rest * np.asarray([0.5, 1.0, 1.0]) + np.asarray([rest[:, 0].mean() / 2, 0.0, 0.0])
    return jnp.asarray(rest[None] + rng.normal(size=(b,) + rest.shape) * 1e-3, jnp.float32)


def search_rows(args) -> None:
    """The pair search of B squashed gowns: XLA against CUDA, one JSON line each."""
    model = make_cloth("gown")
    solver = dressing_solver()
    settings = dict(xpbd._search_settings(model, solver), capacity=solver.pair_capacity,
                    per_particle=solver.neighbor_capacity)
    device = jax.devices()[0].device_kind
    searches = {"xla": neighbors.neighbor_pairs, "cuda": cuda_sweep.find_pairs}
    print(f"{'B':>5} {'search':>6} {'us/search':>10} {'x xla':>7} {'same':>5} {'pairs':>7}", file=sys.stderr)
    for b in (int(s) for s in args.scenes.split(",")):
        x = squashed_gowns(model, b, np.random.default_rng(b))
        found, base = {}, None
        for name, search in searches.items():
            one = jax.vmap(lambda a, search=search: search(a, model.mask, **settings))
            found[name] = jax.jit(one)(x)
            many = jax.jit(lambda a, one=one: jax.lax.fori_loop(
                0, args.sweeps, lambda i, acc: acc + one(a + 1e-9 * i).count.sum(), jnp.int32(0)))
            us = 1e6 * timed(many, x, repeats=args.repeats) / args.sweeps
            base = us if name == "xla" else base
            same = all(bool(jnp.array_equal(getattr(found[name], f), getattr(found["xla"], f)))
                       for f in ("i", "j", "count", "overflow", "max_pairs", "max_cell_count", "max_candidates"))
            count = np.asarray(found[name].count)
            row = {"cloth": "gown", "particles": model.particle_count, "scenes": b, "search": name,
                   "us_per_search": round(us, 2), "speedup_vs_xla": round(base / us, 3), "same_as_xla": same,
                   "pairs_mean": float(count.mean()), "pairs_max": int(count.max()),
                   "overflow": int(np.asarray(found[name].overflow).sum()), "device": device}
            print(json.dumps(row), flush=True)
            print(f"{b:5d} {name:>6} {us:10.1f} {base / us:7.2f} {str(same):>5} {count.mean():7.0f}", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cloths", default="gown,68", help="comma list: gown and/or grid sizes N")
    ap.add_argument("--scenes", default="256", help="comma list of scene counts B")
    ap.add_argument("--sweeps", type=int, default=40, help="sweeps per timed call")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", default="512", help="comma list of CUDA threads per scene")
    ap.add_argument("--x0", default="shared,global,positions",
                    help="what the CUDA kernel holds in shared memory (cuda_sweep.LAYOUTS), a comma list: shared "
                         "(x0 beside dx), global (dx; x0 read from global memory), positions (x0 + dx)")
    ap.add_argument("--substeps", type=int, default=40, help="h = 1 / 60 / substeps")
    ap.add_argument("--bandwidth-gbs", type=float, default=None, help="for the floor (default: the card's peak)")
    ap.add_argument("--build-dir", default=None, help="--host-check: where the host library is built")
    ap.add_argument("--pairs", action="store_true",
                    help="each kernel followed by self-collision over a pair list per scene (see the docstring)")
    ap.add_argument("--search", action="store_true",
                    help="time the frame's pair search (XLA against CUDA) on squashed gowns instead of the sweep")
    ap.add_argument("--host-check", action="store_true",
                    help="no GPU: run the kernel's projection on the host (one scene a cloth) against the XLA sweep")
    args = ap.parse_args()
    if args.host_check:
        return host_check(args)
    if jax.default_backend() != "gpu":
        sys.exit("bench_cuda_sweep needs a CUDA GPU (the kernel is CUDA only); the default backend is "
                 f"{jax.default_backend()!r}")
    cuda_sweep.ensure_registered()
    if args.search:
        return search_rows(args)
    device = jax.devices()[0].device_kind
    bandwidth = args.bandwidth_gbs or device_bandwidth_gbs(device)
    alpha = (60.0 * args.substeps) ** 2
    print(f"{'cloth':>6} {'P':>6} {'B':>5} {'kernel':>30} {'us/sweep':>10} {'x pallas':>9} {'floor':>6} "
          f"{'max diff':>10} {'moved':>9}", file=sys.stderr)
    for name in args.cloths.split(","):
        model, packed, colors, zero = packed_cloth(name)
        shared = sum(a.size * a.dtype.itemsize for k in packed for a in packed[k])
        for b in (int(s) for s in args.scenes.split(",")):
            rng = np.random.default_rng(b)
            p = model.particle_count
            rest = np.asarray(model.rest_positions)
            if args.pairs:  # half as wide along x, each scene its own 1 mm jitter: folds with a few thousand pairs
                x0 = squashed_gowns(model, b, rng)
            else:
                x0 = jnp.asarray(rest[None] + rng.normal(size=(b, 1, 3)) * 0.1, jnp.float32)
            dx = jnp.asarray(rng.normal(size=(b, p, 3)) * (5e-4 if args.pairs else 5e-3), jnp.float32)
            sweep_ref = lambda x, d: xpbd._kernel_sweep_reference(model, colors, alpha, packed, x, d, zero)[0]  # noqa: E731
            pallas = lambda x, d: gs_kernel.sweep(packed, colors, x, d, None, alpha, chunk=1024, num_warps=4)[0]  # noqa: E731
            kernels = {"pallas": pallas}
            cuda = {}
            for t in (int(s) for s in args.threads.split(",")):
                for where in args.x0.split(","):  # the layout: x0 beside dx, dx alone, or the positions
                    if p <= cuda_sweep.capacity(where):
                        cuda[f"t{t}_{where}"] = dict(threads=t, layout=where)
            if args.pairs:
                solver = dressing_solver()
                found = jax.jit(jax.vmap(lambda x: xpbd.self_collision_pairs(model, solver, x)))(x0)
                lists = (found.i, found.j, found.count)
                mu = (solver.self_collision_friction, solver.self_collision_friction * solver.kinetic_friction_ratio)
                sc = (solver.self_collision_distance,) + mu
                w = model.inv_mass

                def then_pairs(sweep):
                    def run(x, d, pi, pj, n):
                        swept = sweep(x, d)
                        vel, _ = pair_kernel.solve(x, swept, w, pi, pj, n, *sc)
                        return swept + vel
                    return run

                ref_one = lambda x, d, pi, pj, n: xpbd._solve_self_collision_pairs(x, sweep_ref(x, d), w, pi, pj, *sc)[0]  # noqa: E731
                kernels = {"pallas+pallas_pairs": then_pairs(pallas)}
                for key, kw in cuda.items():
                    kernels[f"cuda_{key}+pallas_pairs"] = then_pairs(
                        lambda x, d, kw=kw: cuda_sweep.sweep(packed, colors, x, d, alpha, **kw))
                    kernels[f"cuda_{key}_fused_pairs"] = lambda x, d, pi, pj, n, kw=kw: cuda_sweep.sweep_pairs(
                        packed, colors, x, d, alpha, w, pi, pj, n, *sc, **kw)[0]
                pair_count = np.asarray(found.count)
            else:
                lists = ()
                ref_one = sweep_ref
                for key, kw in cuda.items():
                    kernels[f"cuda_{key}"] = lambda x, d, kw=kw: cuda_sweep.sweep(packed, colors, x, d, alpha, **kw)
                pair_count = None
            want = np.asarray(jax.jit(jax.vmap(ref_one))(x0, dx, *lists))
            moved = float(np.abs(want - np.asarray(dx)).max())
            floor_us = 1e6 * (3 * b * p * 12 + shared) / (bandwidth * 1e9)
            base = None
            for kname, one in kernels.items():
                got = np.asarray(jax.jit(jax.vmap(one))(x0, dx, *lists))
                many = jax.jit(lambda x, d, *ls, one=one: jax.lax.fori_loop(
                    0, args.sweeps, lambda i, dd: jax.vmap(one)(x, dd, *ls), d))
                us = 1e6 * timed(many, x0, dx, *lists, repeats=args.repeats) / args.sweeps
                base = us if kname.startswith("pallas") else base
                row = {"cloth": name, "particles": p, "scenes": b, "kernel": kname, "us_per_sweep": round(us, 2),
                       "speedup_vs_pallas": round(base / us, 3), "max_abs_diff_vs_xla": float(np.abs(got - want).max()),
                       "moved": moved, "floor_us_per_sweep": round(floor_us, 3),
                       "floor_fraction": round(floor_us / us, 4), "colors": dict(colors), "device": device}
                if pair_count is not None:
                    row.update(pairs_mean=float(pair_count.mean()), pairs_max=int(pair_count.max()))
                print(json.dumps(row), flush=True)
                print(f"{name:>6} {p:6d} {b:5d} {kname:>30} {us:10.1f} {base / us:9.2f} {floor_us / us:6.3f} "
                      f"{row['max_abs_diff_vs_xla']:10.2e} {moved:9.2e}", file=sys.stderr)


if __name__ == "__main__":
    main()
