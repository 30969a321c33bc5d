"""Time-delay robust position control (thesis 8.1.2, eqs. 8.8-8.9, and 8.35-8.44).

Control (8.38)-(8.42): tau_n = D^ U_n + tau_{n-1} - D^ q''_{n-1}, i.e. the unknown dynamics
h-bar = tau - D^ q'' is estimated by its value one sample earlier (time-delay estimation).

Bounds, with their status:

* *analytic, frozen configuration*: with D, D^ constant over a few samples and the torque held
  over each period, the realised acceleration obeys
      q''_n = R U_n + (I - R) q''_{n-1} - D^{-1} (h_n - h_{n-1}),   R = D^{-1} D^.
  The estimation error recursion is stable iff the spectral radius of I - R is < 1. R is similar
  to D^{-1/2} D^ D^{-1/2} (symmetric positive definite), so its eigenvalues are real and > 0 and
  the condition is 0 < eig(D^{-1} D^) < 2, i.e. D^ < 2 D. A payload or any other unmodelled
  inertia only adds a positive semidefinite term to D, so D^ <= D and eig(R) lies in (0, 1]:
  the payload uncertainty of the thesis never violates it.
* *exact, scalar joint / decoupled modes*: the sampled loop of a double integrator with ZOH
  torque, TDE with ratio r = d^/d, PD law U = -K_P q - K_D q' (regulation), exact acceleration
  measurement, constant h. State [q, lambda q', lambda^2 q''_{n-1}]. With scalar gains
  (K_P = kp I, K_D = kd I, as in the thesis) the multi-joint frozen loop decouples in the
  eigenbasis of R, so it is stable iff this scalar loop is stable for every eigenvalue of R.
  :func:`tde_ratio_interval` returns the exact interval of r (spectral radius) and
  :func:`tde_ratio_interval_closed_form` the same from the Jury conditions:
      2 K_P lambda^2 / (2 K_D lambda + K_P lambda^2) < r < min(2, 4/(2 + K_D lambda),
      (2 K_P lambda^2 + 8)/(2 K_D lambda + K_P lambda^2 + 4)).
  Note the lower end: an estimate D^ much smaller than D (r -> 0) destabilises the loop.
* *analytic, conditional*: (8.9) E'' + K_D E' + K_P E = D^{-1} dtau gives
  ||E||_inf <= ||h||_1 ||D^{-1} dtau||_inf per joint, ||h||_1 the L1 norm of the impulse response of
  1/(s^2 + K_D s + K_P) (= 1/K_P when not underdamped). This bounds the error only if dtau is
  bounded, which the thesis asserts (8.9, 8.44) but does not prove.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.errors import check_positive


def tde_loop_matrix(r, kp, kd, lam) -> np.ndarray:
    """Loop matrix of the scalar TDE + PD loop, state [q, lambda q', lambda^2 a_{n-1}]."""
    c = np.array([-r * kp * lam * lam, -r * kd * lam, 1.0 - r])   # lambda^2 a_n = c . s_n
    return np.array([[1.0 + 0.5 * c[0], 1.0 + 0.5 * c[1], 0.5 * c[2]],
                     [c[0], 1.0 + c[1], c[2]],
                     [c[0], c[1], c[2]]])


def tde_rho(r, kp, kd, lam) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(tde_loop_matrix(r, kp, kd, lam)))))


def tde_ratio_interval(kp, kd, lam, r_max: float = 4.0):
    """Exact interval (r_lo, r_hi) of r = d^/d around r = 1 for which the scalar TDE loop is
    stable (spectral radius < 1). Returns None if r = 1 itself is unstable (the sampled PD
    loop is unstable without any model error)."""
    kp, kd, lam = check_positive("kp", kp), check_positive("kd", kd), check_positive("lam", lam)
    f = lambda r: tde_rho(r, kp, kd, lam) - 1.0
    if f(1.0) >= 0.0:
        return None
    # the stable r-set is an interval (the Jury conditions are linear in r), so the first
    # unstable point of a coarse grid on each side brackets its end
    hi_grid = np.linspace(1.0, r_max, 61)[1:]
    r_hi, prev = math.inf, 1.0
    for g in hi_grid:
        if f(g) >= 0.0:
            r_hi = _brentq(f, prev, g, xtol=1e-14)
            break
        prev = g
    r_lo, prev = 0.0, 1.0
    for g in np.geomspace(1.0, 1e-9, 91)[1:]:
        if f(g) >= 0.0:
            r_lo = _brentq(f, g, prev, xtol=1e-16)
            break
        prev = g
    return (float(r_lo), float(r_hi))


def tde_ratio_interval_closed_form(kp, kd, lam):
    """Analytic form of :func:`tde_ratio_interval` (Jury conditions of the scalar loop).

    With P = kp lambda^2, Dg = kd lambda the characteristic polynomial is
        z^3 + (r (Dg + P/2 + 1) - 3) z^2 + (r (P/2 - Dg - 2) + 3) z + r - 1
    and Jury gives P(1) = P r > 0, r < 2, r < 4 / (2 + Dg), r > 2P / (2 Dg + P) and
    r < (2P + 8) / (2 Dg + P + 4). Returns None if the interval is empty."""
    P, Dg = kp * lam * lam, kd * lam
    lo = 2.0 * P / (2.0 * Dg + P)
    hi = min(2.0, 4.0 / (2.0 + Dg), (2.0 * P + 8.0) / (2.0 * Dg + P + 4.0))
    return (lo, hi) if lo < hi else None


def tde_frozen_condition(D, D_hat):
    """Eigenvalues of D^{-1} D^ and whether they all lie in (0, 2) (analytic, frozen D)."""
    D, D_hat = np.asarray(D, float), np.asarray(D_hat, float)
    eig = np.sort(np.real(np.linalg.eigvals(np.linalg.solve(D, D_hat))))
    return eig, bool(np.all(eig > 0.0) and np.all(eig < 2.0))


def pd_impulse_l1(kp, kd) -> float:
    """L1 norm of the impulse response of 1/(s^2 + kd s + kp) (the error gain of (8.9)).

    Not underdamped: the response is >= 0, so L1 = DC gain = 1/kp. Underdamped
    (sigma = kd/2, w = sqrt(kp - sigma^2)): the half-period lobes form a geometric series,
    L1 = coth(sigma pi / (2 w)) / kp."""
    kp, kd = check_positive("kp", kp), check_positive("kd", kd)
    disc = kd * kd - 4.0 * kp
    if disc >= 0.0:
        return 1.0 / kp
    sig, wd = kd / 2.0, math.sqrt(-disc) / 2.0
    return 1.0 / (kp * math.tanh(sig * math.pi / (2.0 * wd)))


def simulate_tde(r, kp, kd, lam, n_samples, q0=1.0, h=0.0, d=1.0):
    """Scalar TDE loop in physical terms (plant d q'' + h = tau, ZOH torque): returns q_n."""
    dh = r * d
    q, v = float(q0), 0.0
    tau_prev, a_prev = h, 0.0          # at rest: tau = h, a = 0
    qs = np.empty(n_samples + 1)
    for n in range(n_samples + 1):
        qs[n] = q
        U = -kp * q - kd * v
        tau = dh * U + tau_prev - dh * a_prev
        a = (tau - h) / d
        q += lam * v + 0.5 * lam * lam * a
        v += lam * a
        tau_prev, a_prev = tau, a
    return qs


def _brentq(f, a, b, xtol):
    from scipy.optimize import brentq   # the lab's analysis ([lab] extra)

    return brentq(f, a, b, xtol=xtol)
