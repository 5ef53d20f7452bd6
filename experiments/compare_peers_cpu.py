"""Our XPBD solver against the MuJoCo flex and Newton XPBD peers on the same cloth scenarios.

Reads the JSON lines of the three runs (non-JSON lines such as Warp's banner are skipped):
  mujoco_cloth.py (peer "mujoco"), newton_cloth.py (peer "newton"), and
  experiments/bench_sim.py --accuracy (peer "vhr_jax"),
and prints one JSON line per (solver, scenario, N) on stdout, then a Markdown table.

Columns: wall seconds per simulated second (the cost that counts, whatever the time step),
particle-steps per second (particles x time steps / wall s; a step is the solver's own dt: MuJoCo
5 ms, Newton 1/600 s, ours one substep = frame_dt / substeps), force / weight (table and sphere:
vertical total contact force, normal + friction; hang: vertical pin / anchor force), edge strain
max / mean and the largest speed at the end, and our wall time relative to the fastest peer.

Usage:
  python experiments/compare_peers_cpu.py experiments/logs/mujoco_cpu.jsonl \
      experiments/logs/newton_xpbd_cpu.jsonl experiments/logs/vhr_jax_accuracy_cpu.jsonl
"""

from __future__ import annotations

import argparse
import json

SCENARIO_ORDER = {"table": 0, "sphere": 1, "hang": 2}


def read_jsonl(path):
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line.startswith("{"):
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if "scenario" in row and "n" in row:
                rows.append(row)
    return rows


def label(row) -> str:
    peer = row.get("peer")
    if peer == "mujoco":
        return f"mujoco/{row['solver']} ({row['iterations']} it max)"
    if peer == "newton":
        return f"newton/{row['solver']} ({row['iterations']} it, kappa {row.get('kappa', 0):.2g})"
    if peer == "vhr_jax":
        return f"vhr_jax/{row['solver']} ({row['substeps']} substeps x {row['iterations']} it)"
    return str(peer)


def normalise(row) -> dict:
    force = row.get("total_contact_z_over_mg")
    if force is None:
        force = row.get("pin_force_z_over_mg")
    return {
        "solver": label(row), "peer": row.get("peer"), "scenario": row["scenario"], "n": row["n"],
        "particles": row.get("nparticles", row.get("nvert")), "dt": row["dt"],
        "sim_time_s": row.get("sim_time_s"),
        "wall_per_sim_s": row["wall_per_sim_s"], "particle_steps_per_s": row["particle_steps_per_s"],
        "force_z_over_mg": force, "sum_normal_over_mg": row.get("sum_normal_over_mg"),
        "edge_strain_max": row["edge_strain_max"], "edge_strain_mean": row["edge_strain_mean"],
        "vmax_end": row["vmax_end"],
        "finite": row.get("finite", True),
    }


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("logs", nargs="+", help="JSONL logs (MuJoCo, Newton, vhr_jax --accuracy)")
    args = ap.parse_args(argv)
    rows = [normalise(r) for path in args.logs for r in read_jsonl(path)]
    fastest_peer = {}
    for r in rows:
        if r["peer"] != "vhr_jax":
            key = (r["scenario"], r["n"])
            fastest_peer[key] = min(fastest_peer.get(key, float("inf")), r["wall_per_sim_s"])
    for r in rows:
        best = fastest_peer.get((r["scenario"], r["n"]))
        r["wall_vs_fastest_peer"] = round(r["wall_per_sim_s"] / best, 3) if best else None
    rows.sort(key=lambda r: (SCENARIO_ORDER.get(r["scenario"], 9), r["n"],
                             r["peer"] != "mujoco", r["peer"] != "newton", r["solver"]))
    for r in rows:
        print(json.dumps(r))
    print()
    print("| scenario | N | solver | dt [s] | wall s / sim s | x fastest peer | particle-steps/s "
          "| force z / mg | strain max / mean | vmax end [m/s] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scenario']} | {r['n']} | {r['solver']} | {r['dt']:.4g} | {r['wall_per_sim_s']:.3g} "
              f"| {_fmt(r['wall_vs_fastest_peer'], '.2f')} | {r['particle_steps_per_s']:.3g} "
              f"| {_fmt(r['force_z_over_mg'], '.4f')} | {r['edge_strain_max']:.3g} / {r['edge_strain_mean']:.3g} "
              f"| {r['vmax_end']:.3g}{'' if r['finite'] else ' (NaN)'} |")


if __name__ == "__main__":
    main()
