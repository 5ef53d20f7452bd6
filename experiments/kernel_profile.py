"""Where a compiled program's time goes: trace a few calls and sum the time of each XLA op.

Used by the benchmarks' ``--profile`` option (``bench_sim.py``, ``bench_models.py``): each
timed program gets a ``top_ops`` list, the ops that took most of its time, each with the JAX
source scope it came from (the ``op_name`` metadata of the compiled HLO: the jitted function,
``vmap`` / ``while`` levels and the ``jax.named_scope`` names, e.g.
``.../cloth_constraints/scatter-add``). On a GPU the op events are the device's "XLA Ops" line
(kernel time), on the CPU the host threads' op events; loops and calls are left out (their
events hold their bodies' ops, which are counted). Shares are of the counted op time, not of
the wall time (gaps between kernels, host work and loop trips are not ops).

    compiled = jax.jit(fn).lower(*args).compile()
    rows = top_ops(lambda: compiled(*args), compiled.as_text(), repeats=3)
"""

from __future__ import annotations

import collections
import glob
import os
import re
import tempfile

import jax
from jax.profiler import ProfileData

#: Control-flow ops whose events contain their bodies' events (counted once, through the bodies).
_CONTAINERS = re.compile(r"^(while|conditional|call|closed_call)(\.\d+)?$")
_WRAPPED = re.compile(r"^(?:\w+\()+([\w.\-]+)\)*$")
_METADATA = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name=\"([^\"]*)\"", re.M)


def op_scopes(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> JAX op_name (source scope) from a compiled module's text."""
    return {name: scope for name, scope in _METADATA.findall(hlo_text)}


def _op_events(data: ProfileData):
    """(op name, duration ns) of every XLA op event: device 'XLA Ops' lines, else host op events."""
    device = [p for p in data.planes if p.name.startswith("/device:")]
    found = False
    for plane in device:
        for line in plane.lines:
            if line.name == "XLA Ops":
                found = True
                for event in line.events:
                    yield event.name, event.duration_ns
    if found:
        return
    for plane in data.planes:
        for line in plane.lines:
            for event in line.events:
                stats = dict(event.stats)
                if "hlo_op" in stats:
                    yield str(stats["hlo_op"]), event.duration_ns


def _trace(call, repeats: int, log_dir: str | None):
    """(total ns, event count) per XLA op name over `repeats` traced calls (after one untraced)."""
    log_dir = log_dir or tempfile.mkdtemp(prefix="kernel_profile_")
    jax.block_until_ready(call())
    with jax.profiler.trace(log_dir):
        for _ in range(repeats):
            jax.block_until_ready(call())
    total = collections.Counter()
    count = collections.Counter()
    paths = glob.glob(os.path.join(log_dir, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        return total, count
    data = ProfileData.from_file(max(paths, key=os.path.getmtime))
    for name, ns in _op_events(data):
        if _CONTAINERS.match(name):
            continue
        total[name] += ns
        count[name] += 1
    return total, count


def _rows(total, count, scopes, repeats, top):
    grand = sum(total.values())
    if not grand:
        return []
    return [
        {"op": name, "scope": scopes.get(name, ""), "ms_per_call": round(ns / 1e6 / repeats, 4),
         "share": round(ns / grand, 4), "count_per_call": count[name] / repeats}
        for name, ns in total.most_common(top)
    ]


def top_ops(call, hlo_text: str = "", *, repeats: int = 3, top: int = 12, log_dir: str | None = None) -> list[dict]:
    """Trace `repeats` calls of `call()` (one run of a compiled program, e.g. ``lambda:
    compiled(*args)``; a step that donates its inputs updates them itself); the `top` ops by
    total time, with their scopes from the program's `hlo_text` (``compiled.as_text()``).

    Returns:
      Rows {op, scope, ms_per_call, share, count_per_call}, largest first; empty if the
      profiler recorded no op events.
    """
    total, count = _trace(call, repeats, log_dir)
    return _rows(total, count, op_scopes(hlo_text), repeats, top)


def scope_of(scope: str, groups) -> str:
    """The innermost of `groups` (named scopes) on an op's scope path, or ``other``."""
    for part in reversed(scope.split("/")):
        # A transformed scope reads "vmap(voxel_cloth)" or "vmap(jit(sort))": its innermost name.
        name = _WRAPPED.sub(r"\1", part)
        if name in groups:
            return name
    return "other"


def phase_of(scope: str) -> str:
    """``backward`` for an op of a transposed (reverse-mode) computation, else ``forward``."""
    return "backward" if "transpose(" in scope else "forward"


def kind_of(op: str) -> str:
    """An op's kind from its HLO instruction name: the name without its numeric suffix, a fusion's
    emitter kind (``loop_fusion``, ``input_reduce_fusion``, ``gemm_fusion``...) kept whole."""
    name = re.sub(r"(\.\d+)+$", "", op)
    if "fusion" in name:
        head = name.split("_")[0]
        return "gemm_fusion" if "gemm" in name or "dot" in name else f"{head}_fusion"
    return name


def profile(call, hlo_text: str, groups, *, repeats: int = 2, top: int = 12, per_scope: int = 4,
            log_dir: str | None = None) -> dict:
    """One trace, four views: the `top` ops (as `top_ops`); the op time summed per named scope
    of `groups` (each op to the innermost group on its scope path, ``other`` if none); per phase
    (``forward`` / ``backward``, ``phase_of``); per op kind (``kind_of``), as {"top_ops": rows,
    "scopes" | "phases" | "kinds": [{scope | phase | kind, ms_per_call, share, ops}, ...] largest
    first} (``ops``: kernel launches per call); and "scope_ops": each scope's `per_scope` largest ops
    (rows as `top_ops`), the scopes largest first."""
    total, count = _trace(call, repeats, log_dir)
    scopes = op_scopes(hlo_text)
    grand = sum(total.values()) or 1
    views = {"scope": lambda name: scope_of(scopes.get(name, ""), set(groups)),
             "phase": lambda name: phase_of(scopes.get(name, "")), "kind": kind_of}
    out = {"top_ops": _rows(total, count, scopes, repeats, top)}
    for key, key_of in views.items():
        by, launches = collections.Counter(), collections.Counter()
        for name, ns in total.items():
            by[key_of(name)] += ns
            launches[key_of(name)] += count[name]
        out[f"{key}s"] = [{key: g, "ms_per_call": round(ns / 1e6 / repeats, 4), "share": round(ns / grand, 4),
                           "ops": launches[g] / repeats} for g, ns in by.most_common()]
    out["scope_ops"] = {}
    for row in out["scopes"]:
        mine = collections.Counter({name: ns for name, ns in total.items()
                                    if views["scope"](name) == row["scope"]})
        rows = _rows(mine, count, scopes, repeats, per_scope)
        grand_share = sum(mine.values()) / grand
        for r in rows:  # shares of the whole program, as in top_ops
            r["share"] = round(r["share"] * grand_share, 4)
        out["scope_ops"][row["scope"]] = rows
    return out


def format_view(rows: list[dict], key: str) -> str:
    """One of `profile`'s summed views (key ``scope``, ``phase`` or ``kind``) as indented text."""
    return "\n".join(f"    {r['share']:6.1%} {r['ms_per_call']:9.3f} ms {r['ops']:>7g} ops  {r[key]}" for r in rows)


def format_rows(rows: list[dict]) -> str:
    """The rows as an indented text table for a log."""
    return "\n".join(f"    {r['share']:6.1%} {r['ms_per_call']:9.3f} ms x{r['count_per_call']:<7g} {r['op']:<28} {r['scope'][-90:]}"
                     for r in rows)
