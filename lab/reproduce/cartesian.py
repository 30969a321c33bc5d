"""``nnctl reproduce`` IDs of Chapter 6: table-6.1, table-6.2, table-6.3, fig-6.7.

The circle of radius 0.30 m tilted 45 degrees (trajectories.Circle), 4 s cycle, T = 5 ms,
10 kg payload, friction 5 sgn + 8 qdot, w(0) = 0, alpha = 0.9, n_H = 6. Model based:
K_D = 20 I, K_P = 100 I (6.6). Non-model (Table 6.3; gains not printed, ours): K_P = 10000 N/m,
K_D = 500 N s/m. Errors (6.25) over the second cycle; phi_min / phi_max: the NN output range
during that cycle (after one cycle of learning).

"eta is optimized": each cell runs the thesis's eta and the grid eta_thesis x 10^(-1, -0.5, 0.5,
1, 1.5, 2); a run is stable if it finishes without a safe stop and E_p of cycle 3 <= 2 x cycle 2
+ 1e-9; the chosen eta is the stable one with the lowest cycle-2 E_p (the rule of
lab/reproduce/search.py on a 7-point grid). Rows carry both.
"""
from __future__ import annotations

import math

from lab.reproduce import Reproduction

W = "withheld"
GRID = (1.0, 0.1, 10 ** -0.5, 10 ** 0.5, 10.0, 10 ** 1.5, 100.0)   # x eta_thesis


def _run(scheme, eta, **kw):
    from lab.force_simulation import simulate_cartesian

    r = simulate_cartesian(scheme, eta=eta, cycles=3, **kw)
    cyc = r["cycles"]
    stable = ("safe_stop" not in r and len(cyc) == 3
              and all(math.isfinite(c["E_p"]) for c in cyc)
              and cyc[2]["E_p"] <= 2.0 * cyc[1]["E_p"] + 1e-9)
    c2 = cyc[1] if len(cyc) > 1 else {"E_p": math.inf, "E_v": math.inf, "E_c": math.inf,
                                      "phi_min": None, "phi_max": None}
    return {"eta": eta, "stable": bool(stable), **{k: c2[k] for k in ("E_p", "E_v", "E_c",
                                                                      "phi_min", "phi_max")}}


def _cell(label, scheme, eta, progress, **kw):
    if scheme == "none":
        r = _run("none", 0.0, **kw)
        r.update(eta=None, eta_thesis=None, E_p_thesis_eta=r["E_p"])
        if progress:
            progress()
        return {"case": label, "scheme": scheme, **r}
    pts = []
    for f in GRID:
        pts.append(_run(scheme, eta * f, **kw))
        if progress:
            progress()
    thesis = pts[0]
    stable = [p for p in pts if p["stable"]]
    best = min(stable, key=lambda p: p["E_p"]) if stable else thesis
    row = {"case": label, "scheme": scheme, **best, "eta_thesis": eta,
           "E_p_thesis_eta": thesis["E_p"], "stable_thesis_eta": thesis["stable"],
           "eta_at_grid_edge": bool(best is not thesis and best["eta"] in
                                    (eta * min(GRID), eta * max(GRID)))}
    return row


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "inf"
    return str(v)


def _md(rows):
    cols = ("case", "eta", "E_p", "E_v", "phi_min", "phi_max", "eta_thesis", "E_p_thesis_eta")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def table_6_1(search=False, progress=None):
    cells = [("Scheme 1 (tau)", "s1", 0.01), ("Scheme 2 (F)", "s2", 0.05),
             ("Scheme 3 (U)", "s3", 0.01), ("Scheme 4 (X_d)", "s4", 0.00001),
             ("Uncompensated", "none", None)]
    rows = [_cell(lbl, s, e, progress) for lbl, s, e in cells]
    nn = rows[:4]
    rng = {r["case"]: (r["phi_max"] - r["phi_min"]) for r in nn}
    by_range = sorted(rng, key=rng.get)
    by_ep = sorted((r["case"] for r in nn), key=lambda c: next(r["E_p"] for r in nn
                                                               if r["case"] == c))
    for r in rows:
        r["thesis"] = {"E_p": W, "E_v": W, "phi": W}
    s4_best = by_range[0] == "Scheme 4 (X_d)" and by_ep[0] == "Scheme 4 (X_d)"
    notes = ["Cartesian computed torque (6.5)-(6.6), K_D = 20 I, K_P = 100 I; NN at tau, F, U, "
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
    return Reproduction("table-6.1", "Circular trajectory tracking errors after convergence "
                        "(eta optimized, alpha = 0.9, n_H = 6, w(0) = 0)", rows, _md(rows), notes,
                        [])


def table_6_2(search=False, progress=None):
    cells = [("Filter 1", 1, 0.00001, (0.0011, 0.0721, "-0.025 < Phi_x < 0.144")),
             ("Filter 2", 2, 0.0000015, (0.0016, 0.0186, "-0.019 < Phi_x < 0.14")),
             ("Filter 3", 3, 0.0000001, (0.1927, 0.9922, "-0.019 < Phi_x < 0.14"))]
    rows = []
    for lbl, f, eta, th in cells:
        r = _cell(lbl, "s4", eta, progress, filter=f)
        r["filter"] = f
        r["thesis"] = {"eta": eta, "E_p": th[0], "E_v": th[1], "phi": th[2]}
        rows.append(r)
    lines = _md(rows).split("\n")
    lines[0] = lines[0][:-1] + "| thesis E_p | thesis E_v | thesis Phi |"
    lines[1] += "---|---|---|"
    for i, r in enumerate(rows):
        t = r["thesis"]
        lines[2 + i] += f" {t['E_p']} | {t['E_v']} | {t['phi']} |"
    notes = ["Scheme 4 (the thesis calls it 'Scheme 3' here, SPEC section 5) with the reference "
             "filters of docs/force.md: 1 = Phi_x in the position error, 2 = also its finite "
             "difference in the velocity error, 3 = also the second difference in the "
             "acceleration. Model based, K_D = 20 I, K_P = 100 I."]
    return Reproduction("table-6.2", "Model-based approach with different filters of Scheme 4 "
                        "(eta optimized, alpha = 0.9)", rows, "\n".join(lines), notes, [])


def table_6_3(search=False, progress=None):
    g = (1e4, 500.0)
    cells = [("Filter 1", "rct", 1, 0.0000008), ("Filter 2", "rct", 2, 0.0003),
             ("FEL", "fel", 1, 0.0008), ("Uncompensated", "none", 1, None)]
    rows = []
    for lbl, s, f, eta in cells:
        r = _cell(lbl, s, eta, progress, filter=f, gains=g)
        r["thesis"] = {"eta": eta, "E_p": W, "E_v": W, "phi": W}
        rows.append(r)
    notes = ["Non-model Cartesian control (6.26)-(6.29): F = K_D eps' + K_P eps, tau = J^T F, "
             "K_P = 10000 N/m, K_D = 500 N s/m (ours: the thesis gives no gains); FEL adds Phi_f "
             "at F; RCT (filters 1, 2) adds Phi_x to the reference, inputs X_d(t), X_d(t-1); "
             "training signal v' = K_D eps' + K_P eps. Thesis cells withheld.",
             "Thesis: filter 2 gives the best tracking and the smallest compensating signal."]
    return Reproduction("table-6.3", "Non-model approach, circular tracking errors during the "
                        "second iteration (eta optimized, alpha = 0.9)", rows, _md(rows), notes,
                        [])


def fig_6_7(search=False, progress=None):
    from lab.force_simulation import simulate_cartesian

    cells = [("Scheme 1 (tau, N m)", "s1", 0.01), ("Scheme 2 (F, N)", "s2", 0.05),
             ("Scheme 3 (U, m/s^2)", "s3", 0.01), ("Scheme 4 (X_d, m)", "s4", 0.00001)]
    rows, logs = [], []
    for lbl, s, eta in cells:
        r = simulate_cartesian(s, eta=eta, cycles=2, keep_log=True)
        c = r["cycles"][1]
        rows.append({"case": lbl, "scheme": s, "eta": eta, "E_p": c["E_p"], "E_v": c["E_v"],
                     "E_c": c["E_c"], "phi_min": c["phi_min"], "phi_max": c["phi_max"]})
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

    notes = ["NN outputs over two cycles of the circle at the thesis's eta (no search), "
             "K_D = 20 I, K_P = 100 I; ranges are of the second cycle."]
    return Reproduction("fig-6.7", "NN outputs per compensation location (Schemes 1-4)", rows,
                        _md(rows), notes, [("fig-6.7", draw)])


IDS = {"table-6.1": table_6_1, "table-6.2": table_6_2, "table-6.3": table_6_3,
       "fig-6.7": fig_6_7}
