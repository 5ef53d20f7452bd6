"""What a compiled program writes to memory, kernel by kernel, read from XLA's optimised HLO text.

A GPU program's time goes to its kernels, and most of this project's are bound by the bytes they
move. This script reads the HLO text of a compiled program (``bench_train.py --dump-hlo DIR``
writes the generation program's; any ``jax.jit(f).lower(...).compile().as_text()`` will do),
finds every kernel of its unfused computations (fusions, custom calls such as Pallas kernels,
copies, bare scatters and sorts), and counts how often each runs from the static trip counts XLA
annotates its loops with (``known_trip_count``; both branches of a conditional count once). Per
kernel it prints the bytes of its outputs per execution and per program call, its fusion kind
and its named scope (the innermost of ``--scopes`` in its ``op_name``), and how many kernels a
call launches per scope, so a profile's expensive op can be opened at its HLO without a GPU
(``--show NAME`` prints a fused computation). Output bytes are a floor of the traffic, not a time.

Run, e.g.:
  python experiments/hlo_fusions.py gpu_out/hlo/dressing_256_generate.hlo.txt.gz --top 25
  python experiments/hlo_fusions.py prog.hlo.txt.gz --show input_scatter_fusion.52

One JSON line per kernel (the ``--top`` largest by bytes per call) and per scope on stdout, a
table on stderr. The script asserts nothing; it measures.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys

#: Bytes per element of XLA's element types.
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}
#: Named scopes of the generation step (as ``bench_train.GEN_SCOPES``), innermost wins.
DEFAULT_SCOPES = ("predict", "cloth_constraints", "self_collision", "neighbor_list", "grasp", "tethers", "contacts",
                  "render_cloth", "compact_cloth_pixels", "voxel_cloth", "crop", "labels", "render_object",
                  "object_cloud", "cast_geoms", "reset_dressing", "reset_bathing", "reset_dish_washing",
                  "reset_primitive_shapes")
_HEADER = re.compile(r"^(ENTRY\s+)?%([\w.\-]+)\s+\(")
_INSTR = re.compile(r"^\s+(?:ROOT\s+)?%([\w.\-]+)\s+=\s+(.+?)\s+([\w\-]+)\(")
_ARRAY = re.compile(r"\b(pred|[subfc]\d+|bf16)\[([\d,]*)\]")
_KERNELS = ("fusion", "custom-call", "copy", "scatter", "sort", "gather", "dynamic-update-slice", "reduce",
            "convolution", "dot")


def shape_bytes(shape: str) -> int:
    """Bytes of an HLO shape string (arrays, or tuples of them)."""
    total = 0
    for dtype, dims in _ARRAY.findall(shape):
        n = 1
        for d in dims.split(","):
            if d:
                n *= int(d)
        total += n * _BYTES.get(dtype, 4)
    return total


def parse(text: str):
    """Computations of an HLO module: name -> dict(lines, entry, fused), and the loop edges."""
    comps, current = {}, None
    for line in text.splitlines():
        m = _HEADER.match(line)
        if m:
            current = m.group(2)
            comps[current] = {"lines": [], "entry": bool(m.group(1))}
            continue
        if current is not None:
            if line.startswith("}"):
                current = None
            else:
                comps[current]["lines"].append(line)
    called_by_fusion = set()
    edges = collections.defaultdict(list)  # parent -> [(child, times)]
    for name, comp in comps.items():
        for line in comp["lines"]:
            for callee in re.findall(r"calls=%([\w.\-]+)", line):
                called_by_fusion.add(callee)
            for callee in re.findall(r"to_apply=%([\w.\-]+)", line):
                called_by_fusion.add(callee)
            if " while(" in line:
                body = re.search(r"body=%([\w.\-]+)", line).group(1)
                cond = re.search(r"condition=%([\w.\-]+)", line).group(1)
                trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                times = int(trip.group(1)) if trip else 1
                edges[name] += [(body, times), (cond, times)]
            if " conditional(" in line:
                branches = re.search(r"branch_computations=\{([^}]*)\}", line)
                names = re.findall(r"%([\w.\-]+)", branches.group(1)) if branches else []
                for key in ("true_computation", "false_computation"):
                    found = re.search(key + r"=%([\w.\-]+)", line)
                    if found:
                        names.append(found.group(1))
                edges[name] += [(b, 1) for b in names]
            if " call(" in line:
                for callee in re.findall(r"to_apply=%([\w.\-]+)", line):
                    edges[name].append((callee, 1))
                    called_by_fusion.discard(callee)
    for name, comp in comps.items():
        comp["fused"] = name in called_by_fusion and not comp["entry"]
    return comps, edges


def executions(comps, edges) -> dict[str, int]:
    """How many times each computation runs per call of the entry (static trip counts)."""
    runs = collections.Counter()
    entry = next(name for name, comp in comps.items() if comp["entry"])
    stack = [(entry, 1)]
    while stack:
        name, times = stack.pop()
        runs[name] += times
        for child, n in edges.get(name, ()):
            stack.append((child, times * n))
    return runs


def scope_of(op_name: str, scopes) -> str:
    """The innermost of `scopes` on an ``op_name`` path (``vmap(labels)`` counts as ``labels``)."""
    for part in reversed(op_name.split("/")):
        for token in reversed(re.findall(r"\w+", part)):
            if token in scopes:
                return token
    return "other"


def kernels(text: str, scopes=DEFAULT_SCOPES):
    """One dict per kernel of the unfused computations, with its executions per call."""
    comps, edges = parse(text)
    runs = executions(comps, edges)
    rows = []
    for name, comp in comps.items():
        if comp["fused"] or runs.get(name, 0) == 0:
            continue
        for line in comp["lines"]:
            m = _INSTR.match(line)
            if not m or m.group(3) not in _KERNELS:
                continue
            op = re.search(r'op_name="([^"]*)"', line)
            kind = re.search(r"kind=(k\w+)", line)
            target = re.search(r'custom_call_target="([^"]*)"', line)
            out = shape_bytes(m.group(2))
            rows.append({
                "kernel": m.group(1), "op": m.group(3),
                "kind": kind.group(1) if kind else (target.group(1) if target else m.group(3)),
                "computation": name, "runs_per_call": runs[name], "out_bytes": out,
                "out_bytes_per_call": out * runs[name], "scope": scope_of(op.group(1) if op else "", scopes),
                "op_name": op.group(1) if op else "", "shape": m.group(2)[:160],
            })
    return rows


def show(text: str, name: str) -> str:
    """The instruction `name` and the body of the computation it calls, if any."""
    comps, _ = parse(text)
    out = []
    for comp in comps.values():
        for line in comp["lines"]:
            if re.match(rf"^\s+(?:ROOT\s+)?%{re.escape(name)}\s+=", line):
                out.append(line.strip())
                called = re.search(r"calls=%([\w.\-]+)", line)
                if called and called.group(1) in comps:
                    out += ["  " + re.sub(r", metadata=\{[^}]*\}", "", body).strip()
                            for body in comps[called.group(1)]["lines"]]
    return "\n".join(out) if out else f"no instruction named {name}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("hlo", help="HLO text file (.gz or plain)")
    parser.add_argument("--top", type=int, default=20, help="kernels listed, largest bytes per call first")
    parser.add_argument("--show", default=None, metavar="NAME", help="print one instruction and its fused body")
    parser.add_argument("--scopes", default=",".join(DEFAULT_SCOPES),
                        help="comma-separated named scopes to sum over, innermost wins (default: the generation "
                             "step's; a model's: encode,process,decode,radius_graph,...)")
    args = parser.parse_args(argv)
    opener = gzip.open if args.hlo.endswith(".gz") else open
    with opener(args.hlo, "rt") as f:
        text = f.read()
    if args.show:
        print(show(text, args.show))
        return
    rows = kernels(text, tuple(s for s in args.scopes.split(",") if s))
    rows.sort(key=lambda r: -r["out_bytes_per_call"])
    for r in rows[: args.top]:
        print(json.dumps({"row": "kernel", **r}))
    by_scope = collections.defaultdict(lambda: [0, 0])
    for r in rows:
        by_scope[r["scope"]][0] += r["runs_per_call"]
        by_scope[r["scope"]][1] += r["out_bytes_per_call"]
    for scope, (launches, nbytes) in sorted(by_scope.items(), key=lambda kv: -kv[1][1]):
        print(json.dumps({"row": "scope", "scope": scope, "kernels_per_call": launches, "out_bytes_per_call": nbytes}))
    log = lambda *a: print(*a, file=sys.stderr)  # noqa: E731
    log(f"{'kernel':>36} {'kind':>12} {'runs':>6} {'MB / run':>10} {'MB / call':>10}  scope")
    for r in rows[: args.top]:
        log(f"{r['kernel'][:36]:>36} {r['kind'][:12]:>12} {r['runs_per_call']:>6} {r['out_bytes'] / 1e6:>10.1f} "
            f"{r['out_bytes_per_call'] / 1e6:>10.1f}  {r['scope']}")
    log(f"\n{'scope':>22} {'kernels / call':>14} {'MB written / call':>18}")
    for scope, (launches, nbytes) in sorted(by_scope.items(), key=lambda kv: -kv[1][1]):
        log(f"{scope:>22} {launches:>14} {nbytes / 1e6:>18.1f}")


if __name__ == "__main__":
    main()
