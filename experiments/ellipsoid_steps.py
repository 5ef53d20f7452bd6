"""How many Newton steps the ellipsoid distance needs: its error against a float64 reference.

`colliders.ellipsoid_sdf` finds the root of Eberly's secular equation with a fixed number of
Newton steps (`colliders.ELLIPSOID_NEWTON_STEPS`). This script runs the real kernel in float64
with 4 to 24 steps on random points around ellipsoids of growing eccentricity (in and outside,
near the surface, near the thin axis' plane down to 1e-12 of its semi-axis, far out) and
compares its distance with `sim.validation.ellipsoid_closest_reference` (a 200-halving float64
bisection of the Lagrange condition in the multiplier shifted by b^2: no cancellation at the thin axis). One JSON line per (eccentricity,
steps) with the largest and the 99.9th-percentile distance error in metres; a table on stderr.

    JAX_PLATFORMS=cpu python experiments/ellipsoid_steps.py --points 20000
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from vhr_jax.sim import colliders, validation

#: Largest semi-axis [m]; the smallest is this over the ratio.
LARGEST_SEMI_AXIS_M = 0.5
#: Eccentricity classes: the largest semi-axis ratio a_max / a_min of the sampled ellipsoids.
RATIOS = (3, 10, 100, 500)
def sample(rng, count, ratio):
    """Ellipsoids with a_max / a_min = ratio (random middle axis, random order) and test points."""
    a_max = LARGEST_SEMI_AXIS_M
    a = np.stack([np.full(count, a_max), np.full(count, a_max / ratio),
                  a_max / ratio ** rng.uniform(0, 1, count)], axis=1)
    a = np.take_along_axis(a, np.argsort(rng.uniform(size=a.shape), axis=1), axis=1)
    x = rng.normal(size=(count, 3)) * a * 10.0 ** rng.uniform(-1, 1.5, (count, 1))
    kind = np.arange(count) % 4
    thin = np.argmin(a, axis=1)
    rows = np.flatnonzero(kind == 1)  # near the thin axis' plane
    x[rows, thin[rows]] = a[rows, thin[rows]] * 10.0 ** rng.uniform(-12, -1, len(rows)) * rng.choice([-1, 1], len(rows))
    rows = np.flatnonzero(kind == 2)  # near the surface
    u = x[rows] / np.linalg.norm(x[rows] / a[rows], axis=1, keepdims=True)
    x[rows] = u * (1.0 + rng.choice([-1, 1], (len(rows), 1)) * 10.0 ** rng.uniform(-7, -2, (len(rows), 1)))
    rows = np.flatnonzero(kind == 3)  # near two planes
    other = (thin[rows] + rng.integers(1, 3, len(rows))) % 3
    x[rows, thin[rows]] *= 10.0 ** rng.uniform(-12, 0, len(rows))
    x[rows, other] *= 10.0 ** rng.uniform(-12, 0, len(rows))
    return x, a


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=20000, help="points per eccentricity class")
    parser.add_argument("--steps", default="4,8,10,12,14,16,20,24")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    steps = [int(s) for s in args.steps.split(",")]
    rng = np.random.default_rng(args.seed)
    default = colliders.ELLIPSOID_NEWTON_STEPS
    rows = []
    with jax.enable_x64(True):
        for ratio in RATIOS:
            x, a = sample(rng, args.points, ratio)
            ref = validation.ellipsoid_closest_reference(x, a)[1]
            for k in steps:
                colliders.ELLIPSOID_NEWTON_STEPS = k  # read when the kernel is traced
                try:
                    phi = np.asarray(jax.jit(jax.vmap(lambda p, s: colliders.ellipsoid_sdf(p, s)[0]))(x, a))
                finally:
                    colliders.ELLIPSOID_NEWTON_STEPS = default
                err = np.abs(phi - ref)
                row = {"semi_axis_ratio": ratio, "newton_steps": k, "points": int(len(x)),
                       "max_error_m": float(err.max()), "p999_error_m": float(np.percentile(err, 99.9)),
                       "default_steps": default}
                rows.append(row)
                print(json.dumps(row), flush=True)
    print("\n| a_max / a_min | Newton steps | largest distance error [m] | 99.9th percentile [m] |", file=sys.stderr)
    print("|---|---|---|---|", file=sys.stderr)
    for r in rows:
        print(f"| {r['semi_axis_ratio']} | {r['newton_steps']} | {r['max_error_m']:.1e} | {r['p999_error_m']:.1e} |",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
