"""The running count of a mask (``vhr_jax.packing.running_count``) by ``cumsum`` and by a GEMM.

Every capacity-bounded list of the generation step packs the True entries of a mask by their
running count: a particle's hits among its candidates (self-collision pairs), the pairs of all
particles, the particles near an ellipsoid, the observation's points, the replay buffer's frames.
This script times both methods at those shapes for B dressing scenes (the default batch is the
generation step's 256), alone and feeding the ``mode="drop"`` scatter they serve, and checks
that the two agree. Compile time (``lower().compile()``) is apart from the steady state, the
minimum of ``--repeats`` calls after one warm-up. One JSON line per row on stdout, a table on
stderr.

Run from the repository root, e.g.:
  python experiments/bench_packing.py --batch 8     # CPU
  python experiments/bench_packing.py               # on a GPU: 256 scenes

The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vhr_jax.packing import COUNT_METHODS, pack_slots, running_count

#: Per-scene mask shapes of a dressing generation step (gown of 4,638 particles, its solver's
#: candidate capacity L = 216 and K = 64 pairs a particle; 16,384 observation slots), and the
#: share of True entries a typical frame has.
SHAPES = {
    "pair_hits (P, L)": ((4638, 216), 0.1),
    "pair_slots (P K)": ((4638 * 64,), 0.05),
    "particles (P)": ((4638,), 0.2),
    "points (object + cloth)": ((16384,), 0.3),
}
#: Slots the packed scatter writes per row (pairs a particle keeps, pairs a scene keeps, ...).
CAPACITY = {"pair_hits (P, L)": 64, "pair_slots (P K)": 16384, "particles (P)": 1024,
            "points (object + cloth)": 4096}


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def _time(fn, arg, repeats):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(arg).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(arg))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(arg))
        times.append(time.perf_counter() - t0)
    return out, compile_s, min(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="scenes (leading axis) [default: 256]")
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per row [default: 10]")
    parser.add_argument("--methods", default=",".join(COUNT_METHODS), help="comma-separated running_count methods")
    args = parser.parse_args(argv)
    methods = [m for m in args.methods.split(",") if m]
    device = jax.devices()[0]
    log(f"jax {jax.__version__} backend {jax.default_backend()} device {device.device_kind}")
    log(f"{'shape':>26} {'method':>7} {'op':>13} {'compile s':>9} {'ms':>9}  same")
    rng = np.random.default_rng(0)
    for name, (shape, density) in SHAPES.items():
        mask = jnp.asarray(rng.uniform(size=(args.batch,) + shape) < density)
        capacity = CAPACITY[name]
        reference = None
        for method in methods:
            count = lambda m, method=method: running_count(m, method)  # noqa: E731

            def packed(m, method=method):
                """The first `capacity` True entries' positions of each row, by `method`'s slots."""
                flat = m.reshape(-1, m.shape[-1])
                slots = jax.vmap(lambda r: pack_slots(r, capacity, method))(flat)
                index = jnp.arange(m.shape[-1], dtype=jnp.int32)
                return jax.vmap(lambda s: jnp.full((capacity,), -1, jnp.int32).at[s].set(index, mode="drop"))(slots)

            for op, fn in (("count", count), ("pack+scatter", packed)):
                out, compile_s, steady_s = _time(fn, mask, args.repeats)
                if op == "count":
                    same = reference is None or bool(jnp.array_equal(out, reference))
                    reference = out if reference is None else reference
                else:
                    same = None
                row = {"shape": name, "mask_shape": [args.batch, *shape], "method": method, "op": op,
                       "compile_s": round(compile_s, 3), "steady_ms": round(1e3 * steady_s, 4),
                       "same_as_first_method": same, "backend": jax.default_backend(),
                       "device_kind": device.device_kind, "jax": jax.__version__, "machine": platform.machine()}
                print(json.dumps(row), flush=True)
                log(f"{name:>26} {method:>7} {op:>13} {compile_s:9.2f} {1e3 * steady_s:9.3f}  {same}")


if __name__ == "__main__":
    main()
