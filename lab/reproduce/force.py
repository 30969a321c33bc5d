"""``nnctl reproduce`` IDs of the force chapters (7, 8.2) and the Cartesian chapter (6).

Every force ID is a list of cases run by :func:`lab.force_simulation.simulate_force`; its rows
carry the force metrics (f_ss, rms_force_error, overshoot_pct, settling_s, contact_s, ...).
Parameters where the thesis is silent are fixed in docs/force.md. Two rules apply throughout:

* Sampling period: 5 ms (the thesis's) unless the ideal sampled impedance loop at 5 ms (a
  double integrator with the law held over the period) has a spectral radius >= 0.9, then 1 ms
  (:func:`choose_period`). The Ch. 7.9, 7.10 and 8.2 tasks (k_e >= 4e4 N/m, b >= 200) need 1 ms.
* Update rates at 1 ms: every on-line law here (back-propagation with momentum, the Omega
  update (8.18)) is a per-sample integrator, so the thesis's eta (tuned at 5 ms) is scaled by
  T / 5 ms to keep the same adaptation per second (eta_1ms = eta_thesis / 5).

``--conditions`` (issue 17): the Ch. 8.2 IDs (fig-8.9 .. fig-8.14) run under

* ``thesis``: lambda = 5 ms, the thesis's delay of the time-delay inner loop and of (8.18),
  with the printed eta, Omega updated once per lambda; the impedance law itself evaluated at
  T = 1 ms ("continuous impedance": the thesis's own analysis (8.19)-(8.32) treats f_e and x'
  as continuous). Beside each adaptive case: the same sampled at T = lambda = 5 ms, the same
  with a 10x softer environment, and the firmware 1 ms run;
* ``firmware``: lambda = T = 1 ms, eta x T / 5 ms (the runs of docs/results before issue 17).

The Ch. 7 IDs have no delay in their laws and run the same under both conditions (the law at
1 ms where the 5 ms loop is unstable, eta x T / 5 ms).
"""
from __future__ import annotations

import math

import numpy as np

from lab.reproduce import Reproduction
from lab.force_simulation import force_figure, simulate_force

T_THESIS = 0.005
METRIC_KEYS = ("contact_s", "overshoot_pct", "settling_s", "f_ss", "ss_error", "rms_force_error",
               "rms_force_error_contact", "max_abs_error_contact", "rms_position_error")


def sampled_loop_radius(m, b, k, ke, T) -> float:
    """Spectral radius of x'' = -(b x' + (k + k_e) x) / m held over T (ZOH double integrator)."""
    a_x, a_v = -(k + ke) / m, -b / m
    A = np.array([[1.0 + 0.5 * T * T * a_x, T + 0.5 * T * T * a_v],
                  [T * a_x, 1.0 + T * a_v]])
    return float(max(abs(np.linalg.eigvals(A))))


def choose_period(m, b, k, ke) -> float:
    return T_THESIS if sampled_loop_radius(m, b, k, ke, T_THESIS) < 0.9 else 0.001


def scaled_eta(eta, T):
    return eta * T / T_THESIS


def _fmt(v, nd=3):
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "inf"
        return f"{v:.{nd}g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def _row(case, scheme, r, **extra):
    m = r["metrics"]
    row = {"case": case, "scheme": scheme}
    row.update({k: (None if m[k] is None else float(m[k])) for k in METRIC_KEYS})
    row["T"] = r["T"]
    row["safe_stop"] = r.get("safe_stop")
    row.update(extra)
    return row


def _table(rows, cols=("case", "scheme", "eta", "T", "contact_s", "overshoot_pct", "settling_s",
                       "f_ss", "rms_force_error", "rms_force_error_contact",
                       "rms_position_error")):
    head = "| " + " | ".join(cols) + " |"
    sep = "|" + "---|" * len(cols)
    lines = [head, sep]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def _runner(cases, progress):
    """cases: (label, scheme, kwargs, extra-row-fields). Returns rows and (label, result)."""
    rows, runs = [], []
    for label, scheme, kw, extra in cases:
        r = simulate_force(scheme, keep_log=True, **kw)
        rows.append(_row(label, scheme, r, **extra))
        runs.append((label, r))
        if progress:
            progress()
    return rows, runs


def _figs(stem, runs, title, position="normal"):
    return [(stem, lambda path, runs=runs: force_figure(runs, path, title, position))]


# -- Chapter 7.6: TBNNIC ------------------------------------------------------------------------------
def _tbnnic(fid, title, env, task, ke, eta, gains, reference, fixed_ke_run=False,
            duration=8.0):
    def run(search=False, progress=None, conditions="thesis"):
        _check_conditions(conditions)
        m, b, k = 1.0, gains[1][0], gains[0][0]
        T = choose_period(m, b, k, ke if not isinstance(ke, str) else 11000.0)
        base = dict(environment=env, ke=ke, xe_error=0.0, fd=5.0, task=task, T=T,
                    duration=duration, gains=gains, reference=reference, ke_hat=1000.0)
        cases = [("uncompensated", "tbic", base, {"eta": None})]
        cases.append((f"TBNNIC eta={eta} (thesis)", "tbnnic", dict(base, eta=scaled_eta(eta, T)),
                      {"eta": scaled_eta(eta, T)}))
        for e in (eta / 4, eta / 16):
            cases.append((f"TBNNIC eta={e:g}", "tbnnic", dict(base, eta=scaled_eta(e, T)),
                          {"eta": scaled_eta(e, T)}))
        if fixed_ke_run:
            cases.append(("TBNNIC x_r from a fixed k_e = 1000 N/m (7.22)", "tbnnic",
                          dict(base, reference="known", eta=scaled_eta(eta, T)),
                          {"eta": scaled_eta(eta, T)}))
        rows, runs = _runner(cases, progress)
        notes = [f"TBNNIC (7.30)-(7.42): K_P = {gains[0]}, K_D = {gains[1]}, M = I, k_e = {ke}, "
                 f"f_d = 5 N, x_r from {'the sensed force (7.29)' if reference == 'sensed' else 'the known k_e = 1000 N/m (7.22)'}; "
                 "10 kg payload, friction 5 sgn + 8 qdot; w(0) = 0, alpha = 0.9, n_H = 6; "
                 "NN inputs X_r(t), X_r(t-1), X_r(t-2).",
                 "Besides the thesis's eta two smaller ones are run (eta/4, eta/16): the "
                 "network's inputs here are metres of the task frame, not the thesis's scaling."]
        best = min((r for r in rows if r["scheme"] == "tbnnic" and r["safe_stop"] is None),
                   key=lambda r: r["rms_force_error_contact"] or math.inf, default=None)
        if best:
            notes.append(f"best TBNNIC row: {best['case']} (RMS force error after contact "
                         f"{best['rms_force_error_contact']:.3g} N vs uncompensated "
                         f"{rows[0]['rms_force_error_contact'] or float('nan'):.3g} N).")
        show = [runs[0]] + [x for x, r in zip(runs, rows) if r is best or r["case"].endswith("(thesis)")]
        return Reproduction(fid, title, rows, _table(rows), notes,
                            _figs(fid, show, title))
    return run


# -- Chapter 7.6.2: PBNNIC ----------------------------------------------------------------------------
def _pbnnic(fid, title, env, task, table):
    def run(search=False, progress=None, conditions="thesis"):
        _check_conditions(conditions)
        cases = []
        for ke, kd, kp, eta in table:
            T = choose_period(1.0, kd[0], kp[0], ke)
            base = dict(environment=env, ke=ke, xe_error=0.0, fd=5.0, task=task, T=T,
                        duration=8.0, gains=(kp, kd), reference="known", ke_hat=ke)
            cases.append((f"k_e={ke:g} uncompensated", "pbic", base, {"eta": None, "ke": ke}))
            cases.append((f"k_e={ke:g} PBNNIC", "pbnnic", dict(base, eta=scaled_eta(eta, T)),
                          {"eta": scaled_eta(eta, T), "ke": ke}))
        rows, runs = _runner(cases, progress)
        notes = ["PBNNIC (7.44)-(7.50), gains and eta per k_e from the thesis's Table "
                 f"{'7.1' if task == 'polish' else '7.2'} (M = I); f_d = 5 N; X_r designed "
                 "from f_d and the known k_e (7.22); inputs X_r(t), X_r(t-1), X_r(t-2), F_e(t) "
                 "(n_I = 12, n = 9, w_T = 141 here: 13*6 + 7*9); 10 kg payload, friction "
                 "5 sgn + 8 qdot.",
                 "T = 1 ms where the 5 ms sampled impedance loop is unstable (stiff k_e with "
                 "large K_D); eta then scaled by T / 5 ms."]
        pb = [x for x, r in zip(runs, rows) if r["scheme"] == "pbnnic"]
        return Reproduction(fid, title, rows, _table(rows), notes, _figs(fid, pb, title))
    return run


# -- 7.9 nonlinear impedance --------------------------------------------------------------------------
def _nlimp(fid, title, dxes, uncertainty=False, ke=5e4, fd=10.0, gains=((500, 100, 100),
                                                                         (200, 20, 20)),
           eta=0.01, duration=4.0, explicit=True, notes_extra=()):
    def run(search=False, progress=None, conditions="thesis"):
        _check_conditions(conditions)
        from firmware_py.stability.nonlinear import analyse

        T = 0.001
        cases = []
        for dx in dxes:
            base = dict(environment="flat", ke=ke, xe_error=dx, fd=fd, task="polish", T=T,
                        duration=duration, gains=gains, uncertainty=uncertainty,
                        friction=(0.5, 0.8), eta=scaled_eta(eta, T))
            cases.append((f"dx_e={dx * 1e3:g} mm", "nlimp", base,
                          {"eta": scaled_eta(eta, T), "dx_e_mm": dx * 1e3}))
            if explicit:
                cases.append((f"dx_e={dx * 1e3:g} mm explicit (7.65)", "nlimp",
                              dict(base, law="explicit", eta=0.0),
                              {"eta": 0.0, "dx_e_mm": dx * 1e3}))
        rows, runs = _runner(cases, progress)
        k0 = gains[0][0]
        for r in rows:
            if isinstance(ke, (int, float)):
                v = analyse(k0, ke, fd, r["dx_e_mm"] * 1e-3, 1.0, gains[1][0])
                r["predicted_f_ss"] = float(v.steady_force) if v.steady_force is not None else None
                r["verdict"] = v.verdict
        lo = -fd / k0
        notes = [f"Nonlinear impedance (7.60)-(7.67), k_e = {ke}, f_d = {fd} N, K_A = I, "
                 f"K_D = {gains[1]}, K_P = {gains[0]}; {'10 kg payload, friction 0.5 sgn + 0.8 qdot' if uncertainty else 'no uncertainty (nominal plant)'}; "
                 f"T = 1 ms, eta = {eta} x T/5 ms; polishing task (z sine on the flat wall).",
                 f"Bound (7.83): {lo * 1e3:.1f} mm < dx_e < f_d / k_eff"
                 + (f" = {fd / (k0 * ke / (k0 + ke)) * 1e3:.1f} mm (the thesis prints 25.2 mm; "
                    "10 / 495.05 = 20.2 mm)" if isinstance(ke, (int, float)) else "") + ".",
                 "'predicted_f_ss' / 'verdict' come from firmware_py.stability.nonlinear.analyse "
                 "(the stability engineer's equilibrium analysis of (7.76)-(7.82))."]
        for r in rows:
            if "explicit" in r["case"] or r["contact_s"] is None:
                continue
            pred = r.get("predicted_f_ss")
            notes.append(f"{r['case']}: f_ss = {r['f_ss']:.4f} N"
                         + (f" (predicted {pred:.4f} N, {r.get('verdict')})" if pred else ""))
        notes += list(notes_extra)
        show = [x for x, r in zip(runs, rows) if "explicit" not in r["case"]]
        return Reproduction(fid, title, rows, _table(rows, ("case", "scheme", "eta", "contact_s",
                                                            "overshoot_pct", "settling_s", "f_ss",
                                                            "predicted_f_ss", "rms_force_error",
                                                            "rms_position_error")),
                            notes, _figs(fid, show, title))
    return run


def fig_7_34(search=False, progress=None, conditions="thesis"):
    _check_conditions(conditions)
    T = 0.001
    base = dict(environment="flat", ke="7.85", xe_error=0.01, fd="7.86", task="polish", T=T,
                duration=8.0, gains=((500, 100, 100), (400, 20, 20)), friction=(0.5, 0.8),
                eta=scaled_eta(0.01, T))
    cases = [("NN, stiffness (7.85), f_d (7.86)", "nlimp", base, {"eta": scaled_eta(0.01, T)}),
             ("no NN (eta = 0)", "nlimp", dict(base, eta=0.0), {"eta": 0.0})]
    rows, runs = _runner(cases, progress)
    title = "Time-varying force tracking under the stiffness steps (7.85), nonlinear impedance"
    notes = ["k_e steps 50000 <-> 100000 N/m every 2 s (7.85), f_d = 20 + 4 sin(pi t / 4) (7.86), "
             "K_D = diag(400, 20, 20), K_P = diag(500, 100, 100), eta = 0.01 x T/5 ms, "
             "dx_e = +10 mm (our choice: inside f_d / k_eff ~ 40 mm), 10 kg payload, friction "
             "0.5 sgn + 0.8 qdot, T = 1 ms."]
    return Reproduction("fig-7.34", title, rows, _table(rows), notes,
                        _figs("fig-7.34", runs, title))


# -- 7.10 simple robust NN force control --------------------------------------------------------------
def _srnn(fid, env, title):
    def run(search=False, progress=None, conditions="thesis"):
        _check_conditions(conditions)
        T = 0.001
        base = dict(environment=env, ke="7.93", xe_error=0.01, fd="7.94", task="slide", T=T,
                    duration=12.0, gains=((100, 100, 100), (60, 40, 40)), friction=(0.5, 0.8),
                    kd_contact=(400, 40, 40), init="uniform", seed=0,
                    task_options={"speed": 0.05, "y0": -0.3})
        cases = [(f"{env}, NN", "srnn", dict(base, eta=scaled_eta(0.01, T)),
                  {"eta": scaled_eta(0.01, T)}),
                 (f"{env}, eta = 0 (no learning)", "srnn", dict(base, eta=0.0), {"eta": 0.0}),
                 (f"{env}, thesis eta 0.01 unscaled at 1 ms", "srnn", dict(base, eta=0.01),
                  {"eta": 0.01})]
        rows, runs = _runner(cases, progress)
        notes = ["Simple robust NN force control (7.87)-(7.92): free space K_D = diag(60, 40, 40), "
                 "K_P = diag(100, 100, 100); contact (latched) K_D = diag(400, 40, 40), "
                 "K_P = diag(0, 100, 100); v_f (7.90), v_c = f_d - f_e (7.92); random initial "
                 "weights (uniform +-0.5, seed 0); stiffness (7.93), f_d (7.94), x'_e = x_e + "
                 "0.01 m; tool slides along y at 0.05 m/s; 10 kg payload, friction 0.5 sgn + "
                 "0.8 qdot; T = 1 ms, eta = 0.01 x T/5 ms = 0.002.",
                 "The unscaled thesis eta (0.01 per 1 ms sample) is 5x the thesis's learning "
                 "rate per second; it is listed to show it diverges (safe stop)."]
        return Reproduction(fid, title, rows, _table(rows), notes,
                            _figs(fid, runs[:2], title))
    return run


# -- 8.2 robust adaptive impedance --------------------------------------------------------------------
def _eta_checks(b, ke, lam, eta, m=1.0, T=None):
    """The eta bounds of a case: the ideal impedance loop's (firmware_py.stability.impedance)
    and, at lam = T, the loop that runs (firmware_py.stability.loop: law + time-delay inner loop
    + the 10 kg arm along the wall), the bound raic's gate and config validation apply. The loop
    model updates Omega every sample; with lam > T and the held update it is not this law, so
    no loop bound is claimed there (None)."""
    from firmware_py.stability.impedance import (exact_eta_star, taylor_bound,
                                                 thesis_simulation_expression)

    star = exact_eta_star("sampled_impedance", m, b, ke, lam)
    eta = float(eta)
    out = {"eta": eta, "eta_star_exact": star,
           "eta_star_continuous": exact_eta_star("continuous_impedance", m, b, ke, lam),
           "taylor_bound_8_32": taylor_bound(m, b, lam),
           "thesis_expression": thesis_simulation_expression(b, ke, lam),
           "eta_within_exact": bool(eta < star), "eta_star_loop": None, "eta_within_loop": None}
    T = lam if T is None else T
    if abs(T - lam) < 1e-12:
        from firmware_py.force.tasks import make_task
        from firmware_py.model import nominal, true_robot
        from firmware_py.stability.loop import check_loop_eta

        table, _ = make_task("slide", lam, 6.0, 20.0, 0.03, standoff=0.05)
        v = check_loop_eta(m, b, ke, lam, max(eta, 1e-9), lam, nominal(), true_robot(), table.x,
                           table.frame[0])
        out.update(eta_star_loop=v.eta_star, eta_within_loop=bool(eta < v.eta_star))
    return out


CONDITIONS = ("thesis", "firmware")


def _check_conditions(conditions):
    from firmware_py.errors import ConfigError

    if conditions not in CONDITIONS:
        raise ConfigError("conditions", conditions, "thesis or firmware")
    return conditions


def _ch8(conditions, eta_thesis):
    """(run kwargs, eta) of a Ch. 8.2 case under ``conditions``."""
    if _check_conditions(conditions) == "thesis":
        return {"T": 0.001, "lam": 0.005}, eta_thesis
    return {"T": 0.001}, scaled_eta(eta_thesis, 0.001)


def _ch8_label(conditions):
    return ("lambda = 5 ms (delay and Omega update, as printed), impedance law at T = 1 ms "
            "(continuous impedance), printed eta" if conditions == "thesis" else
            "lambda = T = 1 ms, eta x T / 5 ms (firmware)")


def _alternatives(label, base, eta_thesis, ke_soft):
    """The 5 ms alternatives beside a thesis-condition case: sampled at T = lambda = 5 ms, the
    same with a 10x softer environment, and today's 1 ms run."""
    b5 = dict(base, T=0.005)
    b5.pop("lam", None)
    soft = dict(b5, ke=ke_soft)
    fw = dict(base, T=0.001, eta=scaled_eta(eta_thesis, 0.001))
    fw.pop("lam", None)
    return [(f"{label} @ sampled T = lambda = 5 ms", "raic", dict(b5, eta=eta_thesis),
             {"eta": eta_thesis, "condition": "5 ms sampled"}),
            (f"{label} @ 5 ms, k_e / 10", "raic", dict(soft, eta=eta_thesis),
             {"eta": eta_thesis, "condition": "5 ms, softer environment"}),
            (f"{label} @ firmware 1 ms", "raic", fw,
             {"eta": scaled_eta(eta_thesis, 0.001), "condition": "firmware"})]


def _soft_845(t):
    """(8.45) divided by 10: 4000 N/m before 3 s, 8000 N/m after."""
    return 4000.0 if t < 3.0 else 8000.0


def _lam_note(conditions, rows):
    if conditions != "thesis":
        return []
    alt = {r["condition"]: r for r in rows if r.get("condition") and r["condition"] != "thesis"}
    th = next((r for r in rows if r.get("condition") == "thesis" and r["eta"]), None) or \
        next((r for r in rows if r.get("condition") == "thesis"), None)
    parts = [f"{k}: RMS after contact {_fmt(v['rms_force_error_contact'])} N"
             + (f" (safe stop {v['safe_stop']})" if v.get("safe_stop") else "")
             for k, v in alt.items()]
    return [f"At 5 ms (issue 17): the thesis condition ({th['case']}) gives "
            f"{_fmt(th['rms_force_error_contact'])} N RMS after contact; " + "; ".join(parts)
            + ". Sampled at 5 ms with M = I the contact loop (omega_n = sqrt(k_e / m) = 283 "
            "rad/s at 8e4 N/m: omega_n T = 1.4) does not settle; a 10x softer surface "
            "(omega_n T = 0.45) or a law evaluated faster than lambda does."]


def fig_8_9(search=False, progress=None, conditions="thesis"):
    kw, eta = _ch8(conditions, 0.0)
    cases = []
    for dx in (0.03, 0.06, 0.1):
        base = dict(environment="flat", ke="8.45", xe_error=dx, fd=20.0, task="slide",
                    duration=6.0, gains=((300, 100, 300), (500, 40, 500)), eta=eta, **kw)
        cases.append((f"dx_e={dx} m", "raic", base,
                      {"eta": eta, "dx_e": dx, "condition": conditions}))
        if conditions == "thesis" and dx == 0.03:
            cases += _alternatives(f"dx_e={dx} m", base, 0.0, _soft_845)
    rows, runs = _runner(cases, progress)
    main = [r for r in rows if r["condition"] == conditions]
    title = "Force tracking with different environment position inaccuracies dx_e (8.45)"
    notes = ["Robust adaptive impedance (8.11)-(8.16) with the time-delay inner loop (8.42), "
             f"{_ch8_label(conditions)}; M = I, B = diag(500, 40, 500), K = diag(300, 100, 300), "
             "K -> diag(0, 100, 100) on contact; stiffness (8.45); f_d = 20 N (our choice); flat "
             "wall, tool sliding along y at 0.1 m/s from 5 cm off the wall; 10 kg payload, "
             "friction 5 sgn + 8 qdot. No Omega adaptation (flat wall).",
             "Thesis: the larger dx_e, the shorter the contact time and the larger the overshoot. "
             "Here the contact time shortens with dx_e ("
             + ", ".join(f"{r['contact_s']:.3f} s" for r in main) + "), overshoot "
             + ", ".join(f"{r['overshoot_pct']:.2f} %" for r in main) + "."]
    notes += _lam_note(conditions, rows)
    return Reproduction("fig-8.9", title, rows, _table(rows), notes,
                        _figs("fig-8.9", [x for x, r in zip(runs, rows)
                                          if r["condition"] == conditions], title))


def _crack(adapt: bool, position=False, fid="fig-8.10"):
    def run(search=False, progress=None, conditions="thesis"):
        kw, eta = _ch8(conditions, 0.3)
        b, ke = 440.0, 8e4
        lam = kw.get("lam", kw["T"])
        base = dict(environment="crack", ke=ke, xe_error=0.03, fd=20.0, task="slide",
                    duration=6.0, gains=((300, 100, 300), (440, 40, 440)), **kw)
        cases = [("crack, no Omega (x_e' = 0)", "raic", dict(base, eta=0.0),
                  {"eta": 0.0, "condition": conditions})]
        if adapt:
            lbl = (f"crack, Omega eta={eta:g}" + (" (printed)" if conditions == "thesis" else
                                                  " (0.3 x T/5 ms)"))
            cases.append((lbl, "raic", dict(base, eta=eta),
                          dict(_eta_checks(b, ke, lam, eta, T=kw["T"]), condition=conditions)))
            if conditions == "firmware":
                cases.append(("crack, Omega eta=0.3 literal at 1 ms", "raic",
                              dict(base, eta=0.3),
                              dict(_eta_checks(b, ke, lam, 0.3, T=kw["T"]), condition="firmware-literal")))
            else:
                cases += _alternatives(lbl, dict(base, eta=eta), 0.3, ke / 10)
        rows, runs = _runner(cases, progress)
        for row, (_, res) in zip(rows, runs):
            lg = res["_log"]
            sl = ((lg["t"] > 2.7) & (lg["t"] < 3.3)) | ((lg["t"] > 3.7) & (lg["t"] < 4.3))
            row["slope_deviation"] = float(np.median(np.abs(lg["fd"][sl] - lg["fe"][sl])))
        r0 = rows[0]
        dev = r0["slope_deviation"]
        notes = ["Crack: triangular, 0.02 m deep, 0.2 m wide, centred at y = 0; the tool slides "
                 "along y at 0.1 m/s, so the surface moves at |x_e'| = 0.02 m/s along n inside "
                 "the crack (t = 2.5-4.5 s), as the thesis assumes; x'_e = x_e + 0.03 m; "
                 "M = I, B = diag(440, 40, 440), K = diag(300, 100, 300) -> diag(0, 100, 100) on "
                 f"contact; k_e = 80000 N/m; f_d = 20 N; {_ch8_label(conditions)}; 10 kg "
                 "payload, friction 5 sgn + 8 qdot.",
                 f"Without Omega the force deviates by {dev:.2f} N on the crack's slopes (median "
                 f"|f_d - f_e| over t = 2.7-3.3 s and 3.7-4.3 s; peak "
                 f"{r0['max_abs_error_contact']:.2f} N at the corners, where m x_e'' adds); the "
                 "thesis estimates b x_e' = 440 x 0.02 = 8.8 N."]
        if adapt:
            r1 = rows[1]
            ratio = (r0["rms_force_error_contact"] / r1["rms_force_error_contact"]
                     if r1["rms_force_error_contact"] else math.inf)
            notes.append(f"RMS force error after contact: {r0['rms_force_error_contact']:.3f} N "
                         f"without Omega, {r1['rms_force_error_contact']:.3f} N with Omega "
                         f"(eta = {eta:g}): {ratio:.1f}x smaller.")
            notes.append(f"eta bounds at lambda = {lam * 1e3:g} ms, b = 440, k_e = 80000 (from "
                         f"firmware_py.stability.impedance, the sampled loop with the whole law "
                         f"held over lambda): exact eta* = {r1['eta_star_exact']:.3f}, Taylor "
                         f"(8.32) {r1['taylor_bound_8_32']:.3f}, thesis's b/(k_e lambda) = "
                         f"{r1['thesis_expression']:.2f}.")
            if conditions == "firmware":
                r2 = rows[2]
                diverged = bool(r2["safe_stop"] or (r2["rms_force_error_contact"] or 0)
                                > 10 * (r1["rms_force_error_contact"] or 1))
                r2["diverged"] = diverged
                r2["stable"] = bool(r2["eta_within_loop"] and not diverged)
                notes.append(f"These are bounds of the ideal impedance loop; the loop that runs "
                             f"(law + time-delay inner loop + the 10 kg arm, "
                             f"firmware_py.stability.loop, the bound raic and config validation "
                             f"apply) keeps eta* = {r1['eta_star_loop']:.3f}. eta = 0.3 taken "
                             f"literally at 1 ms is 5x the thesis's adaptation per second: "
                             f"inside the ideal loop's eta* ({r2['eta_star_exact']:.3f}) but "
                             f"{'inside' if r2['eta_within_loop'] else 'OUTSIDE'} the running "
                             f"loop's ({r2['eta_star_loop']:.3f}): the gate "
                             f"{'passes' if r2['eta_within_loop'] else 'refuses'} it (run here "
                             f"without the gate, no ke_estimate, to show why); on the full plant "
                             f"it " + ("diverges." if diverged else "is still stable here."))
            else:
                notes.append("In the thesis condition the law runs at 1 ms, so the 'sampled "
                             "impedance' bound at lambda = 5 ms (the whole law held over "
                             "lambda) does not apply to it; the relevant model is "
                             "'continuous_impedance' of firmware_py.stability.impedance (f_e "
                             "and x' continuous, Omega held): its exact eta* = "
                             f"{r1['eta_star_continuous']:.3f} at lambda = 5 ms, so the "
                             f"printed eta = {eta:g} is inside (the thesis: 0.3 < 1.1).")
        notes += _lam_note(conditions, rows)
        main = [x for x, r in zip(runs, rows) if r["condition"] == conditions][:2]
        cols = ("case", "scheme", "eta", "T", "contact_s", "overshoot_pct", "settling_s", "f_ss",
                "slope_deviation", "rms_force_error", "rms_force_error_contact",
                "rms_position_error")
        return Reproduction(fid, "Force tracking on the crack " + ("with the adaptive law (8.18)"
                                                                   if adapt else "with x_e' = 0"),
                            rows, _table(rows, cols), notes,
                            _figs(fid, main, fid + (" position" if position else " force"),
                                  "normal"))
    return run


def _sine_raic(fid):
    def run(search=False, progress=None, conditions="thesis"):
        kw, eta = _ch8(conditions, 0.2)
        b, ke = 600.0, 8e4
        lam = kw.get("lam", kw["T"])
        base = dict(environment="sine", ke=ke, xe_error=0.03, fd=20.0, task="slide",
                    duration=6.0, gains=((500, 100, 100), (600, 20, 20)), **kw)
        lbl = f"sine, Omega eta={eta:g}" + (" (printed)" if conditions == "thesis"
                                             else " (0.2 x T/5 ms)")
        cases = [("sine, no Omega", "raic", dict(base, eta=0.0),
                  {"eta": 0.0, "condition": conditions}),
                 (lbl, "raic", dict(base, eta=eta),
                  dict(_eta_checks(b, ke, lam, eta, T=kw["T"]), condition=conditions))]
        if conditions == "thesis":
            cases += _alternatives(lbl, dict(base, eta=eta), 0.2, ke / 10)
        rows, runs = _runner(cases, progress)
        notes = ["Sinusoidal surface: amplitude 0.01 m, wavelength 0.2 m along y (max surface "
                 "speed 0.031 m/s at 0.1 m/s sliding); M = I, B = diag(600, 20, 20), "
                 "K = diag(500, 100, 100) -> diag(0, 100, 100) on contact; k_e = 80000 N/m; "
                 f"f_d = 20 N; x'_e = x_e + 0.03 m; {_ch8_label(conditions)}; 10 kg payload, "
                 "friction 5 sgn + 8 qdot.",
                 f"RMS force error after contact: {rows[0]['rms_force_error_contact']:.3f} N "
                 f"without, {rows[1]['rms_force_error_contact']:.3f} N with Omega; exact eta* "
                 f"(whole law held over lambda = {lam * 1e3:g} ms) = "
                 f"{rows[1]['eta_star_exact']:.3f}; continuous impedance (the thesis "
                 f"condition's model) eta* = {rows[1]['eta_star_continuous']:.3f}."]
        notes += _lam_note(conditions, rows)
        main = [x for x, r in zip(runs, rows) if r["condition"] == conditions]
        return Reproduction(fid, "Robust adaptive impedance on the sinusoidal surface", rows,
                            _table(rows), notes, _figs(fid, main, fid, "normal"))
    return run


IDS = {
    "fig-7.9": _tbnnic("fig-7.9", "TBNNIC, flat wall: sine in z with 5 N along x (Task 1)",
                       "flat", "polish", 1000.0, 0.08, ((100, 100, 100), (60, 20, 20)),
                       "known"),
    "fig-7.12": _tbnnic("fig-7.12", "TBNNIC, circle on the 45-degree tilted surface (Task 2)",
                        "tilted", "circle", 1000.0, 0.05, ((100, 100, 100), (60, 60, 60)),
                        "known"),
    "fig-7.15": _tbnnic("fig-7.15", "TBNNIC, flat wall, stiffness (7.43), k_e identified from "
                        "the sensed force (7.29)", "flat", "polish", "7.43", 0.015,
                        ((100, 100, 100), (60, 20, 20)), "sensed", fixed_ke_run=True),
    "fig-7.16": _tbnnic("fig-7.16", "TBNNIC, circle on the tilted surface, stiffness (7.43), "
                        "identification method", "tilted", "circle", "7.43", 0.03,
                        ((100, 100, 100), (60, 60, 60)), "sensed"),
    "fig-7.18": _pbnnic("fig-7.18", "PBNNIC, Task 1 (flat wall) under several k_e (Table 7.1)",
                        "flat", "polish",
                        [(1000.0, (70, 20, 20), (100, 100, 100), 0.0001),
                         (10000.0, (200, 20, 20), (400, 100, 100), 0.0001),
                         (50000.0, (450, 20, 20), (900, 100, 100), 0.0001)]),
    "fig-7.19": _pbnnic("fig-7.19", "PBNNIC, Task 2 (circle, tilted surface) under several k_e "
                        "(Table 7.2)", "tilted", "circle",
                        [(1000.0, (60, 60, 60), (100, 100, 100), 0.0001),
                         (5000.0, (60, 60, 60), (100, 100, 100), 0.00005),
                         (10000.0, (60, 60, 60), (100, 100, 100), 0.00003)]),
    "fig-7.27": _nlimp("fig-7.27", "Nonlinear impedance, no uncertainty, estimated surface "
                       "outside (dx_e < 0)", (-0.025, -0.010, -0.008, -0.005, -0.001)),
    "fig-7.29": _nlimp("fig-7.29", "Nonlinear impedance, no uncertainty, estimated surface "
                       "inside (dx_e > 0)", (0.010, 0.020, 0.030)),
    "fig-7.34": fig_7_34,
    "fig-7.41": _srnn("fig-7.41", "flat", "Simple robust NN force control, flat surface"),
    "fig-7.43": _srnn("fig-7.43", "sine", "Simple robust NN force control, sinusoidal surface"),
    "fig-8.9": fig_8_9,
    "fig-8.10": _crack(False, fid="fig-8.10"),
    "fig-8.11": _crack(True, fid="fig-8.11"),
    "fig-8.12": _crack(True, position=True, fid="fig-8.12"),
    "fig-8.13": _sine_raic("fig-8.13"),
    "fig-8.14": _sine_raic("fig-8.14"),
}

try:   # Chapter 6 (Cartesian) IDs live with the Cartesian package
    from lab.reproduce.cartesian import IDS as _CART_IDS
except ImportError as _exc:   # pragma: no cover - only while that module is absent
    if "lab.reproduce.cartesian" not in str(_exc):
        raise
else:
    IDS.update(_CART_IDS)
