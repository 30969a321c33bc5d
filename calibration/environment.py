"""On-line identification of the environment stiffness k_e = f_e / (x - x_e) (7.25).

:class:`StiffnessEstimator` is fed one sample per cycle (x: tip position along the surface
normal, f: measured normal force). Contact detection: |f| above ``threshold`` (default 5 x
the sensor's noise level, at least ``f_min``) for ``n_on`` consecutive samples; a sample under
it ends the contact. In contact, recursive least squares (forgetting ``lam``) on
f = k_e (x - x_e) with x_e known (the one-parameter form of (7.25): robust to noise, because
it weights samples by their penetration instead of dividing by small penetrations), or, with
``x_e=None``, on f = k_e x + c (k_e and x_e = -c / k_e both estimated). Samples whose
penetration is under ``min_depth`` are not used.

:class:`OnlineStiffness` is the estimator run during a HIL force task (``nnctl hil --scenario``):
surface position and shape unknown, allocation-free per sample.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit


class StiffnessEstimator:
    def __init__(self, x_e: float | None = None, *, noise: float = 0.0, f_min: float = 0.5,
                 n_on: int = 3, lam: float = 0.999, min_depth: float = 1e-4):
        self.x_e = x_e
        self.threshold = max(5.0 * noise, f_min)
        self.n_on = n_on
        self.lam = lam
        self.min_depth = min_depth
        n = 1 if x_e is not None else 2
        self.P = np.eye(n) * 1e6
        self.theta = np.zeros(n)
        self.above = 0
        self.in_contact = False
        self.samples = 0
        self.k_hat = float("nan")

    def update(self, x: float, f: float) -> float:
        if abs(f) > self.threshold:
            self.above += 1
        else:
            self.above = 0
            self.in_contact = False
        if self.above >= self.n_on:
            self.in_contact = True
        if not self.in_contact:
            return self.k_hat
        if self.x_e is not None:
            d = x - self.x_e
            if d < self.min_depth:
                return self.k_hat
            phi = np.array([d])
        else:
            phi = np.array([x, 1.0])
        P = self.P
        Pphi = P @ phi
        g = Pphi / (self.lam + phi @ Pphi)
        self.theta = self.theta + g * (f - phi @ self.theta)
        self.P = (P - np.outer(g, Pphi)) / self.lam
        self.samples += 1
        self.k_hat = float(self.theta[0])
        return self.k_hat

    @property
    def uncertainty(self) -> float:
        return float("nan") if self.samples == 0 else float(np.sqrt(abs(self.P[0, 0])))


# -- on-line identification during a force task (nnctl hil --scenario) ----------------------------
@jit
def rls_update(theta, P, phi, y, lam, Pphi):
    """One recursive-least-squares step on y = phi . theta (forgetting ``lam``), in place.

    ``Pphi`` (n,) is scratch. Returns the a-priori residual y - phi . theta."""
    n = theta.shape[0]
    den = lam
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * phi[j]
        Pphi[i] = acc
        den += phi[i] * acc
    r = y
    for i in range(n):
        r -= phi[i] * theta[i]
    for i in range(n):
        theta[i] += Pphi[i] / den * r
    for i in range(n):
        for j in range(n):
            P[i, j] = (P[i, j] - Pphi[i] * Pphi[j] / den) / lam
    return r


# regressor scales: penetration in mm, tangential coordinate in units of 10 cm (conditioning)
_D_SCALE = 1e3
_W_SCALE = 10.0


class OnlineStiffness:
    """(7.25) k_e = f_e / (x - x_e) identified on-line, surface position and shape unknown.

    Fed once per control cycle with the measured normal force ``f`` (N), the tip position along
    the surface normal ``x`` and along the path ``u`` (m, from the measured joint angles) and the
    normal velocity ``v`` (m/s). Model, in contact: f = k_e (x - x_e(u)) with the unknown surface
    x_e(u) = a0 + a1 u + a2 u^2 locally (a tilt or a curved sheet would otherwise be read as a
    stiffness change: sliding at constant force over a bump moves x with f fixed); linear in
    [k_e, c0, c1, c2] with phi = [x - x_c, 1, u - u_c, (u - u_c)^2] (x_c, u_c: the first contact
    sample), solved by recursive least squares (:func:`rls_update`, no forgetting by default:
    the surfaces here do not change; ``lam`` < 1 tracks a changing k_e).

    Robustness: contact = |f| above ``threshold`` (max(``k_sigma`` x the sensor's noise, f_min))
    for ``n_on`` consecutive samples, ended by ``n_off`` samples under half of it (hysteresis: a
    noisy force at the threshold does not chatter); samples with |v| > ``v_max`` are skipped (a
    sensor sampled a little before or after the encoders reads v * dt of false penetration);
    samples under the threshold are skipped even in contact (the surface cannot pull: during a
    bounce f = 0 says nothing about k_e); noise on f enters the least squares unbiased, so more
    samples average it out. k_e is
    reported once ``min_samples`` samples are in (NaN before). Allocation-free per update.
    """

    def __init__(self, *, noise: float = 0.0, f_min: float = 1.0, k_sigma: float = 5.0,
                 n_on: int = 3, n_off: int = 5, v_max: float = 0.02, lam: float = 1.0,
                 min_samples: int = 20):
        self.threshold = max(k_sigma * float(noise), float(f_min))
        self.n_on, self.n_off = int(n_on), int(n_off)
        self.v_max = float(v_max)
        self.lam = float(lam)
        self.min_samples = int(min_samples)
        self.theta = np.zeros(4)
        self.P = np.zeros((4, 4))
        self.phi = np.zeros(4)
        self._pphi = np.zeros(4)
        self.reset()

    def reset(self) -> None:
        self.theta[:] = 0.0
        self.P[:] = 0.0
        for i in range(4):
            self.P[i, i] = 1e6
        self.above = self.below = 0
        self.in_contact = False
        self.contacts = 0
        self.x_c = self.u_c = math.nan
        self.t_contact = math.nan
        self.samples = 0
        self.skipped_fast = 0
        self.res2 = 0.0

    def update(self, t: float, x: float, u: float, f: float, v: float = 0.0) -> float:
        thr = self.threshold
        if f > thr:
            self.above += 1
            self.below = 0
        elif f < 0.5 * thr:
            self.below += 1
            self.above = 0
        if not self.in_contact and self.above >= self.n_on:
            self.in_contact = True
            self.contacts += 1
            if self.samples == 0:
                self.x_c, self.u_c, self.t_contact = x, u, t
        elif self.in_contact and self.below >= self.n_off:
            self.in_contact = False
        if not self.in_contact or f <= thr:
            return self.k_hat          # f = 0 while bouncing off is no sample of f = k_e d
        if abs(v) > self.v_max:
            self.skipped_fast += 1
            return self.k_hat
        w = (u - self.u_c) * _W_SCALE
        phi = self.phi
        phi[0] = (x - self.x_c) * _D_SCALE
        phi[1] = 1.0
        phi[2] = w
        phi[3] = w * w
        r = rls_update(self.theta, self.P, phi, f, self.lam, self._pphi)
        self.samples += 1
        self.res2 += r * r
        return self.k_hat

    @property
    def k_hat(self) -> float:
        return float(self.theta[0] * _D_SCALE) if self.samples >= self.min_samples else math.nan

    @property
    def surface(self) -> float:
        """The identified surface position along n at the first contact's u (m)."""
        k = self.theta[0]
        if self.samples < self.min_samples or k == 0.0:
            return math.nan
        return float(self.x_c - self.theta[1] / k / _D_SCALE)

    @property
    def uncertainty(self) -> float:
        """1-sigma of k_e (N/m): residual variance x P[0, 0] (a-priori residuals, so pessimistic)."""
        if self.samples < self.min_samples:
            return math.nan
        s2 = self.res2 / self.samples
        return float(math.sqrt(max(0.0, s2 * self.P[0, 0])) * _D_SCALE)

    def report(self, hidden_ke: float | None = None, hidden_surface: float | None = None) -> dict:
        d = {"ke": _num(self.k_hat), "ke_sigma": _num(self.uncertainty),
             "surface_m": _num(self.surface), "samples": self.samples,
             "skipped_fast": self.skipped_fast, "contacts": self.contacts,
             "t_contact": _num(self.t_contact), "threshold_n": self.threshold,
             "model": "f = k_e (x - x_e(u)), x_e quadratic in u; RLS"}
        if hidden_ke is not None:
            d["hidden_ke"] = float(hidden_ke)
            d["ke_error_pct"] = _num(100.0 * (self.k_hat - hidden_ke) / hidden_ke)
        if hidden_surface is not None:
            d["hidden_surface_m"] = float(hidden_surface)
            d["surface_error_mm"] = _num(1e3 * (self.surface - hidden_surface))
        return d


def _num(v):
    return None if v is None or not math.isfinite(v) else float(v)
