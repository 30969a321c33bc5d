"""``nnctl reproduce`` IDs of Chapter 6: table-6.1, table-6.2, table-6.3, fig-6.7.

The circle of radius 0.30 m tilted 45 degrees (trajectories.Circle), 4 s cycle, T = 5 ms,
friction 5 sgn + 8 qdot, w(0) = 0, alpha = 0.9, n_H = 6. Model based: K_D = 20 I, K_P = 100 I
(6.6). Errors (6.25) over the second cycle; phi_min / phi_max: the NN output range during that
cycle (after one cycle of learning).

Every cell runs at the thesis's printed eta, no search (issue 17). Two conditions, which differ
only in the world (:data:`CONDITIONS`):

* ``thesis``: the 10 kg payload spread along link 3 (M3 -> 21.36 kg, SPEC section 1) and, for
  the non-model Table 6.3, Cartesian PD gains of the size of (6.6): K_P = 100, K_D = 20;
* ``firmware``: today's world, the 10 kg point mass at the tip and K_P = 1e4 N/m, K_D = 500 N s/m
  for Table 6.3.

Scheme readings shared by both conditions: Scheme 4's error back-propagated as K_P v for every
filter ((6.23): dv/dPhi_x = -K_P; the exact gradient of filters 2/3, K_P + K_D/T (+ 1/T^2),
diverges at the printed eta); Table 6.3's "Uncompensated" row is the non-model PD (6.26) with
Phi = 0 (scheme ``pd``), not Cartesian computed torque (``none``, Table 6.1's baseline).

"eta is optimized" stays a separate, labelled column: each cell is also run on the grid
eta_thesis x 10^(-1, -0.5, 0.5, 1, 1.5, 2); a run is stable if it finishes without a safe stop
and E_p of cycle 3 <= 2 x cycle 2 + 1e-9; the column shows the stable eta with the lowest cycle-2
E_p (the rule of the joint tables' search on a 7-point grid).

Per cell: ours, the thesis's value (given tables), their ratio ours / thesis; per table:
whether the ranks agree quantity by quantity (a pair the thesis orders must be ordered the same
way; values within x 1.25 of each other are the thesis's ties and impose nothing: the rule of
lab/reproduce/compare.py), ``ordering_matches`` (all of them) and ``max_ratio`` (the largest
max(r, 1/r) over the cells). ``Reproduction.compare`` holds the cells as
:class:`~lab.reproduce.compare.Compared` values and ``Reproduction.summary`` their summary, as
for the joint tables (``nnctl reproduce all``).
"""
from __future__ import annotations

import math
import re

from lab.reproduce import Reproduction
from lab.reproduce.compare import Compared, ordered, summary

W = "withheld"
GRID = (1.0, 0.1, 10 ** -0.5, 10 ** 0.5, 10.0, 10 ** 1.5, 100.0)   # x eta_thesis
CONDITIONS = ("thesis", "firmware")
PAYLOAD_MODEL = {"thesis": "rod", "firmware": "tip"}
GAINS_6_3 = {"thesis": (100.0, 20.0), "firmware": (1e4, 500.0)}
QUANTITIES = ("E_p", "E_v", "phi_min", "phi_max")


def _check_condition(conditions):
    from firmware_py.errors import ConfigError

    if conditions not in CONDITIONS:
        raise ConfigError("conditions", conditions, "thesis or firmware")
    return conditions


def true_params(conditions: str):
    """The true plant of a condition: friction 5 sgn + 8 qdot and 10 kg on link 3, spread along
    the link (thesis) or at its tip (firmware)."""
    from firmware_py.model import true_robot
    from firmware_py.model.params import RobotParams

    if PAYLOAD_MODEL[_check_condition(conditions)] == "tip":
        return true_robot(10.0, 5.0, 8.0)
    base = RobotParams()
    return RobotParams(name="puma560-true-rod", M3=base.M3 + 10.0, coulomb=(5.0,) * 3,
                       viscous=(8.0,) * 3)


def circle_start(conditions: str) -> float:
    """Where the circle's cycles start in a condition (the joint tables' world, .conditions)."""
    from lab.reproduce.conditions import get

    return get(_check_condition(conditions)).circle_start_deg


def _run(scheme, eta, conditions, **kw):
    from lab.force_simulation import simulate_cartesian

    r = simulate_cartesian(scheme, eta=eta, cycles=3, robot=true_params(conditions),
                           circle_start_deg=circle_start(conditions), **kw)
    cyc = r["cycles"]
    stable = ("safe_stop" not in r and len(cyc) == 3
              and all(math.isfinite(c["E_p"]) for c in cyc)
              and cyc[2]["E_p"] <= 2.0 * cyc[1]["E_p"] + 1e-9)
    c2 = cyc[1] if len(cyc) > 1 else {"E_p": math.inf, "E_v": math.inf, "E_c": math.inf,
                                      "phi_min": None, "phi_max": None}
    out = {"eta": eta, "stable": bool(stable)}
    out.update({k: c2[k] for k in ("E_p", "E_v", "E_c", "phi_min", "phi_max")})
    out["E_p_cycles"] = [c["E_p"] for c in cyc]
    if "safe_stop" in r:
        out["safe_stop"] = r["safe_stop"]
    return out


def _ratio(ours, thesis):
    if not isinstance(thesis, (int, float)) or isinstance(thesis, bool) or ours is None:
        return None
    if thesis == 0 or not math.isfinite(ours):
        return math.inf if ours != thesis else 1.0
    return float(ours / thesis)


def _cell(label, scheme, eta, thesis, conditions, progress, **kw):
    """One table cell at the printed eta (``eta`` None: no network), plus the search column."""
    row = {"case": label, "scheme": scheme, "conditions": conditions}
    r = _run(scheme, 0.0 if eta is None else eta, conditions, **kw)
    if progress:
        progress()
    row.update(r)
    row["eta"] = eta
    row["thesis"] = thesis
    row["ratio"] = {q: _ratio(row.get(q), thesis.get(q)) for q in QUANTITIES}
    if eta is None:
        row["search"] = None
        return row
    pts = [r]
    for f in GRID[1:]:
        pts.append(_run(scheme, eta * f, conditions, **kw))
        if progress:
            progress()
    stable = [p for p in pts if p["stable"]]
    best = min(stable, key=lambda p: p["E_p"]) if stable else None
    row["search"] = None if best is None else {
        "eta": best["eta"], "E_p": best["E_p"], "E_v": best["E_v"],
        "at_grid_edge": bool(best["eta"] in (eta * min(GRID), eta * max(GRID)))}
    return row


def ranks_agree(rows, q) -> bool | None:
    """Every pair the thesis orders by ``q`` (values more than ``compare.TIE`` apart, the rule
    of :mod:`lab.reproduce.compare`) is ordered the same way by ours (None if fewer than two
    thesis values)."""
    pairs = [(r["thesis"].get(q), r.get(q)) for r in rows]
    pairs = [(t, o) for t, o in pairs if isinstance(t, (int, float)) and o is not None]
    if len(pairs) < 2:
        return None
    for i, (ti, oi) in enumerate(pairs):
        for tj, oj in pairs[i + 1:]:
            if ordered(ti, tj) and not oi < oj or ordered(tj, ti) and not oi > oj:
                return False
    return True


def compare(rows) -> dict:
    ranks = {q: ranks_agree(rows, q) for q in QUANTITIES}
    given = {q: v for q, v in ranks.items() if v is not None}
    ratios = [max(r, 1.0 / r) if r > 0 else math.inf for row in rows
              for r in row["ratio"].values() if r is not None]
    return {"ranks_agree": ranks,
            "ordering_matches": (all(given.values()) if given else None),
            "max_ratio": max(ratios) if ratios else None}


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "inf"
    return str(v)


def _md(rows, cmp):
    head = ["case", "eta (printed)"]
    for q in QUANTITIES:
        head += [f"{q} ours", f"{q} thesis", "ratio"]
    head += ["stable", "search: eta", "search: E_p"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["case"], _fmt(r["eta"])]
        for q in QUANTITIES:
            cells += [_fmt(r.get(q)), _fmt(r["thesis"].get(q)), _fmt(r["ratio"][q])]
        s = r["search"] or {}
        cells += [_fmt(r["stable"]), _fmt(s.get("eta")), _fmt(s.get("E_p"))]
        lines.append("| " + " | ".join(cells) + " |")
    rk = ", ".join(f"{q} {_fmt(v)}" for q, v in cmp["ranks_agree"].items() if v is not None)
    lines += ["", f"Ranks agree: {rk or '- (thesis cells withheld)'}; ordering matches: "
              f"{_fmt(cmp['ordering_matches'])}; max ratio: {_fmt(cmp['max_ratio'])}."]
    return "\n".join(lines)


def _num(v):
    return None if v is None else float(v)


def compared(rows) -> list:
    """The rows as :class:`Compared` values (group = quantity, scheme = case) for
    ``nnctl reproduce --json`` and ``all``; the search column where it has the quantity."""
    items = []
    for r in rows:
        s = r.get("search") or {}
        for q in QUANTITIES:
            th = r["thesis"].get(q)
            if th is None:
                continue
            items.append(Compared(q, r["case"], q, th, _num(r.get(q)),
                                  search=_num(s.get(q)), search_value=s.get("eta")))
    return items


def _rep(rid, title, rows, notes, conditions, figures=()):
    cmp = compare(rows)
    rep = Reproduction(rid, title, rows, _md(rows, cmp), notes, list(figures))
    rep.compare = compared(rows)
    rep.summary = summary(rep.compare)
    rep.conditions = conditions
    rep.search_note = ("The search columns are run afresh: the stable eta with the lowest "
                       "cycle-2 E_p on the grid eta_thesis x 10^(-1, -0.5, 0, 0.5, 1, 1.5, 2).")
    return rep


def _world_note(conditions):
    return (f"Conditions '{conditions}': 10 kg payload "
            + ("spread along link 3 (M3 = 21.36 kg)" if PAYLOAD_MODEL[conditions] == "rod"
               else "as a point mass at the tip of link 3")
            + ", friction 5 sgn + 8 qdot, at the printed eta (no search).")


def _phi(text):
    """'-0.025 < Phi_x < 0.144' -> (-0.025, 0.144)."""
    a, b = re.findall(r"-?\d+\.?\d*", text)[:2]
    return float(a), float(b)


def table_6_1(search=False, progress=None, conditions="thesis"):
    _check_condition(conditions)
    cells = [("Scheme 1 (tau)", "s1", 0.01), ("Scheme 2 (F)", "s2", 0.05),
             ("Scheme 3 (U)", "s3", 0.01), ("Scheme 4 (X_d)", "s4", 0.00001),
             ("Uncompensated", "none", None)]
    th = {"eta": None, "E_p": W, "E_v": W, "phi_min": W, "phi_max": W}
    rows = [_cell(lbl, s, e, dict(th, eta=e), conditions, progress) for lbl, s, e in cells]
    nn = rows[:4]
    rng = {r["case"]: (r["phi_max"] - r["phi_min"]) for r in nn}
    by_range = sorted(rng, key=rng.get)
    by_ep = [r["case"] for r in sorted(nn, key=lambda r: r["E_p"])]
    s4_best = by_range[0] == "Scheme 4 (X_d)" and by_ep[0] == "Scheme 4 (X_d)"
    notes = [_world_note(conditions),
             "Cartesian computed torque (6.5)-(6.6), K_D = 20 I, K_P = 100 I; NN at tau, F, U, "
             "X_d (6.9)-(6.21); thesis eta 0.01 / 0.05 / 0.01 / 0.00001; the thesis's E_p, E_v "
             "and Phi cells are withheld.",
             "Ranks by NN output range (smallest first): " + ", ".join(by_range) + ".",
             "Ranks by E_p (lowest first): " + ", ".join(by_ep) + ".",
             ("Scheme 4 (compensation at X_d) has both the smallest NN output range and the "
              "lowest E_p of Schemes 1-4, as the thesis states." if s4_best else
              "The code does NOT find Scheme 4 best on both counts (see the ranks above)."),
             "phi ranges are in the units of each scheme's output: N m (1), N (2), m/s^2 (3), "
             "m (4); Phi_u ~ K_P Phi_x (Fig. 6.8): compare Scheme 3's range with 100 x "
             "Scheme 4's."]
    return _rep("table-6.1", "Circular trajectory tracking errors after convergence "
                "(eta as printed, alpha = 0.9, n_H = 6, w(0) = 0)", rows, notes, conditions)


def table_6_2(search=False, progress=None, conditions="thesis"):
    _check_condition(conditions)
    cells = [("Filter 1", 1, 0.00001, (0.0011, 0.0721, "-0.025 < Phi_x < 0.144")),
             ("Filter 2", 2, 0.0000015, (0.0016, 0.0186, "-0.019 < Phi_x < 0.14")),
             ("Filter 3", 3, 0.0000001, (0.1927, 0.9922, "-0.019 < Phi_x < 0.14"))]
    rows = []
    for lbl, f, eta, (ep, ev, ph) in cells:
        lo, hi = _phi(ph)
        th = {"eta": eta, "E_p": ep, "E_v": ev, "phi_min": lo, "phi_max": hi, "phi": ph}
        r = _cell(lbl, "s4", eta, th, conditions, progress, filter=f)
        r["filter"] = f
        rows.append(r)
    notes = [_world_note(conditions),
             "Scheme 4 (the thesis calls it 'Scheme 3' here, SPEC section 5) with the reference "
             "filters of docs/force.md: 1 = Phi_x in the position error, 2 = also its finite "
             "difference in the velocity error, 3 = also the second difference in the "
             "acceleration; error back-propagated K_P v for all three (6.23). Model based, "
             "K_D = 20 I, K_P = 100 I.",
             "docs/schemes.md 'Table 6.2 readings' has the measured effect of each reading."]
    return _rep("table-6.2", "Model-based approach with different filters of Scheme 4 "
                "(eta as printed, alpha = 0.9)", rows, notes, conditions)


# Table 6.2's readings: each a switch on top of the thesis condition (name, payload, options)
READINGS_6_2 = (
    ("thesis condition (payload along link 3, K_P v)", "rod", {}),
    ("payload at the tip (the firmware condition)", "tip", {}),
    ("exact gradient K_P (+ K_D/T) (+ 1/T^2)", "rod", {"grad": "exact"}),
    ("unit error v", "rod", {"grad": "unit"}),
    ("computed torque at the sample, not the hold midpoint", "rod", {"ct_eval": "sample"}),
    ("random initial weights +-0.5 (seed 1)", "rod", {"init": "uniform", "seed": 1}),
    ("two input taps X_d(t), X_d(t-1)", "rod", {"taps": 2}),
)


def table_6_2_readings(search=False, progress=None, conditions="thesis"):
    """Each reading of READINGS_6_2 at the printed eta: the three filters, ordering, max ratio."""
    _check_condition(conditions)
    cells = [(1, 0.00001, (0.0011, 0.0721, -0.025, 0.144)),
             (2, 0.0000015, (0.0016, 0.0186, -0.019, 0.14)),
             (3, 0.0000001, (0.1927, 0.9922, -0.019, 0.14))]
    out = []
    for name, payload, opts in READINGS_6_2:
        cond = "thesis" if payload == "rod" else "firmware"
        rows = []
        for f, eta, (ep, ev, lo, hi) in cells:
            r = _run("s4", eta, cond, filter=f, **opts)
            if progress:
                progress()
            r["thesis"] = {"E_p": ep, "E_v": ev, "phi_min": lo, "phi_max": hi}
            r["ratio"] = {q: _ratio(r.get(q), r["thesis"][q]) for q in QUANTITIES}
            rows.append(r)
        c = compare(rows)
        row = {"case": name, "payload": payload, "options": opts,
               "ordering_matches": c["ordering_matches"], "max_ratio": c["max_ratio"],
               "ranks_agree": c["ranks_agree"]}
        for i, r in enumerate(rows, 1):
            row[f"F{i}"] = {k: r.get(k) for k in ("E_p", "E_v", "phi_min", "phi_max", "stable")}
        out.append(row)
    head = ["reading"] + [f"F{i} {q}" for i in (1, 2, 3) for q in ("E_p", "E_v")] + [
        "phi_max F1/F2/F3", "ranks E_p / E_v", "max ratio"]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
          "| thesis (Table 6.2) | 0.0011 | 0.0721 | 0.0016 | 0.0186 | 0.1927 | 0.9922 | "
          "0.144 / 0.14 / 0.14 | - | 1 |"]
    for row in out:
        cells_ = [row["case"]]
        for i in (1, 2, 3):
            cells_ += [_fmt(row[f"F{i}"]["E_p"]), _fmt(row[f"F{i}"]["E_v"])]
        cells_.append(" / ".join(_fmt(row[f"F{i}"]["phi_max"]) for i in (1, 2, 3)))
        rk = row["ranks_agree"]
        cells_ += [f"{_fmt(rk['E_p'])} / {_fmt(rk['E_v'])}", _fmt(row["max_ratio"])]
        md.append("| " + " | ".join(cells_) + " |")
    sens = []
    for f in (0.1, 0.3, 1.0, 3.0):
        r = _run("s4", 1e-5 * f, "thesis", filter=1)
        if progress:
            progress()
        sens.append(f"eta {1e-5 * f:.1e}: E_p {r['E_p']:.3g}, E_v {r['E_v']:.3g}")
    notes = ["Scheme 4, filters 1-3, at the printed eta (1e-5, 1.5e-6, 1e-7), second cycle; each "
             "row switches one reading on top of the thesis condition; 'inf' is a diverged run "
             "(safe stop).",
             "Filter 1 against its eta (thesis condition; an explanation, not a search): "
             + "; ".join(sens) + ". E_p goes as eta^-2: the filter-1 loop is an integrator on "
             "the network's output biases (w(0) = 0 keeps the hidden layer at 0.5)."]
    rep = Reproduction("table-6.2-readings", "Table 6.2 under each reading (printed eta)", out,
                       "\n".join(md), notes, [])
    rep.conditions = conditions
    return rep


def table_6_3(search=False, progress=None, conditions="thesis"):
    _check_condition(conditions)
    g = GAINS_6_3[conditions]
    cells = [("Filter 1", "rct", 1, 0.0000008), ("Filter 2", "rct", 2, 0.0003),
             ("FEL", "fel", 1, 0.0008), ("Uncompensated", "pd", 1, None)]
    rows = []
    for lbl, s, f, eta in cells:
        th = {"eta": eta, "E_p": W, "E_v": W, "phi_min": W, "phi_max": W}
        rows.append(_cell(lbl, s, eta, th, conditions, progress, filter=f, gains=g))
    nn = [r for r in rows if r["eta"] is not None]

    def finite(v):
        return v if v is not None and math.isfinite(v) else math.inf

    best = min(nn, key=lambda r: finite(r["E_p"]))
    small = min(nn, key=lambda r: finite(r["phi_max"] - r["phi_min"]) if r["phi_max"] is not None
                else math.inf)
    notes = [_world_note(conditions),
             f"Non-model Cartesian control (6.26)-(6.29): F = K_D eps' + K_P eps, tau = J^T F, "
             f"K_P = {g[0]:g} N/m, K_D = {g[1]:g} N s/m ({'the size of (6.6)' if conditions == 'thesis' else 'the firmware condition'}; "
             "the thesis prints no gains); FEL adds Phi_f at F; RCT (filters 1, 2) adds Phi_x "
             "to the reference, inputs X_d(t), X_d(t-1); training signal v' = K_D eps' + K_P eps. "
             "'Uncompensated' is the same PD with Phi = 0 (6.26). Thesis cells withheld.",
             "Thesis: filter 2 gives the best tracking and the smallest compensating signal. "
             f"Here the lowest E_p is {best['case']}'s and the smallest NN output range "
             f"{small['case']}'s (phi in m for the filters, N for FEL)."]
    return _rep("table-6.3", "Non-model approach, circular tracking errors during the second "
                "iteration (eta as printed, alpha = 0.9)", rows, notes, conditions)


def fig_6_7(search=False, progress=None, conditions="thesis"):
    from lab.force_simulation import simulate_cartesian

    _check_condition(conditions)
    cells = [("Scheme 1 (tau, N m)", "s1", 0.01), ("Scheme 2 (F, N)", "s2", 0.05),
             ("Scheme 3 (U, m/s^2)", "s3", 0.01), ("Scheme 4 (X_d, m)", "s4", 0.00001)]
    rows, logs = [], []
    for lbl, s, eta in cells:
        r = simulate_cartesian(s, eta=eta, cycles=2, keep_log=True,
                               robot=true_params(conditions))
        c = r["cycles"][1]
        rows.append({"case": lbl, "scheme": s, "eta": eta, "E_p": c["E_p"], "E_v": c["E_v"],
                     "E_c": c["E_c"], "phi_min": c["phi_min"], "phi_max": c["phi_max"],
                     "conditions": conditions})
        logs.append((lbl, r["_log"]))
        if progress:
            progress()

    def draw(path, logs=logs):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from lab.plots import _atomic_savefig

        fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
        for j in range(3):
            ax = axes[j, 0]
            for lbl, lg in logs:
                ax.plot(lg["t"], lg["phi"][:, j], lw=0.9, label=lbl)
            ax.set_ylabel(f"Phi, axis {'xyz'[j]}")
            ax.grid(True, alpha=0.3)
            ax = axes[j, 1]
            lbl, lg = logs[3]
            ax.plot(lg["t"], lg["phi"][:, j], lw=0.9, color="C3", label=lbl)
            ax.set_ylabel(f"Phi_x {'xyz'[j]} (m)")
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        axes[0, 1].legend(fontsize=7)
        axes[0, 0].set_title("(a)(b)(c) Schemes 1-4")
        axes[0, 1].set_title("(d)(e)(f) Scheme 4 only")
        for ax in axes[2]:
            ax.set_xlabel("t (s)")
        fig.tight_layout()
        _atomic_savefig(fig, path)
        plt.close(fig)

    cols = ("case", "eta", "E_p", "E_v", "phi_min", "phi_max")
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in rows]
    notes = [_world_note(conditions),
             "NN outputs over two cycles of the circle at the thesis's eta (no search), "
             "K_D = 20 I, K_P = 100 I; ranges are of the second cycle."]
    rep = Reproduction("fig-6.7", "NN outputs per compensation location (Schemes 1-4)", rows,
                       "\n".join(md), notes, [("fig-6.7", draw)])
    rep.conditions = conditions
    return rep


GIVEN = ("table-6.2",)      # the Cartesian table whose cells the thesis prints
IDS = {"table-6.1": table_6_1, "table-6.2": table_6_2, "table-6.3": table_6_3,
       "fig-6.7": fig_6_7, "table-6.2-readings": table_6_2_readings}
