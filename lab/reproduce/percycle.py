"""Per-cycle errors of one table cell, and what its network's hidden layer does: the measured
reasons docs/reproduction.md gives where a given table misses the thesis.

    python -m lab.reproduce.percycle table-4.1 "nn-ff circ" [--cycles 6] [--set eta=0.05]
                                     [--conditions thesis|firmware] [--circle-start DEG]
                                     [--hidden] [--json]

Every cycle's E_p / E_v / E_c (the tables report the second; the thesis's "after
convergence" is a later one) at the printed parameters, or with ``--set`` overrides (one run
per ``--set``). ``--hidden``: for a network scheme, the hidden layer at the end of each cycle
(one run per cycle count, the runs are deterministic): the largest first-layer weight, the
hidden outputs' range and their spread across units (0 when all units are identical, as
w(0) = 0 keeps them), which shows a layer driven into saturation. ``--trace T0,T1[,STEP]``: the first hidden unit
sample by sample in [T0, T1] s (every STEP s): its pre-activation s and output y, the training
signal's size |v| and the unit's back-propagated error g = sum_k v_k w_0k^2 (the weights after
that sample's update), on the generic controller path (bit-identical to the fused one,
tests/test_executive_fast.py) - where in a cycle the layer saturates. ``--circle-start DEG``:
the circle's cycles start DEG on instead of the world's own start (thesis 270, firmware 0).
``--period S``: control and learning at period S s instead of the tables' 5 ms (the printed
eta per update, so 5 ms / S as many updates per second); each E is then reported as its 5 ms
equivalent, the sum over the cycle's samples x S / 5 ms, to compare with the tables.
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


TABLE_PERIOD = 0.005      # s: the period every table's cells run and sum at


def _sim_args(cell, conditions, override: dict, period: float = TABLE_PERIOD) -> tuple:
    """(controller, options, simulate kwargs) of ``cell`` in ``conditions`` with ``override``,
    run at control period ``period``."""
    kw = sim_kwargs(cell, conditions)
    kw["T"] = period
    opts = cell_options(cell, conditions)
    opts.update(override)
    return kw.pop("controller"), opts, kw


def run(cell, conditions, cycles: int, override: dict, hidden: bool = False,
        period: float = TABLE_PERIOD) -> dict:
    """Per-cycle errors (and the hidden layer's state after each cycle with ``hidden``); at a
    ``period`` other than 5 ms each E is its 5 ms equivalent (sum x period / 5 ms)."""
    from lab.simulate import simulate

    controller, opts, kw = _sim_args(cell, conditions, override, period)
    r = simulate(controller, cell.trajectory, cycles=cycles, options=opts, **kw)
    scale = period / TABLE_PERIOD
    out = {"cell": cell.label, "controller": controller, "options": opts,
           "conditions": conditions.name, "period": period, "cycles": [
               {k: c[k] * scale for k in ("E_p", "E_v", "E_c")} for c in r["cycles"]]}
    if "safe_stop" in r:
        out["safe_stop"] = r["safe_stop"]
    if hidden:
        out["hidden"] = [_hidden_after(cell, conditions, k, opts, period)
                         for k in range(1, cycles + 1)]
    return out


def _hidden_after(cell, conditions, n_cycles: int, opts: dict, period: float = TABLE_PERIOD):
    """The network's hidden layer after ``n_cycles`` cycles (None: no network)."""
    import numpy as np

    from lab.simulate import simulate

    controller, _, kw = _sim_args(cell, conditions, {}, period)
    r = simulate(controller, cell.trajectory, cycles=n_cycles, options=opts, keep_log=True, **kw)
    net = getattr(r["_log"]["controller"], "net", None)
    if net is None:
        return None
    y = np.asarray(net.ws.y, float)
    return {"cycle": n_cycles, "W1_max_abs": float(np.abs(net.state.W1).max()),
            "b1_mean": float(np.mean(net.state.b1)), "y_min": float(y.min()),
            "y_max": float(y.max()), "y_spread": float(y.max() - y.min())}


def trace(cell, conditions, cycles: int, override: dict, t0: float, t1: float,
          step: float = 0.0, period: float = TABLE_PERIOD) -> list:
    """[{t, v_norm, g, s, y}] of the first hidden unit for the samples in [t0, t1] (every
    ``step`` s; 0: all); [] for a cell without a network."""
    import numpy as np

    from firmware_py.controllers import fast_rct, neural
    from lab.simulate import simulate

    rows, last = [], [-math.inf]
    orig_update, orig_attach = neural.NeuralScheme.update, fast_rct.attach

    def update(self, t, period, meas, ref, tau_out):
        orig_update(self, t, period, meas, ref, tau_out)
        if t0 - 1e-9 <= t <= t1 + 1e-9 and t - last[0] >= step - 1e-9:
            last[0] = t
            st = self.net.state
            w1 = st.W1[:, 0]
            rows.append({"t": float(t), "v_norm": float(np.linalg.norm(self._e)),
                         "g": float(np.dot(self._e[:st.W2.shape[1]], st.W2[0])),
                         "s": float(st.b1[0] + np.dot(self._x, w1)),
                         "y": float(self.net.ws.y[0])})

    controller, opts, kw = _sim_args(cell, conditions, override, period)
    neural.NeuralScheme.update = update
    fast_rct.attach = lambda c: None          # the generic path, which calls update above
    try:
        simulate(controller, cell.trajectory, cycles=cycles, options=opts, **kw)
    finally:
        neural.NeuralScheme.update, fast_rct.attach = orig_update, orig_attach
    return rows


def _parse_trace(text: str) -> tuple:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or vals[0] < 0 or vals[1] < vals[0] or (len(vals) == 3
                                                                       and vals[2] < 0):
        raise SystemExit(f"percycle: --trace {text!r}: expected T0,T1[,STEP] with "
                         "0 <= T0 <= T1, STEP >= 0 (seconds)")
    return tuple(vals) if len(vals) == 3 else (vals[0], vals[1], 0.0)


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
    p.add_argument("--circle-start", type=float, default=None, metavar="DEG",
                   help="where the circle's cycles start, degrees in [0, 360) (default: the "
                        "condition's, thesis 270, firmware 0)")
    p.add_argument("--period", type=float, default=TABLE_PERIOD, metavar="S",
                   help="control and learning period in s, (0, 0.005] (default 0.005, the "
                        "tables'); E reported as the 5 ms equivalent")
    p.add_argument("--hidden", action="store_true", help="the hidden layer after each cycle")
    p.add_argument("--trace", metavar="T0,T1[,STEP]", help="the first hidden unit sample by "
                   "sample in [T0, T1] s (every STEP s)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    if not 1 <= a.cycles <= 50:
        print(f"percycle: --cycles {a.cycles}: allowed 1..50", file=sys.stderr)
        return 2
    if not (0.0 < a.period <= TABLE_PERIOD
            and abs(TABLE_PERIOD / a.period - round(TABLE_PERIOD / a.period)) < 1e-6):
        print(f"percycle: --period {a.period}: allowed (0, 0.005] s, dividing 5 ms a whole "
              "number of times (the tables' samples)", file=sys.stderr)
        return 2
    cell = _cell(a.table, a.cell)
    cond = get_conditions(a.conditions)
    if a.circle_start is not None:
        from firmware_py import trajectories
        from firmware_py.errors import ConfigError

        try:                        # the Circle's own check of the angle
            trajectories.Circle(start_deg=a.circle_start)
        except ConfigError as exc:
            print(f"percycle: --circle-start: {exc}", file=sys.stderr)
            return 2
        cond = cond.replace(circle_start_deg=a.circle_start)
    if a.trace:
        return _print_trace(a, cell, cond, _parse_trace(a.trace))
    results = [run(cell, cond, a.cycles, o, a.hidden, a.period) for o in parse_set(a.set)]
    if a.json:
        print(json.dumps(results, indent=2))
        return 0
    for r in results:
        at = "" if a.period == TABLE_PERIOD else (f", T = {a.period * 1000:g} ms, E as 5 ms "
                                                  "sums")
        print(f"{a.table} {r['cell']} ({r['controller']}, {r['conditions']} condition{at}) "
              f"{r['options']}" + (f"  [{r['safe_stop']}]" if "safe_stop" in r else ""))
        for k, c in enumerate(r["cycles"], 1):
            line = f"  cycle {k}: E_p {_fmt(c['E_p'])}  E_v {_fmt(c['E_v'])}  E_c {_fmt(c['E_c'])}"
            h = (r.get("hidden") or [None] * k)[k - 1] if r.get("hidden") else None
            if h:
                line += (f"  | hidden y {h['y_min']:.3g}..{h['y_max']:.3g} (spread "
                         f"{h['y_spread']:.2g}), max|W1| {h['W1_max_abs']:.3g}")
            print(line)
    return 0


def _print_trace(a, cell, cond, window) -> int:
    out = []
    for o in parse_set(a.set):
        rows = trace(cell, cond, a.cycles, o, *window, period=a.period)
        out.append({"cell": cell.label, "options": o, "trace": rows})
        if not a.json:
            print(f"{a.table} {cell.label} ({cond.name} condition) {o}: first hidden unit")
            if not rows:
                print("  (no network samples in the window)")
            for r in rows:
                print(f"  t {r['t']:7.3f}  |v| {r['v_norm']:8.3g}  g {r['g']:+9.3g}  "
                      f"s {r['s']:+8.3f}  y {r['y']:.4g}")
    if a.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
