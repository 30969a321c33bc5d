"""Tracking metrics of the thesis (4.30-4.31, 4.47-4.48, 5.21).

E_p = sum_k ||q_ref - q||^2, E_v = sum_k ||qd_ref - qd||^2 over the P/T samples of one cycle;
E_c = sum_k ||X_d - X||^2 with X = FK(q), X_d = FK(q_d). In Ch. 4 the reference is the ideal
computed-torque response q_f of (4.30), q_f'' + K_D q_f' + K_P q_f = qdd_d + K_D qd_d + K_P q_d,
as the sampled closed loop a perfect computed-torque controller gives at period T (see
:func:`ideal_response`); in Ch. 5 it is q_d itself.
"""
from __future__ import annotations

import numpy as np

from firmware_py.model import RobotModel, nominal


def ideal_response(q_d, qd_d, qdd_d, kp, kd, T):
    """q_f, qd_f (N x 3): the ideal computed-torque response (4.30) as a discrete filter of q_d.

    A perfect computed-torque controller running at period T turns the arm into a double
    integrator driven by U_k held over each period (zero-order hold), with
    U_k = qdd_d,k + K_D (qd_d,k - qd_f,k) + K_P (q_d,k - q_f,k) (4.4). That sampled loop is the
    discrete-time form of (4.30) and is what exact cancellation achieves at this rate, so the
    metric measures only what model errors add. Starts at q_f(0) = q_d(0), qd_f(0) = qd_d(0).
    """
    kp = np.asarray(kp, float)
    kd = np.asarray(kd, float)
    n = q_d.shape[0]
    qf, qdf = np.empty_like(q_d), np.empty_like(q_d)
    x, v = q_d[0].astype(float).copy(), qd_d[0].astype(float).copy()
    for k in range(n):
        qf[k], qdf[k] = x, v
        u = qdd_d[k] + kd * (qd_d[k] - v) + kp * (q_d[k] - x)
        x = x + T * v + 0.5 * T * T * u
        v = v + T * u
    return qf, qdf


def cycle_errors(q, qd, q_ref, qd_ref, n_per_cycle, model: RobotModel | None = None,
                 x_d=None):
    """Per-cycle E_p, E_v, E_c for logs sampled at t_k, k = 0..K-1 (K a multiple of N).

    Cycle c sums samples k = c N + 1 .. (c + 1) N (the thesis's t = 1..P/T of each cycle).
    """
    model = model or RobotModel(nominal())
    k_total = q.shape[0]
    out = []
    x = np.array([model.fk(qk) for qk in q])
    if x_d is None:
        x_d = np.array([model.fk(qk) for qk in q_ref])
    for c in range(k_total // n_per_cycle):
        s = slice(c * n_per_cycle + 1, min((c + 1) * n_per_cycle + 1, k_total))
        out.append({
            "E_p": float(np.sum((q_ref[s] - q[s]) ** 2)),
            "E_v": float(np.sum((qd_ref[s] - qd[s]) ** 2)),
            "E_c": float(np.sum((x_d[s] - x[s]) ** 2)),
        })
    return out


def force_metrics(t, fe, fd, tan_err, *, band_frac=0.05, band_min=0.5, hold=0.5,
                  transient=0.5, contact_level=0.0):
    """Force-task figures of merit (docs/force.md).

    contact_s: first time f_e > contact_level; overshoot_pct: max (f_e - f_d) / f_d within 1 s
    after contact (>= 0); settling_s: time from contact until |f_e - f_d| stays within
    max(band_frac f_d, band_min) for ``hold`` s (None if never); f_ss: mean f_e over the last
    20 % of the run; ss_error: mean (f_d - f_e) over the same window; rms_force_error: RMS of
    f_d - f_e after settling (after contact + ``transient`` if it never settles);
    rms_force_error_contact: RMS after contact + ``transient`` regardless; max_abs_error_contact;
    rms_position_error: RMS of the tangential path error after contact (m).
    """
    t = np.asarray(t)
    fe = np.asarray(fe)
    fd = np.asarray(fd)
    err = fd - fe
    n = len(t)
    out = {"contact_s": None, "overshoot_pct": None, "settling_s": None,
           "f_ss": float(np.mean(fe[int(0.8 * n):])), "fd_ss": float(np.mean(fd[int(0.8 * n):])),
           "ss_error": float(np.mean(err[int(0.8 * n):])), "rms_force_error": None,
           "rms_force_error_contact": None, "max_abs_error_contact": None,
           "rms_position_error": None}
    on = np.nonzero(fe > contact_level)[0]
    if len(on) == 0:
        return out
    kc = int(on[0])
    tc = float(t[kc])
    out["contact_s"] = tc
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    w1 = slice(kc, min(n, kc + int(round(1.0 / dt)) + 1))
    out["overshoot_pct"] = float(max(0.0, np.max((fe[w1] - fd[w1]) / np.abs(fd[w1]))) * 100.0)
    band = np.maximum(band_frac * np.abs(fd), band_min)
    inside = np.abs(err) <= band
    nh = max(1, int(round(hold / dt)))
    ks = None
    # first index after contact from which the error stays inside for `hold` seconds
    for k in range(kc, n - nh + 1):
        if inside[k:k + nh].all():
            ks = k
            break
    kt = min(n - 1, kc + int(round(transient / dt)))
    if ks is not None:
        out["settling_s"] = float(t[ks] - tc)
        out["rms_force_error"] = float(np.sqrt(np.mean(err[ks:] ** 2)))
    else:
        out["rms_force_error"] = float(np.sqrt(np.mean(err[kt:] ** 2)))
    out["rms_force_error_contact"] = float(np.sqrt(np.mean(err[kt:] ** 2)))
    out["max_abs_error_contact"] = float(np.max(np.abs(err[kt:])))
    if tan_err is not None:
        te = np.asarray(tan_err)
        out["rms_position_error"] = float(np.sqrt(np.mean(np.sum(te[kc:] ** 2, axis=1))))
    return out
