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
