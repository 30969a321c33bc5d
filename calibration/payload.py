"""Payload and friction: least squares on Craig's dynamic regressor from an excitation run.

The servo tracks a multi-sine excitation (all joints, 6 s); every cycle records the measured
q, qd and the torque sent. With the zero-order hold the torque tau_k acts over [k, k+1], so each
interval gives tau_k = W(q_m, qd_m, a_k) theta with q_m, qd_m the interval's midpoint and
a_k = (qd_{k+1} - qd_k) / T its mean acceleration; W is
:func:`firmware_py.controllers.kernels.craig_regressor` (theta = [M2, M3, m_p, Kc1, Kv1, Kc2,
Kv2, Kc3, Kv3]), the regressor of Craig's adaptive law. Uncertainties: standard errors
sigma^2 (W^T W)^-1 with sigma^2 the residual variance (intervals at |qd| < 0.02 rad/s, where
the plant's Coulomb friction is smooth rather than a sign, are left out).
"""
from __future__ import annotations

import numpy as np

from firmware_py.controllers.kernels import craig_regressor
from firmware_py.model import nominal

NAMES = ("M2", "M3", "m_p", "Kc1", "Kv1", "Kc2", "Kv2", "Kc3", "Kv3")
CENTRE = np.array([0.0, 0.2, -0.5])
AMPL = np.array([[0.6, 0.3], [0.4, 0.2], [0.5, 0.3]])
FREQ = np.array([[0.35, 0.9], [0.45, 0.8], [0.55, 1.1]])      # Hz


def excitation(t):
    w = 2 * np.pi * FREQ
    q = CENTRE + (AMPL * np.sin(w * t)).sum(1)
    qd = (AMPL * w * np.cos(w * t)).sum(1)
    qdd = (-AMPL * w * w * np.sin(w * t)).sum(1)
    return q, qd, qdd


def record(s, duration: float = 6.0):
    q0, _, _ = excitation(0.0)
    s.move(q0, 1.5, settle=1.0)
    n = int(round(duration / s.T))
    Q, QD, TAU = np.zeros((n + 1, 3)), np.zeros((n + 1, 3)), np.zeros((n, 3))
    for k in range(n):
        Q[k], QD[k] = s.q, s.qd
        # ramp the excitation in over 1 s (no step in velocity)
        t = k * s.T
        r = min(1.0, t / 1.0)
        qr, qdr, qddr = excitation(t)
        qr = q0 + r * (qr - q0)
        qdr, qddr = r * qdr, r * qddr
        tau = s.servo_torque(qr, qdr, qddr)
        TAU[k] = tau
        s._qr = qr
        s.cycle(tau)
    Q[n], QD[n] = s.q, s.qd
    s.move(np.zeros(3), 1.5)
    return Q, QD, TAU


def identify_from(Q, QD, TAU, T, params=None, v_min: float = 0.02):
    p = (params or nominal()).vec
    Y, W = np.zeros((3, 6)), np.zeros((3, 9))
    rows, rhs = [], []
    for k in range(TAU.shape[0]):
        qm = 0.5 * (Q[k] + Q[k + 1])
        vm = 0.5 * (QD[k] + QD[k + 1])
        a = (QD[k + 1] - QD[k]) / T
        craig_regressor(p, qm, vm, a, Y, W)
        for j in range(3):
            if abs(vm[j]) < v_min:
                continue
            rows.append(W[j].copy())
            rhs.append(TAU[k, j])
    A, b = np.array(rows), np.array(rhs)
    theta, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = b - A @ theta
    cov = np.linalg.inv(A.T @ A) * (r @ r) / max(1, len(b) - 9)
    return theta, np.sqrt(np.diag(cov))


def identify(s, duration: float = 6.0) -> dict:
    Q, QD, TAU = record(s, duration)
    theta, unc = identify_from(Q, QD, TAU, s.T)
    return {"theta": (theta, unc)}
