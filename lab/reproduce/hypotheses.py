"""Issue 17's hypotheses, one switch at a time, judged on the given tables (docs/schemes.md).

Each switch changes one detail of the thesis condition (:data:`.conditions.THESIS`) to its
alternative; every given table then runs at the printed eta and gains (no search) and is
summarised by :func:`.compare.summary` (``ordering_matches``, ``max_ratio``). The tables whose
cells are withheld give only how many of their cells run stable (finite second cycle) at the
printed eta: their values are never compared.

    python -m lab.reproduce.hypotheses [--only a,c] [--given] [--json] [--detail thesis]

A cell whose run does not depend on the switch (same controller, options, plant and
trajectory) is run once and shared between switches.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from concurrent.futures import ProcessPoolExecutor

from lab.reproduce.cells import cell_options, run_cell, sim_kwargs
from lab.reproduce.compare import summary
from lab.reproduce.conditions import FIRMWARE, THESIS
from lab.reproduce.joint import compared
from lab.reproduce.tables import GIVEN, TABLES

CH4 = ("nn-ff", "nn-fb", "ct", "ishiguro", "craig", "fe-a", "fe-b", "fe-c", "inv-a", "inv-b",
       "inv-c")
JACOBIAN = ("inv-a", "inv-b", "inv-c", "pre1", "pre2")
CH4_NN = ("nn-ff", "nn-fb", "ishiguro", "fe-a", "fe-b", "fe-c", "inv-a", "inv-b", "inv-c")
CH5_NN = ("fel1", "fel2", "rct1", "rct2", "pre1", "pre2")
_FWD = {"bp_order": "forward_first"}

# (key, what the alternative is, the thesis condition with it)
SWITCHES = [
    ("thesis", "the thesis condition itself", THESIS),
    ("a", "payload: 10 kg point mass at the tip (thesis condition: uniform rod, M3 = 21.36)",
     THESIS.replace(payload_model="tip")),
    ("b", "Jacobian schemes: J_p^T E (thesis condition: the product J_p E)",
     THESIS.replace(scheme={c: {"signal": "jacobian"} for c in JACOBIAN})),
    ("c", "FEL II: K_P phi + K_D FD(phi), gradient through K_P + K_D/T (fel2-fd; thesis "
     "condition: two output groups on v_PD)", THESIS.replace(rename={"fel2": "fel2-fd"})),
    ("d", "Craig: gamma as the continuous gain (thesis condition: per-sample increment, "
     "gamma / T)", THESIS.replace(scheme={"craig": {"gamma_units": "per_second"}})),
    ("e1", "composite start pose: elbow nearly stretched (thesis condition: bent)",
     THESIS.replace(composite_pose="stretched")),
    ("e2", "composite oscillation: smooth (1 - cos) (thesis condition: sine, qd jumps)",
     THESIS.replace(composite_osc="smooth")),
    ("e3", "Ch. 5 composite: the C segment dropped (thesis condition: the Ch. 4 path "
     "time-scaled to 12 s)", THESIS.replace(composite_ch5="drop")),
    ("e4", "rectangle steps +-0.1 rad (thesis condition: +-0.3)",
     THESIS.replace(rect_amplitude=0.1)),
    ("e5", "circle cycles start at the top, 0 deg, where joints 2 and 3 reverse (published; "
     "thesis condition: 270 deg on, between the reversals)", THESIS.replace(circle_start_deg=0.0)),
    ("e6", "circle cycles start 90 deg on, the other point between the reversals (thesis "
     "condition: 270 deg)", THESIS.replace(circle_start_deg=90.0)),
    ("g", "timing: computed torque evaluated at the sampled state (ct_eval=sample; thesis "
     "condition: hold-interval midpoint)",
     THESIS.replace(scheme={c: {"ct_eval": "sample"} for c in CH4})),
    ("i", "Ishiguro's NN inputs: q_d history (thesis condition: [q, qd, qdd], qdd by finite "
     "difference)", THESIS.replace(scheme={"ishiguro": {"inputs": "qd_hist"}})),
    ("h", "Ch. 5 networks start from uniform +-0.5 weights, seed 0 (thesis condition: w(0) = 0)",
     THESIS.replace(scheme={c: {"init": "uniform", "seed": 0}
                            for c in CH5_NN})),
    ("j", "Ishiguro on the rectangle: BR = 50 (thesis condition: no bound where BR is blank)",
     THESIS.replace(scheme={"ishiguro@rectangular": {"bound": 50.0}})),
    ("k", "Ch. 4 networks: back-propagation at the current sample, (4.23)-(4.28) with every "
     "quantity at t (bp_order=forward_first: Phi(t) from the weights so far, then v(t) updates "
     "them at y_j(t), x_i(t); thesis condition: v(t) updates them at the previous cycle's "
     "activations, then the forward pass)", THESIS.replace(scheme={c: _FWD for c in CH4_NN})),
    ("l", "Ch. 5 networks: back-propagation at the current sample (as (k); thesis condition: "
     "update at the previous cycle's activations, then the forward pass)",
     THESIS.replace(scheme={c: _FWD for c in CH5_NN})),
    ("m", "Ch. 4 networks: the gradient at the current sample without the extra sample of (k) "
     "(bp_order=current_then_forward: forward pass at x(t), v(t) updates the weights at its "
     "y_j(t), x_i(t), a second forward pass gives Phi(t); thesis condition: the update at the "
     "previous cycle's activations)",
     THESIS.replace(scheme={c: {"bp_order": "current_then_forward"} for c in CH4_NN})),
    ("firmware", "the firmware condition (tip payload, published trajectories)", FIRMWARE),
]
WITHHELD = tuple(t for t in TABLES if t not in GIVEN)


def _key(cell, cond) -> str:
    kw = sim_kwargs(cell, cond)
    tr = kw["trajectory_obj"]
    detail = {k: getattr(tr, k) for k in ("pose", "osc_shape", "ch5", "variant", "start_deg")
              if hasattr(tr, k)}
    if cell.trajectory == "rectangular":
        detail["amp"] = tuple(tr.amplitude)
    g = kw["gains"]
    return repr((kw["controller"], cell.trajectory, None if g is None else
                 (tuple(g.kp), tuple(g.kd)), sorted(cell_options(cell, cond).items()),
                 kw["payload_model"], sorted(detail.items())))


def _run(job):
    cell, cond = job
    return run_cell(cell, conditions=cond)


def evaluate(switches, tables=GIVEN + WITHHELD, workers: int = 2, progress=None) -> dict:
    """{switch key: {table id: summary}} (withheld tables: stable cell counts)."""
    jobs, keys = {}, {}
    for key, _, cond in switches:
        for tid in tables:
            for i, cell in enumerate(TABLES[tid].cells):
                k = _key(cell, cond)
                keys[(key, tid, i)] = k
                jobs.setdefault(k, (cell, cond))
    order = list(jobs)
    with ProcessPoolExecutor(max_workers=workers) as ex:
        rows = {}
        for k, r in zip(order, ex.map(_run, [jobs[k] for k in order])):
            rows[k] = r
            if progress:
                progress(len(rows), len(order))
    out = {}
    for key, _, cond in switches:
        res = {}
        for tid in tables:
            cells = TABLES[tid].cells
            rr = [rows[keys[(key, tid, i)]] for i in range(len(cells))]
            if tid in GIVEN:
                comp = compared(rr, cells)
                res[tid] = summary(comp)
                res[tid]["values"] = [c.to_json() for c in comp]
            else:
                res[tid] = {"stable_at_printed_eta": sum(1 for r in rr if math.isfinite(r["E_p"])
                                                         and "safe_stop" not in r),
                            "cells": len(rr)}
        out[key] = res
    out["_runs"] = len(order)
    return out


def markdown(result, switches) -> str:
    head = "| switch | alternative | " + " | ".join(GIVEN) + " | withheld: stable at printed eta |"
    lines = [head, "|---|---|" + "---|" * len(GIVEN) + "---|"]
    for key, what, _ in switches:
        r = result[key]
        cells = []
        for tid in GIVEN:
            s = r[tid]
            mr = s["max_ratio"]
            mr = mr if isinstance(mr, str) else f"{mr:.3g}"
            cells.append(f"{'yes' if s['ordering_matches'] else 'NO'}, {mr}, "
                         f"{s['within_10x']}/{s['cells']}")
        st = sum(r[t]["stable_at_printed_eta"] for t in WITHHELD if t in r)
        n = sum(r[t]["cells"] for t in WITHHELD if t in r)
        lines.append(f"| {key} | {what} | " + " | ".join(cells) + (f" | {st}/{n} |" if n
                                                                    else " | - |"))
    return "\n".join(lines)


def detail(result, key) -> str:
    """Every compared value of one switch, one table after another (fold = max(r, 1/r))."""
    lines = []
    for tid in GIVEN:
        lines += ["", f"{tid} ({key}):", "| group | scheme | thesis | ours | ratio | ranks |",
                  "|---|---|---|---|---|---|"]
        for v in result[key][tid]["values"]:
            r = v["ratio"]
            lines.append(f"| {v['group']} | {v['scheme']} | {v['thesis']:.4g} | "
                         f"{_g(v['ours'])} | {_g(r)} | {v['rank_ok']} |")
    return "\n".join(lines)


def _g(v) -> str:
    return v if isinstance(v, str) or v is None else f"{v:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="comma-separated switch keys (thesis is always "
                    "run)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--detail", default=None, help="also print every compared value of this "
                    "switch (e.g. thesis)")
    ap.add_argument("--given", action="store_true", help="only the given tables (skip the "
                    "withheld tables' stable-cell counts)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    args = ap.parse_args(argv)
    sw = SWITCHES
    if args.only:
        want = {"thesis", *args.only.split(",")}
        sw = [s for s in SWITCHES if s[0] in want]

    def prog(done, total):
        if sys.stderr.isatty():
            sys.stderr.write(f"\r{done}/{total} runs")
            sys.stderr.flush()

    res = evaluate(sw, tables=GIVEN if args.given else GIVEN + WITHHELD,
                   workers=max(1, args.workers), progress=prog)
    if args.json:
        json.dump(res, sys.stdout, indent=1, default=str)
        sys.stdout.write("\n")
    else:
        print("cells: ordering matches, max fold ours/thesis, values within 10x / values")
        print(markdown(res, sw))
        print(f"({res['_runs']} distinct runs)")
        if args.detail:
            print(detail(res, args.detail))
    return 0


if __name__ == "__main__":
    sys.exit(main())
