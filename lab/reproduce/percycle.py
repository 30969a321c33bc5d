"""Per-cycle errors of one table cell, and what its network's hidden layer does: the measured
reasons docs/reproduction.md gives where a given table misses the thesis.

    python -m lab.reproduce.percycle table-4.1 "nn-ff circ" [--cycles 6] [--set eta=0.05]
                                     [--conditions thesis|firmware] [--hidden] [--json]

Every cycle's E_p / E_v / E_c (the tables report the second; the thesis's "after
convergence" is a later one) at the printed parameters, or with ``--set`` overrides (one run
per ``--set``). ``--hidden``: for a network scheme, the hidden layer at the end of each cycle
(one run per cycle count, the runs are deterministic): the largest first-layer weight, the
hidden outputs' range and their spread across units (0 when all units are identical, as
w(0) = 0 keeps them), which shows a layer driven into saturation.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from lab.reproduce.cells import cell_options, sim_kwargs
from lab.reproduce.conditions import get as get_conditions
from lab.reproduce.tables import TABLES


def _cell(tid: str, label: str):
    if tid not in TABLES:
        raise SystemExit(f"percycle: table {tid!r} unknown (one of {', '.join(TABLES)})")
    for c in TABLES[tid].cells:
        if c.label == label:
            return c
    raise SystemExit(f"percycle: no cell {label!r} in {tid} "
                     f"(cells: {', '.join(c.label for c in TABLES[tid].cells)})")


def _value(text: str):
    try:
        return float(text) if any(ch in text for ch in ".e") else int(text)
    except ValueError:
        return text


def parse_set(items) -> list:
    """``["eta=0.05", "init=uniform,seed=1"]`` -> one override dict per item ({} if none)."""
    out = []
    for item in items or [""]:
        d = {}
        for part in filter(None, item.split(",")):
            if "=" not in part:
                raise SystemExit(f"percycle: --set {item!r}: expected key=value[,key=value]")
            k, v = part.split("=", 1)
            d[k.strip()] = _value(v.strip())
        out.append(d)
    return out


def run(cell, conditions, cycles: int, override: dict, hidden: bool = False) -> dict:
    """Per-cycle errors (and the hidden layer's state after each cycle with ``hidden``)."""
    from lab.simulate import simulate

    kw = sim_kwargs(cell, conditions)
    opts = cell_options(cell, conditions)
    opts.update(override)
    controller = kw.pop("controller")
    r = simulate(controller, cell.trajectory, cycles=cycles, options=opts, **kw)
    out = {"cell": cell.label, "controller": controller, "options": opts,
           "conditions": conditions.name, "cycles": [
               {k: c[k] for k in ("E_p", "E_v", "E_c")} for c in r["cycles"]]}
    if "safe_stop" in r:
        out["safe_stop"] = r["safe_stop"]
    if hidden:
        out["hidden"] = [_hidden_after(cell, conditions, k, opts) for k in range(1, cycles + 1)]
    return out


def _hidden_after(cell, conditions, n_cycles: int, opts: dict):
    """The network's hidden layer after ``n_cycles`` cycles (None: no network)."""
    import numpy as np

    from lab.simulate import simulate

    kw = sim_kwargs(cell, conditions)
    r = simulate(kw.pop("controller"), cell.trajectory, cycles=n_cycles, options=opts,
                 keep_log=True, **kw)
    net = getattr(r["_log"]["controller"], "net", None)
    if net is None:
        return None
    y = np.asarray(net.ws.y, float)
    return {"cycle": n_cycles, "W1_max_abs": float(np.abs(net.state.W1).max()),
            "b1_mean": float(np.mean(net.state.b1)), "y_min": float(y.min()),
            "y_max": float(y.max()), "y_spread": float(y.max() - y.min())}


def _fmt(x):
    return "inf" if not math.isfinite(x) else f"{x:.3g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lab.reproduce.percycle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("table")
    p.add_argument("cell", help="the cell's label, as in the table's output")
    p.add_argument("--cycles", type=int, default=6)
    p.add_argument("--set", action="append", metavar="K=V[,K=V]",
                   help="scheme options over the printed ones (repeat for more runs)")
    p.add_argument("--conditions", default="thesis", choices=("thesis", "firmware"))
    p.add_argument("--hidden", action="store_true", help="the hidden layer after each cycle")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not 1 <= a.cycles <= 50:
        print(f"percycle: --cycles {a.cycles}: allowed 1..50", file=sys.stderr)
        return 2
    cell = _cell(a.table, a.cell)
    cond = get_conditions(a.conditions)
    results = [run(cell, cond, a.cycles, o, a.hidden) for o in parse_set(a.set)]
    if a.json:
        print(json.dumps(results, indent=2))
        return 0
    for r in results:
        print(f"{a.table} {r['cell']} ({r['controller']}, {r['conditions']} condition) "
              f"{r['options']}" + (f"  [{r['safe_stop']}]" if "safe_stop" in r else ""))
        for k, c in enumerate(r["cycles"], 1):
            line = f"  cycle {k}: E_p {_fmt(c['E_p'])}  E_v {_fmt(c['E_v'])}  E_c {_fmt(c['E_c'])}"
            h = (r.get("hidden") or [None] * k)[k - 1] if r.get("hidden") else None
            if h:
                line += (f"  | hidden y {h['y_min']:.3g}..{h['y_max']:.3g} (spread "
                         f"{h['y_spread']:.2g}), max|W1| {h['W1_max_abs']:.3g}")
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
