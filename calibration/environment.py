"""On-line identification of the environment stiffness k_e = f_e / (x - x_e) (7.25).

:class:`StiffnessEstimator` is fed one sample per cycle (x: tip position along the surface
normal, f: measured normal force). Contact detection: |f| above ``threshold`` (default 5 x
the sensor's noise level, at least ``f_min``) for ``n_on`` consecutive samples; a sample under
it ends the contact. In contact, recursive least squares (forgetting ``lam``) on
f = k_e (x - x_e) with x_e known (the one-parameter form of (7.25): robust to noise, because
it weights samples by their penetration instead of dividing by small penetrations), or, with
``x_e=None``, on f = k_e x + c (k_e and x_e = -c / k_e both estimated). Samples whose
penetration is under ``min_depth`` are not used.
"""
from __future__ import annotations

import numpy as np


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


def identify_in_force_task(controller: str = "nlimp", ke: float = 5000.0, fd: float = 10.0,
                           noise_pct: float = 0.01, seed: int = 0, duration: float = 3.0,
                           known_xe: bool = True) -> dict:
    """Run a force task (:func:`hil.force_simulation.simulate_force`, measured force with
    +-``noise_pct`` relative noise) and identify k_e on-line from its log; the estimate over time."""
    from hil.force_simulation import simulate_force

    r = simulate_force(controller, ke=ke, fd=fd, noise_pct=noise_pct, seed=seed, keep_log=True,
                       duration=duration)
    L = r["_log"]
    xe = float(np.median(L["xe_true"])) if known_xe else None
    est = StiffnessEstimator(xe, noise=noise_pct * fd)
    track = np.array([est.update(x, f) for x, f in zip(L["normal_pos"], L["fe_meas"])])
    return {"ke": est.k_hat, "uncertainty": est.uncertainty, "samples": est.samples,
            "track": track, "t": L["t"], "hidden": ke}
