"""Stability of the loop that runs: robust adaptive impedance (8.17)-(8.18) over the time-delay
inner loop (8.35)-(8.42) on the arm, sampled at the control period T.

The bounds of :mod:`firmware_py.stability.impedance` are for the impedance law acting on an
ideal inner loop (x'' = V exactly). The executive runs something else: the law is computed every
T from the sampled force and velocity, and the time-delay controller (TDC) realises the commanded
acceleration V through the arm with the *model's* inertia D^ and the previous period's torque and
mean acceleration,

    tau_k = D^ J^-1 (V_k - Jdot qdot) + tau_{k-d} - D^ qdd_{k-d},    d = lam / T,

on a plant with the *true* inertia D and the contact spring acting within each period. Along the
contact normal n this is, in force units,

    u_k = m^ V_k + u_{k-d} - m^ (v_k - v_{k-d}) / (d T),          m^ = g M
    M x'' = u_k - k_e (x - x_e) - c x'        (continuous within the period, u held)
    V_k = (f_d - f_k - b v_k + b Omega_k) / m,  Omega_k = Omega_{k-d} + eta (f_d - f_{k-d}) / b

with M = 1 / (n^T J D^-1 J^T n) the arm's inertia along n, g = n^T J D^-1 D^ J^-1 n the fraction of
it the model knows (1: exact model; the nominal model without the 10 kg payload knows ~0.34 of it
on the 8.2.6 wall) and c = M n^T J D^-1 C J^-1 n the joints' viscous friction along n. The loop
matrix is exact for this sampled model (zero-order hold, matrix exponential); tangential
coupling, Coulomb friction and loss of contact are outside it (docs/stability.md, "The loop that
runs"). numpy only (it runs in the deployment config's validation).

:func:`simulate_loop` integrates the same equations in the time domain (RK4 sub-steps of the
plant, the law written out at the samples, a compiled kernel) and measures the growth rate from
the simulation alone: the test that validates the gate (tests/test_stability_loop.py).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_positive

#: eta below this is treated as 0 when searching for the boundary
ETA_RESOLUTION = 1e-9


def _expm(A) -> np.ndarray:
    """exp(A) for a small matrix: scaling and squaring of the Taylor series (||A|| / 2^s <= 1/4,
    20 terms: far below rounding)."""
    A = np.asarray(A, float)
    n = A.shape[0]
    nrm = float(np.max(np.sum(np.abs(A), axis=1)))
    s = max(0, int(math.ceil(math.log2(nrm / 0.25)))) if nrm > 0.25 else 0
    X = A / (2.0 ** s)
    term = np.eye(n)
    E = np.eye(n)
    for k in range(1, 21):
        term = term @ X / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


class TdcImpedanceLoop:
    """The sampled closed loop above for one set of parameters; state at t_k (before the law
    runs): [y_k, v_k, v_{k-1..k-d}, u_{k-1..k-d}, Omega_{k-1..k-d}, y_{k-1..k-d}] with
    y = x - x* (x* = x_e + f_d / k_e) and u the commanded normal force minus its equilibrium."""

    def __init__(self, m, b, ke, lam, T, M, g, c=0.0):
        self.m, self.b, self.ke = (check_positive("m", m), check_positive("b", b),
                                   check_positive("ke", ke))
        self.lam, self.T = check_positive("lam", lam), check_positive("T", T)
        self.M, self.g = check_positive("M", M), check_positive("g", g)
        self.c = check_positive("c", c, allow_zero=True)
        d = self.lam / self.T
        if abs(d - round(d)) > 1e-9 * max(1.0, d) or round(d) < 1:
            raise ConfigError("lam", lam, f"a whole multiple >= 1 of the period T = {T:g} s")
        self.d = int(round(d))
        A = np.zeros((3, 3))
        A[0, 1] = 1.0
        A[1, 0] = -self.ke / self.M
        A[1, 1] = -self.c / self.M
        A[1, 2] = 1.0 / self.M
        E = _expm(A * self.T)                 # zero-order hold of the held force u
        self._Phi, self._Gam = E[:2, :2], E[:2, 2]

    # indices of the history blocks
    def _iv(self, j):
        return 2 + (j - 1)

    def _iu(self, j):
        return 2 + self.d + (j - 1)

    def _io(self, j):
        return 2 + 2 * self.d + (j - 1)

    def _iy(self, j):
        return 2 + 3 * self.d + (j - 1)

    @property
    def size(self) -> int:
        return 2 + 4 * self.d

    def matrix(self, eta) -> np.ndarray:
        """s_{k+1} = P s_k."""
        n, d, I = self.size, self.d, np.eye(self.size)
        mh = self.g * self.M
        om = I[self._io(d)] - eta * self.ke / self.b * I[self._iy(d)]     # Omega_k
        V = (-self.ke * I[0] - self.b * I[1] + self.b * om) / self.m
        U = mh * V + I[self._iu(d)] - mh / (d * self.T) * (I[1] - I[self._iv(d)])
        P = np.zeros((n, n))
        P[0] = self._Phi[0, 0] * I[0] + self._Phi[0, 1] * I[1] + self._Gam[0] * U
        P[1] = self._Phi[1, 0] * I[0] + self._Phi[1, 1] * I[1] + self._Gam[1] * U
        for idx, new in ((self._iv, I[1]), (self._iu, U), (self._io, om), (self._iy, I[0])):
            for j in range(d, 1, -1):
                P[idx(j)] = I[idx(j - 1)]
            P[idx(1)] = new
        return P

    def growth(self, eta) -> float:
        """log of the spectral radius (< 0 stable)."""
        return float(np.log(np.max(np.abs(np.linalg.eigvals(self.matrix(eta))))))

    def rho(self, eta) -> float:
        return math.exp(self.growth(eta))

    def inner_growth(self) -> float:
        """The loop with Omega frozen (eta = 0, its states removed)."""
        keep = [i for i in range(self.size) if not 2 + 2 * self.d <= i < 2 + 3 * self.d]
        P = self.matrix(0.0)[np.ix_(keep, keep)]
        return float(np.log(np.max(np.abs(np.linalg.eigvals(P)))))

    def inner_stable(self) -> bool:
        return self.inner_growth() < 0.0

    def eta_star(self, eta_max: float = 100.0) -> float:
        """sup{eta' : stable for all 0 < eta < eta'}: geometric scan for the first unstable eta,
        then bisection on the growth. 0.0 when the inner loop (or the smallest eta) is unstable,
        inf when nothing up to ``eta_max`` is."""
        if not self.inner_stable():
            return 0.0
        prev = None
        for e in np.geomspace(ETA_RESOLUTION, eta_max, 121):
            if self.growth(e) >= 0.0:
                if prev is None:
                    return 0.0
                lo, hi = prev, float(e)
                for _ in range(80):
                    mid = 0.5 * (lo + hi)
                    if self.growth(mid) >= 0.0:
                        hi = mid
                    else:
                        lo = mid
                    if hi - lo <= 1e-12 * hi:
                        break
                return lo
            prev = float(e)
        return math.inf


def simulate_loop(loop: TdcImpedanceLoop, eta, n_samples, *, seed=0, substeps=None):
    """The loop in the time domain, in deviation coordinates (f_d = 0, x_e = 0): RK4 sub-steps of
    M x'' = u - k_e x - c x' with u held over each period; the impedance law, the Omega update and
    the TDC step written out at the samples (not the loop matrix); from a random initial state.
    Returns the growth rate per period measured over the second half of the run (log of the
    state norm, renormalised as it goes): < 0 converges, > 0 diverges."""
    L = loop
    if substeps is None:
        rate = math.sqrt(L.ke / L.M) + L.c / L.M
        substeps = max(4, int(math.ceil(rate * L.T / 0.05)))
    rng = np.random.default_rng(seed)
    s0 = rng.normal(0.0, 1e-3, 2 + 4 * L.d)
    s0[2 + L.d:2 + 2 * L.d] *= L.ke
    return float(_simulate_kernel(L.m, L.b, L.ke, L.M, L.g * L.M, L.c, L.T, L.d, float(eta),
                                  int(n_samples), int(substeps), s0))


@jit
def _simulate_kernel(m, b, ke, M, mh, c, T, d, eta, n, substeps, s0):
    x, v = s0[0], s0[1]
    vh = s0[2:2 + d].copy()          # ring buffers of the last d samples; slot k % d holds the
    uh = s0[2 + d:2 + 2 * d].copy()  # value of sample k - d until it is overwritten with k's
    oh = s0[2 + 2 * d:2 + 3 * d].copy()
    yh = s0[2 + 3 * d:2 + 4 * d].copy()
    h = T / substeps
    log_norm = 0.0
    half = 0.0
    for k in range(n):
        i = k % d
        f = ke * x
        om = oh[i] + eta * (0.0 - ke * yh[i]) / b               # (8.18), error of sample k-d
        V = (0.0 - f + b * (0.0 - v + om)) / m                  # (8.17)
        u = mh * V + uh[i] - mh * (v - vh[i]) / (d * T)         # TDC (8.42)
        vh[i], uh[i], oh[i], yh[i] = v, u, om, x
        for _ in range(substeps):
            k1x, k1v = v, (u - ke * x - c * v) / M
            x2, v2 = x + 0.5 * h * k1x, v + 0.5 * h * k1v
            k2x, k2v = v2, (u - ke * x2 - c * v2) / M
            x3, v3 = x + 0.5 * h * k2x, v + 0.5 * h * k2v
            k3x, k3v = v3, (u - ke * x3 - c * v3) / M
            x4, v4 = x + h * k3x, v + h * k3v
            k4x, k4v = v4, (u - ke * x4 - c * v4) / M
            x += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
            v += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        ss = x * x + (v * T) ** 2
        for j in range(d):
            ss += (vh[j] * T) ** 2 + (uh[j] / ke) ** 2 + (oh[j] * T) ** 2 + yh[j] * yh[j]
        s = math.sqrt(ss)
        if s > 1e100 or s < 1e-100:
            log_norm += math.log(s)
            x /= s
            v /= s
            for j in range(d):
                vh[j] /= s
                uh[j] /= s
                oh[j] /= s
                yh[j] /= s
            s = 1.0
        if k == n // 2:
            half = log_norm + math.log(s)
        if k == n - 1:
            return (log_norm + math.log(s) - half) / (n - 1 - n // 2)
    return 0.0


# -- the arm along the contact normal -----------------------------------------------------------------
def contact_dynamics(model_params, plant_params, q, n) -> tuple:
    """(M, g, c) of the arm at joint position ``q`` along the unit normal ``n``: the true inertia
    ``plant_params`` sees, the fraction of it the controller's ``model_params`` knows, and the
    joints' viscous friction (module docstring)."""
    from firmware_py.model import RobotModel

    mdl, plant = RobotModel(model_params), RobotModel(plant_params)
    J = mdl.jacobian(np.asarray(q, float))
    D = plant.inertia(q)
    Dh = mdl.inertia(q)
    n = np.asarray(n, float) / np.linalg.norm(n)
    Jinv_n = np.linalg.solve(J, n)
    M = 1.0 / float(n @ J @ np.linalg.solve(D, J.T @ n))
    g = float(n @ J @ np.linalg.solve(D, Dh @ Jinv_n))
    visc = np.asarray(plant_params.viscous, float)
    c = M * float(n @ J @ np.linalg.solve(D, visc * Jinv_n))
    return M, g, max(0.0, c)


def path_poses(model_params, points, n_max: int = 24) -> list:
    """Joint positions of (up to ``n_max``, evenly spaced) Cartesian ``points`` (inverse
    kinematics of the controller's model)."""
    from firmware_py.model import RobotModel

    mdl = RobotModel(model_params)
    pts = np.asarray(points, float)
    idx = np.unique(np.linspace(0, len(pts) - 1, min(n_max, len(pts))).round().astype(int))
    return [mdl.ik(pts[i]) for i in idx]


@dataclass
class LoopVerdict:
    stable: bool
    eta: float
    eta_star: float
    rho: float
    worst: dict
    reason: str
    params: dict = field(default_factory=dict)

    def as_dict(self):
        return asdict(self)


def check_loop_eta(m, b, ke, lam, eta, T, model_params, plant_params, points, n,
                   margin: float = 0.0) -> LoopVerdict:
    """The adaptation rate against the loop that runs at every pose of ``points`` (contact
    path, Cartesian, along normal ``n``): stable iff eta <= (1 - margin) min eta*."""
    eta = check_positive("eta", eta)
    worst = None
    for q in path_poses(model_params, points):
        M, g, c = contact_dynamics(model_params, plant_params, q, n)
        L = TdcImpedanceLoop(m, b, ke, lam, T, M, g, c)
        es = L.eta_star()
        if worst is None or es < worst["eta_star"]:
            worst = {"eta_star": es, "M": M, "g": g, "c": c, "q": [float(x) for x in q],
                     "rho": L.rho(eta), "inner_stable": L.inner_stable()}
    es = worst["eta_star"]
    params = {"m": m, "b": b, "ke": ke, "lam": lam, "T": T}
    if not worst["inner_stable"]:
        reason = (f"the TDC inner loop itself is unstable at T = {T:g} s (M = {worst['M']:.4g} kg "
                  f"along n, the model knows g = {worst['g']:.3g} of it): no eta is stable")
        ok = False
    else:
        ok = eta <= (1.0 - margin) * es
        reason = (f"eta = {eta:g} {'<=' if ok else '>'} {(1.0 - margin) * es:.6g} (the loop that "
                  f"runs: impedance + TDC inner loop + plant at T = {T:g} s; worst pose: M = "
                  f"{worst['M']:.4g} kg, g = {worst['g']:.3g}, rho = {worst['rho']:.6g})")
    return LoopVerdict(stable=bool(ok), eta=eta, eta_star=es, rho=worst["rho"], worst=worst,
                       reason=reason, params=params)


def require_loop_eta(m, b, ke, lam, eta, T, model_params, plant_params, points, n,
                     margin: float = 0.0) -> LoopVerdict:
    """:func:`check_loop_eta`, raising ConfigError('eta', ...) when it is not stable."""
    v = check_loop_eta(m, b, ke, lam, eta, T, model_params, plant_params, points, n, margin)
    if v.stable:
        return v
    if not v.worst["inner_stable"]:
        raise ConfigError("eta", eta, "no eta: " + v.reason)
    raise ConfigError("eta", eta, f"0 < eta < {(1.0 - margin) * v.eta_star:.6g} ({v.reason})")
