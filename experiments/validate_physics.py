"""Physics validation of the XPBD cloth solver: one JSON line per scenario, then a table.

Each line has `scenario`, `figure`, `target` and `pass` (and details). The same scenarios, at
smaller sizes, are tests in tests/sim/test_xpbd.py. Exit status 1 if any scenario fails.

    python experiments/validate_physics.py            # CPU default, a few minutes
    python experiments/validate_physics.py --size 31 --fuzz-scenes 50 --fuzz-frames 600
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

from vhr_jax.sim import validation as val
from vhr_jax.sim import xpbd


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=15, help="particles per side of the cloths (default 15)")
    parser.add_argument("--fuzz-scenes", type=int, default=50, help="random scenes (default 50)")
    parser.add_argument("--fuzz-frames", type=int, default=600, help="frames per random scene (default 600)")
    parser.add_argument("--fuzz-size", type=int, default=6, help="particles per side in the fuzz (default 6)")
    parser.add_argument("--method", choices=["gauss_seidel", "jacobi"], default="gauss_seidel")
    args = parser.parse_args(argv)

    config = xpbd.SolverConfig(method=args.method)
    settled = xpbd.SolverConfig(method=args.method, damping=2.0)
    n = args.size
    start = time.time()
    results = [
        val.free_fall(config=xpbd.SolverConfig(method=args.method, damping=0.0)),
        val.rest_on_box(n=n, config=config),
        *val.hanging(n=n, config=settled),
        *val.sphere_drape(n=n, config=settled),
        *val.bowl_drape(n=n, config=settled),
        *val.stacked_layers(config=settled),
        *val.fuzz(count=args.fuzz_scenes, frames=args.fuzz_frames, n=args.fuzz_size,
                  config=xpbd.SolverConfig(method=args.method, substeps=20)),
    ]
    device = jax.devices()[0]
    for r in results:
        print(json.dumps({**r.row(), "method": args.method, "device": device.device_kind}), flush=True)
    width = max(len(r.scenario) for r in results)
    print(f"\n{'scenario':<{width}}  {'figure':>12}  pass  target", file=sys.stderr)
    for r in results:
        print(f"{r.scenario:<{width}}  {r.figure:>12.6g}  {'yes' if r.passed else 'NO ':>4}  {r.target}", file=sys.stderr)
    print(f"{sum(r.passed for r in results)}/{len(results)} passed in {time.time() - start:.0f} s "
          f"on {device.platform} ({device.device_kind})", file=sys.stderr)
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
