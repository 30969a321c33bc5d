"""Chapter 3: identification and the direct/indirect inverse controllers, one run each.

``nnctl reproduce ch3``: (a) forward and inverse neural identification of the PD-stabilised arm
(3.4-3.7) on a logged PD run of the circle, learning on line sample by sample; (b) direct
inverse neural control with the finite-difference Jacobian (3.9-3.10) bare (Fig. 3.4) and
PD-stabilised (Fig. 3.5) over eta and both initial weights; (c) indirect inverse control through
an on-line identifier (3.11-3.12). The rows show what the thesis claims qualitatively: the bare
direct controller is unstable or never learns depending on eta and w(0); stabilising it with PD
makes it learn; the identifier-based Jacobian is too weak to help.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.nn.network import Network
from lab.reproduce import Reproduction
from lab.reproduce.joint import fmt
from lab.simulate import simulate


def _identify(log, kind: str, eta: float, cycles_n: int, init="zero"):
    """On-line identification over the logged samples; mean squared error per cycle."""
    q, tau = log["q"], log["tau"]
    n = q.shape[0]
    net = Network(9, 6, 3, init=init, seed=0)
    x = np.zeros(9, np.float32)
    y = np.zeros(3, np.float32)
    e = np.zeros(3, np.float32)
    err = []
    acc = 0.0
    target_prev = None
    for k in range(2, n - 1):
        if kind == "forward":      # q(k) from tau(k-1), q(k-1), q(k-2)
            x[0:3], x[3:6], x[6:9] = tau[k - 1] * 0.01, q[k - 1], q[k - 2]
            target = q[k]
        else:                      # inverse: tau(k-1) from q(k), q(k-1), q(k-2)
            x[0:3], x[3:6], x[6:9] = q[k], q[k - 1], q[k - 2]
            target = tau[k - 1] * 0.01
        if target_prev is not None:
            e[:] = target_prev - y
            acc += float(e @ e)
        net.update_forward(e, eta if target_prev is not None else 0.0, 0.9, x, y)
        target_prev = target
        if (k + 1) % cycles_n == 0:
            err.append(acc / cycles_n)
            acc = 0.0
    return err


def run(do_search=False, progress=None):
    rows = []
    base = simulate("pd", "circle", cycles=3, keep_log=True)
    log = base.pop("_log")
    n = len(log["q"]) // 3
    for kind in ("forward", "inverse"):
        for eta in (0.1, 0.01, 0.001):
            e = _identify(log, kind, eta, n)
            rows.append({"case": f"{kind} identification", "scheme": f"{kind}-identifier",
                         "eta": eta, "init": "zero", "mse_per_cycle": e,
                         "verdict": "learns" if e[-1] < 0.5 * e[0] else "no progress"})
            if progress:
                progress()
    for stab in (False, True):
        for init in ("zero", "uniform"):
            for eta in (10.0, 1.0, 0.1, 0.001):
                r = simulate("direct-inverse", "circle", cycles=3,
                             options={"eta": eta, "init": init, "stabilised": stab})
                rows.append(_ctrl_row("direct-inverse" + (" + PD" if stab else ""), eta, init, r))
                if progress:
                    progress()
    for eta in (10.0, 1.0, 0.1):
        r = simulate("indirect-inverse", "circle", cycles=3, options={"eta": eta, "eta_id": 0.01})
        rows.append(_ctrl_row("indirect-inverse + PD", eta, "zero", r))
        if progress:
            progress()
    pd = [c["E_p"] for c in base["cycles"]]
    rows.append({"case": "baseline", "scheme": "pd", "eta": None, "init": None,
                 "E_p_per_cycle": pd, "verdict": "reference"})
    lines = ["| case | eta | w(0) | per cycle | verdict |", "|---|---|---|---|---|"]
    for r in rows:
        per = r.get("E_p_per_cycle", r.get("mse_per_cycle"))
        lines.append(f"| {r['scheme']} | {fmt(r['eta'])} | {r['init'] or ''} | "
                     + " / ".join(fmt(v) for v in per) + f" | {r['verdict']} |")
    notes = ["identification: mean squared prediction error per cycle (q in rad^2 forward; "
             "torque/100 in (N m/100)^2 inverse) on a logged PD run of the circle",
             "controllers: E_p (rad^2) per cycle on the circle, Ch. 5 PD gains (K_P = 625, "
             "K_D = 50) where stabilised; 'unstable' = safe stop on a non-finite torque"]
    return Reproduction("ch3", "Chapter 3: neural identification and direct/indirect inverse "
                        "control", rows, "\n".join(lines), notes, [])


def _ctrl_row(name, eta, init, r):
    per = [c["E_p"] for c in r["cycles"]]
    if "safe_stop" in r or len(per) < 3:
        verdict = "unstable (safe stop)"
        per += [math.inf] * (3 - len(per))
    elif per[-1] > 2 * per[0]:
        verdict = "diverging"
    elif per[-1] < 0.5 * per[0]:
        verdict = "learns"
    else:
        verdict = "no progress"
    return {"case": "control", "scheme": name, "eta": eta, "init": init,
            "E_p_per_cycle": per, "verdict": verdict}


IDS = {"ch3": run}
