"""The true n-joint arm, integrated: hil/plant.py's method for any serial arm from a URDF.

RK4 on x = [q, qd] with the torque held over each control period (zero-order hold). The
dynamics are the n-joint kernels of :mod:`firmware_py.model.chain` on the *true* arm: the
nominal URDF model plus a payload (a point mass at the tip frame's origin) and friction per joint

    tau_f = Kc (tanh((qd + off) / w) - tanh(off / w)) + Kv qd

(``w`` = ``v_eps`` where the robot gives none: the smoothed Coulomb sign of hil/plant.py; the
Panda's identified sigmoid friction has its own w and offset). The nominal model the
controllers know has neither.

Sub-steps, as hil/plant.py: chosen per sub-step from the state at its start, halving from
``max_substep`` until no joint travels more than ``STEP_MOVE``, the Coulomb torque changes by
at most ``STEP_DTAU`` over the velocity range the step can reach, and the step is RK4-stable
for the local friction stiffness M^-1 S (S = diag of the friction slopes): its largest
eigenvalue is bounded by Gershgorin on S^1/2 M^-1 S^1/2 (rigorous, M^-1 from the Cholesky factor
the forward dynamics left behind). Never below ``period / substeps`` (the fixed scheme's
sub-step: a period costs at most that). ``substeps=N`` fixes N equal RK4 sub-steps instead.
Deterministic; allocation-free (one compiled call on an address table per ``advance``).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import chain
from firmware_py.rt import ptr

DEFAULT_V_EPS = 2e-3
DEFAULT_MAX_SUBSTEP = 2.5e-3   # s; 1 ms and 5 ms give the same E_p to 5 digits (docs)
STEP_STABILITY, STEP_DTAU, STEP_FAR, STEP_REACH, STEP_MOVE = 2.0, 0.25, 10.0, 1.5, 5e-3
# step-choice vector: h_min, h_max, stability, dtau, far, reach, move, count
SP_SIZE = 8


def with_payload(P: np.ndarray, mass: float) -> np.ndarray:
    """A copy of the packed arm ``P`` with a point mass ``mass`` (kg) at the tip frame's origin,
    added to the last body's inertia."""
    mass = check_positive("payload", mass, allow_zero=True)
    Q = np.array(P, float)
    n = int(Q[0])
    b = chain.HEAD + chain.BLOCK * (n - 1)
    p = Q[13:16]
    Q[b + 16] += mass
    Q[b + 17:b + 20] += mass * p
    Io = mass * (p @ p * np.eye(3) - np.outer(p, p))
    Q[b + 20:b + 26] += (Io[0, 0], Io[0, 1], Io[0, 2], Io[1, 1], Io[1, 2], Io[2, 2])
    return Q


def friction_table(n, coulomb=0.0, viscous=0.0, width=0.0, offset=0.0, v_eps=DEFAULT_V_EPS):
    """(n, 4) rows [Kc, Kv, w, off]; scalars apply to every joint; w = 0 -> v_eps."""
    F = np.zeros((n, 4))
    for k, (name, v) in enumerate((("coulomb", coulomb), ("viscous", viscous),
                                   ("width", width), ("offset", offset))):
        a = np.broadcast_to(np.asarray(v, float), (n,))
        if not np.all(np.isfinite(a)) or (k < 3 and np.any(a < 0)):
            raise ConfigError(f"friction.{name}", list(map(float, a)),
                              f"{n} finite numbers" + (" >= 0" if k < 3 else ""))
        F[:, k] = a
    F[F[:, 2] == 0.0, 2] = v_eps
    return F


def substeps_for(P, F, period: float, max_substep: float = 1e-4) -> int:
    """Fixed-scheme sub-steps per period: RK4-stable for the steepest friction slope against
    the smallest eigenvalue of M over a sample of configurations (and <= ``max_substep``)."""
    n = int(P[0])
    slope = float(np.max(F[:, 0] / F[:, 2] + F[:, 1]))
    if slope == 0.0:
        return max(1, math.ceil(period / max_substep - 1e-9))
    W, M = np.zeros((n, chain.WCOLS)), np.zeros((n, n))
    rng = np.random.default_rng(0)
    lam_min = math.inf
    for _ in range(64):
        chain.mass_matrix(P, rng.uniform(-math.pi, math.pi, n), W, M)
        lam_min = min(lam_min, float(np.linalg.eigvalsh(M)[0]))
    dt = min(max_substep, STEP_STABILITY / (slope / lam_min))
    return max(1, math.ceil(period / dt - 1e-9))


# -- kernels -------------------------------------------------------------------------------------
@jit
def accel(P, F, q, v, tau, W, M, h, out):
    """out <- qdd = M^-1 (tau - c - g - tau_f) of the true arm; M's lower triangle is left
    holding its Cholesky factor. Returns the smallest pivot."""
    n = int(P[0])
    chain.joint_transforms(P, q, W)
    for i in range(n):
        out[i] = 0.0
    chain.rnea_transformed(P, v, out, 1.0, W, h)
    for i in range(n):
        kc, kv, w, off = F[i, 0], F[i, 1], F[i, 2], F[i, 3]
        f = kv * v[i]
        if kc != 0.0:
            r = (v[i] + off) / w
            s = 1.0 if r > 20.0 else (-1.0 if r < -20.0 else math.tanh(r))
            f += kc * (s - math.tanh(off / w))
        h[i] = tau[i] - h[i] - f
    chain.crba_transformed(P, W, M)
    return chain.cholesky_solve(M, h, out)


@jit
def _stiffness_bound(F, v, a, h, L, S, sp):
    """(ok, lam): ok is False if a Coulomb torque can change by more than sp[3] within h; lam
    bounds the largest eigenvalue of M^-1 S (Gershgorin on S^1/2 M^-1 S^1/2; L: the Cholesky
    factor of M in its lower triangle; S (2, n) scratch, rows slopes and columns of M^-1)."""
    n = F.shape[0]
    ok = True
    any_slope = False
    for i in range(n):
        kc, kv, w, off = F[i, 0], F[i, 1], F[i, 2], F[i, 3]
        dv = sp[5] * abs(a[i]) * h
        m = abs(v[i] + off) - dv
        slope = 0.0
        if kc != 0.0 and m < sp[4] * w:
            if m > 0.0:
                tm = math.tanh(m / w)
                slope = kc * (1.0 - tm * tm) / w
            else:
                slope = kc / w
            if slope * dv > sp[3]:
                ok = False
        S[0, i] = slope + kv
        if S[0, i] > 0.0:
            any_slope = True
    if not any_slope:
        return ok, 0.0
    lam = 0.0
    for i in range(n):               # row i of M^-1: solve L L^T x = e_i
        for r in range(n):
            t = 1.0 if r == i else 0.0
            for k in range(r):
                t -= L[r, k] * S[1, k]
            S[1, r] = t / L[r, r]
        for r in range(n - 1, -1, -1):
            t = S[1, r]
            for k in range(r + 1, n):
                t -= L[k, r] * S[1, k]
            S[1, r] = t / L[r, r]
        row = 0.0
        si = math.sqrt(S[0, i])
        for j in range(n):
            row += si * math.sqrt(S[0, j]) * abs(S[1, j])
        if row > lam:
            lam = row
    return ok, lam


@jit
def step_limit(F, v, a, h, L, S, sp):
    """Longest sub-step <= h (halving, >= sp[0]) the state allows (module doc)."""
    h_min, c_stab, move = sp[0], sp[2], sp[6]
    n = F.shape[0]
    vmax = 0.0
    for i in range(n):
        if abs(v[i]) > vmax:
            vmax = abs(v[i])
    while h > h_min and vmax * h > move:
        h *= 0.5
    while h > h_min:
        ok, lam = _stiffness_bound(F, v, a, h, L, S, sp)
        if ok and lam * h <= c_stab:
            return h
        h *= 0.5
    return h_min


@jit
def _rk4_step(P, F, x, tau, dt, W, M, hh, B, first_done):
    """One RK4 step of x = [q, qd] under ``tau``; B (7, n) scratch rows qt, vt, a1..a4, spare.
    Stage 1 (a1 at x) is computed here unless ``first_done``."""
    n = int(P[0])
    q, v = x[0:n], x[n:2 * n]
    qt, vt, a1, a2, a3, a4 = B[0], B[1], B[2], B[3], B[4], B[5]
    if not first_done:
        accel(P, F, q, v, tau, W, M, hh, a1)
    c = 0.5 * dt
    for i in range(n):
        qt[i] = q[i] + c * v[i]
        vt[i] = v[i] + c * a1[i]
    accel(P, F, qt, vt, tau, W, M, hh, a2)
    for i in range(n):
        qt[i] = q[i] + c * vt[i]
        vt[i] = v[i] + c * a2[i]
    accel(P, F, qt, vt, tau, W, M, hh, a3)
    for i in range(n):
        qt[i] = q[i] + dt * vt[i]
        vt[i] = v[i] + dt * a3[i]
    accel(P, F, qt, vt, tau, W, M, hh, a4)
    for i in range(n):
        vi = v[i]
        k2 = vi + c * a1[i]
        k3 = vi + c * a2[i]
        k4 = vi + dt * a3[i]
        x[i] = q[i] + dt / 6.0 * (vi + 2.0 * k2 + 2.0 * k3 + k4)
        x[n + i] = vi + dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])


@jit
def rk4_fixed(P, F, x, tau_cmd, tau_ext, dt, n_sub, W, M, hh, B, S):
    """n_sub equal RK4 steps of dt (the reference scheme)."""
    n = int(P[0])
    tau = B[6]
    for i in range(n):
        tau[i] = tau_cmd[i] + tau_ext[i]
    for _ in range(n_sub):
        _rk4_step(P, F, x, tau, dt, W, M, hh, B, False)


@jit
def rk4_adaptive(P, F, x, tau_cmd, tau_ext, span, sp, W, M, hh, B, S):
    """Advance x over ``span`` under tau_cmd + tau_ext with sub-steps from :func:`step_limit`;
    adds the sub-steps taken to sp[7]."""
    n = int(P[0])
    tau = B[6]
    for i in range(n):
        tau[i] = tau_cmd[i] + tau_ext[i]
    t = 0.0
    while True:
        rest = span - t
        accel(P, F, x[0:n], x[n:2 * n], tau, W, M, hh, B[2])
        hmax = sp[1] if sp[1] < rest else rest
        h = step_limit(F, x[n:2 * n], B[2], hmax, M, S, sp)
        last = h >= rest
        if last:
            h = rest
        else:
            h = rest / math.ceil(rest / h - 1e-9)
        _rk4_step(P, F, x, tau, h, W, M, hh, B, True)
        sp[7] += 1.0
        if last:
            return
        t += h


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit(deps=(chain,))
    def _advance_at(addr, span):
        """:func:`rk4_adaptive` on an address table [n, P, F, x, tau_cmd, tau_ext, sp, W, M,
        hh, B, S]."""
        T = carray(ptr.i64p(addr), 12)
        n = T[0]
        rk4_adaptive(carray(ptr.f64p(T[1]), 16 + 27 * n), carray(ptr.f64p(T[2]), (n, 4)),
                     carray(ptr.f64p(T[3]), 2 * n), carray(ptr.f64p(T[4]), n),
                     carray(ptr.f64p(T[5]), n), span, carray(ptr.f64p(T[6]), 8),
                     carray(ptr.f64p(T[7]), (n, 61)), carray(ptr.f64p(T[8]), (n, n)),
                     carray(ptr.f64p(T[9]), n), carray(ptr.f64p(T[10]), (7, n)),
                     carray(ptr.f64p(T[11]), (2, n)))
else:
    _advance_at = None


class PlantN:
    """The true n-joint arm with a zero-order-hold torque input (the API of hil.plant.Plant:
    ``command``, ``advance``, ``q``, ``qd``, ``tau_cmd``, ``tau_ext``, ``t``, ``reset``).

    ``P``: the packed true arm (e.g. ``with_payload(arm.P, 3.0)``); ``friction``: the (n, 4)
    table of :func:`friction_table`."""

    def __init__(self, P, friction=None, period: float = 0.005, *, substeps: int | None = None,
                 q0=None, qd0=None, max_substep: float = DEFAULT_MAX_SUBSTEP):
        self.P = np.array(P, float)
        n = self.n = int(self.P[0])
        self.F = np.array(friction if friction is not None else friction_table(n), float)
        if self.F.shape != (n, 4):
            raise ConfigError("friction", self.F.shape, f"an ({n}, 4) table")
        self.period = check_positive("period", period)
        self.max_substep = check_positive("max_substep", max_substep)
        if substeps is not None and (int(substeps) != substeps or substeps < 1):
            raise ConfigError("substeps", substeps, "an integer >= 1, or None (adaptive)")
        self.adaptive = substeps is None
        self.substeps = int(substeps) if substeps else substeps_for(self.P, self.F, period)
        self._sp = np.array([self.period / self.substeps, max(self.period / self.substeps,
                             self.max_substep), STEP_STABILITY, STEP_DTAU, STEP_FAR, STEP_REACH,
                             STEP_MOVE, 0.0])
        self.x = np.zeros(2 * n)
        self.q, self.qd = self.x[:n], self.x[n:]
        self.tau_cmd, self.tau_ext = np.zeros(n), np.zeros(n)
        self._W, self._M, self._h = np.zeros((n, chain.WCOLS)), np.zeros((n, n)), np.zeros(n)
        self._B, self._S = np.zeros((7, n)), np.zeros((2, n))
        self.t = 0.0
        self._k = None
        if _advance_at is not None:
            tab = self._table = ptr.AddressTable(12)
            tab.put_int(0, n)
            for slot, a in enumerate((self.P, self.F, self.x, self.tau_cmd, self.tau_ext,
                                      self._sp, self._W, self._M, self._h, self._B, self._S), 1):
                tab.put(slot, a)
            self._addr = tab.address
            self._k = ptr.entry(_advance_at, self._addr, 0.1)
        self.reset(np.zeros(n) if q0 is None else q0, np.zeros(n) if qd0 is None else qd0)

    def reset(self, q0, qd0=None):
        self.q[:] = q0
        self.qd[:] = 0.0 if qd0 is None else qd0
        self.tau_cmd[:] = 0.0
        self.tau_ext[:] = 0.0
        self.t = 0.0
        self._sp[7] = 0.0

    def command(self, tau):
        self.tau_cmd[:] = tau

    def advance(self, dt: float | None = None):
        span = self.period if dt is None else float(dt)
        if self.adaptive:
            if self._k is not None:
                self._k(self._addr, span)
            else:
                rk4_adaptive(self.P, self.F, self.x, self.tau_cmd, self.tau_ext, span, self._sp,
                             self._W, self._M, self._h, self._B, self._S)
            self.t += span
        else:
            n_sub = max(1, math.ceil(span / (self.period / self.substeps) - 1e-9))
            rk4_fixed(self.P, self.F, self.x, self.tau_cmd, self.tau_ext, span / n_sub, n_sub,
                      self._W, self._M, self._h, self._B, self._S)
            self.t += span

    @property
    def substeps_taken(self) -> int:
        return int(self._sp[7])

    def energy(self) -> float:
        """Kinetic + potential energy (potential from the gravity vector, at the tip frames of
        every body: sum m g . c)."""
        n = self.n
        M = np.zeros((n, n))
        chain.mass_matrix(self.P, self.q, self._W, M)
        chain.world_poses(self.P, self._W)
        pot = 0.0
        g = self.P[1:4]
        for i in range(n):
            b = chain.HEAD + chain.BLOCK * i
            m, hvec = self.P[b + 16], self.P[b + 17:b + 20]
            R = self._W[i, 12:21].reshape(3, 3)
            c_world = self._W[i, 21:24] * m + R @ hvec
            pot -= g @ c_world
        return 0.5 * self.qd @ M @ self.qd + pot


def true_arm(arm, unc, uncertainty: bool = True):
    """(P, F) of the true plant of ``arm`` (a :class:`firmware_py.model.urdf.Arm`): the nominal
    URDF plus ``unc``'s payload and friction (a :class:`firmware_py.model.robots.Uncertainty`),
    or the nominal arm without friction (``uncertainty`` false). The world of ``nnctl simulate
    --robot`` (lab/simulate_n.py: ArmSetup.plant) and of the emulator (``--robot``/``--urdf``)."""
    n = arm.n
    if not uncertainty:
        return np.array(arm.P, float), friction_table(n)
    return (with_payload(arm.P, unc.payload),
            friction_table(n, unc.coulomb, unc.viscous, unc.width, unc.offset))
