"""The true robot, integrated: the emulator's physics and the offline simulation's.

Method (docs/model.md, "Plant"): classical RK4 on x = [q, qd] inside each control period, the
torque held constant over the period (zero-order hold, as a drive's current loop holds its
setpoint between SYNCs). Coulomb friction uses sgn(qd) ~ tanh(qd / v_eps): below |qd| ~ v_eps
the friction acts as a stiff viscous term (slope Kc / v_eps), which makes a joint whose net
torque is under Kc creep at ~1e-3 rad/s instead of chattering through zero.

That slope is the only stiff thing in the arm, and only while a joint is inside the band. So the
sub-step is chosen per sub-step (:func:`step_limit`), from the state at its start:

* at most ``max_substep`` (1 ms) while every joint stays far from zero velocity, and short
  enough that no joint travels more than ``STEP_MOVE`` in one sub-step (fast transients);
* short enough that the Coulomb torque changes by at most ``STEP_DTAU`` over the step on the
  velocity range the step can reach (a joint crossing zero is resolved);
* RK4-stable for the local friction stiffness D^-1 (Kc sech^2(qd / v_eps) / v_eps + Kv),
  computed from the actual inertia, on that same velocity range;
* in contact or about to touch (:func:`rk4_adaptive_contact`): the fine sub-step;
* never below the fixed scheme's sub-step (:func:`substeps_for`), so a period costs at most
  what the fixed scheme costs.

``Plant(..., substeps=N)`` keeps the fixed scheme: N equal RK4 sub-steps per period (the fine
reference the accuracy tests integrate with). Deterministic: the same inputs give the same bits.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import RobotModel, RobotParams
from firmware_py.model.dynamics import terms_at
from firmware_py.model.kinematics import forward_kinematics, jacobian
from firmware_py.rt import ptr
from hil.environment import contact_force

DEFAULT_V_EPS = 2e-3        # rad/s: width of the smoothed Coulomb sign
DEFAULT_D11_FLOOR = 1e-3    # kg m^2: keeps joint 1 invertible at r = 0 (thesis I1 = 0)
MIN_EFFECTIVE_INERTIA = 0.2  # kg m^2: a lower bound of the eigenvalues of D on the workspace
DEFAULT_MAX_SUBSTEP = 1e-3  # s: longest adaptive sub-step

# step-choice constants, packed for the kernels (kernels take no globals, see _jit.py)
S_HMIN, S_HMAX, S_STAB, S_DTAU, S_FAR, S_REACH, S_GAP, S_MOVE, S_COUNT, S_SIZE = range(10)
STEP_STABILITY = 2.0    # lambda h, inside RK4's real stability interval (2.785)
STEP_DTAU = 0.25        # N m: largest change of a Coulomb torque over one sub-step
STEP_FAR = 10.0         # |qd| / v_eps beyond which tanh is flat (sech^2(10) = 8e-9)
STEP_REACH = 1.5        # the velocity range a step can reach: |qd| +- REACH |qdd| h
STEP_GAP = 1e-4         # m: a tool this close to the surface is treated as in contact
STEP_MOVE = 5e-3        # rad: largest joint travel per sub-step (Coriolis / trig accuracy)


def substeps_for(params: RobotParams, period: float, v_eps: float = DEFAULT_V_EPS,
                 max_substep: float = 1e-4) -> int:
    """Fixed-scheme sub-steps per period: at most ``max_substep`` long and RK4-stable for the
    friction slope anywhere on the workspace; the adaptive scheme's shortest sub-step."""
    slope = max(params.coulomb) / v_eps + max(params.viscous)
    lam = slope / MIN_EFFECTIVE_INERTIA                 # fastest friction pole, 1/s
    dt = max_substep if lam == 0 else min(max_substep, 2.0 / lam)   # RK4 is stable to 2.78
    return max(1, math.ceil(period / dt - 1e-9))


def step_params(h_min: float, h_max: float) -> np.ndarray:
    """The kernels' step-choice vector (indices S_*; the kernels use the numbers literally)."""
    sp = np.zeros(S_SIZE)
    sp[S_HMIN], sp[S_HMAX] = h_min, max(h_min, h_max)
    sp[S_STAB], sp[S_DTAU], sp[S_FAR], sp[S_REACH] = STEP_STABILITY, STEP_DTAU, STEP_FAR, STEP_REACH
    sp[S_GAP], sp[S_MOVE] = STEP_GAP, STEP_MOVE
    return sp


# -- dynamics ------------------------------------------------------------------------------------
@jit
def _coulomb_sign(w, v_eps):
    """tanh(w / v_eps); beyond 20 it is +-1 to the last bit, so skip the call."""
    r = w / v_eps
    if r > 20.0:
        return 1.0
    if r < -20.0:
        return -1.0
    return math.tanh(r)


@jit
def accel(th, p, q, qd, tau, v_eps, d11_floor, out):
    """out <- qdd = D^-1 (tau - h - tau_f): :func:`forward_dynamics_lumped` (the same formulas,
    :func:`~firmware_py.model.dynamics.terms_at`; equal to ~1e-15) with 4 trig calls instead of 7
    (q2 + q3 and 2 q2 + q3 by angle sums), the cost of the plant's inner loop. Returns the
    floored (D11, D22, D23, D33) for the step choice."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    s3, c3 = math.sin(q[2]), math.cos(q[2])
    s23 = s2 * c3 + c2 * s3
    c23 = c2 * c3 - s2 * s3
    s223 = s2 * c23 + c2 * s23
    d11, d22, d23, d33, h1, h2, h3 = terms_at(th, s2, c2, s3, c3, s23, c23, s223, qd)
    if d11 < d11_floor:
        d11 = d11_floor
    w1, w2, w3 = qd[0], qd[1], qd[2]
    r1 = tau[0] - h1 - (p[9] * _coulomb_sign(w1, v_eps) + p[12] * w1)
    r2 = tau[1] - h2 - (p[10] * _coulomb_sign(w2, v_eps) + p[13] * w2)
    r3 = tau[2] - h3 - (p[11] * _coulomb_sign(w3, v_eps) + p[14] * w3)
    out[0] = r1 / d11
    det = d22 * d33 - d23 * d23
    out[1] = (d33 * r2 - d23 * r3) / det
    out[2] = (d22 * r3 - d23 * r2) / det
    return d11, d22, d23, d33


# -- step choice ---------------------------------------------------------------------------------
@jit
def step_limit(p, v, a, h, v_eps, d11, d22, d23, d33, sp):
    """Longest sub-step <= h (halving) the friction allows from velocity v, acceleration a.

    Over the step joint i can reach |qd_i| >= m_i = |v_i| - REACH |a_i| h, where the Coulomb
    slope is at most s_i = Kc sech^2(m_i / v_eps) / v_eps: the torque change s_i |dv| must stay
    under DTAU and the stiffness D^-1 diag(s + Kv) inside RK4's stability interval."""
    h_min, c_stab, dtau_max, far, reach, move = sp[0], sp[2], sp[3], sp[4], sp[5], sp[7]
    det = d22 * d33 - d23 * d23
    band = far * v_eps
    vmax = max(abs(v[0]), abs(v[1]), abs(v[2]))
    while h > h_min and vmax * h > move:
        h *= 0.5
    while h > h_min:
        ok = True
        phi0 = phi1 = phi2 = 0.0    # largest friction slope d tau_f / d qd on the reach
        for i in range(3):
            kc = p[9 + i]
            dv = reach * abs(a[i]) * h
            m = abs(v[i]) - dv
            slope = 0.0
            if kc != 0.0 and m < band:
                if m > 0.0:
                    tm = math.tanh(m / v_eps)
                    slope = kc * (1.0 - tm * tm) / v_eps
                else:
                    slope = kc / v_eps
                if slope * dv > dtau_max:
                    ok = False
            slope += p[12 + i]
            if i == 0:
                phi0 = slope
            elif i == 1:
                phi1 = slope
            else:
                phi2 = slope
        if ok:
            # largest eigenvalue of D^-1 diag(phi): joint 1 alone, joints 2-3 a 2x2 pencil
            lam = phi0 / d11
            tr = phi1 * d33 + phi2 * d22
            disc = tr * tr - 4.0 * det * phi1 * phi2
            lam23 = (tr + math.sqrt(disc if disc > 0.0 else 0.0)) / (2.0 * det)
            if lam23 > lam:
                lam = lam23
            if lam * h <= c_stab:
                return h
        h *= 0.5
    return h_min


@jit
def contact_step_limit(cw, pen, h, sp):
    """h, or the fine sub-step once the tool can reach the surface within h.

    ``cw`` holds the stage-1 contact scratch (row 1: tip velocity), ``pen`` the penetration.
    Contact keeps the fixed scheme's sub-step: the onset of contact is a kink in the force,
    and the impact figures (overshoot) are sensitive to it (measured: 1 ms sub-steps in
    contact moved a fig-7.29 overshoot from 34.1 % to 55.9 %, see docs/model.md)."""
    h_min, reach, gap = sp[0], sp[5], sp[6]
    speed = math.sqrt(cw[1, 0] * cw[1, 0] + cw[1, 1] * cw[1, 1] + cw[1, 2] * cw[1, 2])
    if pen + reach * speed * h + gap <= 0.0:
        return h
    return h if h < h_min else h_min


# -- free motion -----------------------------------------------------------------------------------
@jit
def _rk4_stage(q, v, vprev, a, c, qt, vt):
    """The state of the next RK4 stage: qt <- q + c vprev, vt <- v + c a (vprev: the previous
    stage's velocity, v for stage 2, i.e. vt itself, read before it is overwritten)."""
    for i in range(3):
        qt[i] = q[i] + c * vprev[i]
        vt[i] = v[i] + c * a[i]


@jit
def _rk4_update(x, dt, a1, a2, a3, a4):
    """x <- x + dt/6 (k1 + 2 k2 + 2 k3 + k4), the stage velocities rebuilt from v and a1-a3."""
    h2 = 0.5 * dt
    for i in range(3):
        qi = x[i]
        vi = x[3 + i]
        k2 = vi + h2 * a1[i]
        k3 = vi + h2 * a2[i]
        k4 = vi + dt * a3[i]
        x[i] = qi + dt / 6.0 * (vi + 2.0 * k2 + 2.0 * k3 + k4)
        x[3 + i] = vi + dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])


@jit
def _rk4_finish(th, p, x, tau, dt, v_eps, d11_floor, w):
    """Stages 2-4 and the update of one RK4 step; stage 1 (qdd at x) is already in w[2]."""
    qt, vt, a1, a2, a3, a4 = w[0], w[1], w[2], w[3], w[4], w[5]
    h2 = 0.5 * dt
    q = x[0:3]
    v = x[3:6]
    # velocities at the stages: k1 = v, k2 = v + h2 a1, k3 = v + h2 a2, k4 = v + dt a3
    _rk4_stage(q, v, v, a1, h2, qt, vt)
    accel(th, p, qt, vt, tau, v_eps, d11_floor, a2)
    _rk4_stage(q, v, vt, a2, h2, qt, vt)
    accel(th, p, qt, vt, tau, v_eps, d11_floor, a3)
    _rk4_stage(q, v, vt, a3, dt, qt, vt)
    accel(th, p, qt, vt, tau, v_eps, d11_floor, a4)
    _rk4_update(x, dt, a1, a2, a3, a4)


@jit
def rk4_advance(th, p, x, tau, dt, n_sub, v_eps, d11_floor, w):
    """Advance x = [q(3), qd(3)] by n_sub RK4 steps of dt under constant torque ``tau``.

    ``w`` is a (6, 3) scratch array: rows q_tmp, qd_tmp, a1, a2, a3, a4.
    """
    for _ in range(n_sub):
        accel(th, p, x[0:3], x[3:6], tau, v_eps, d11_floor, w[2])
        _rk4_finish(th, p, x, tau, dt, v_eps, d11_floor, w)


@jit
def rk4_adaptive(th, p, x, tau_cmd, tau_ext, span, v_eps, d11_floor, sp, w):
    """Advance x over ``span`` seconds under tau_cmd + tau_ext, sub-steps from :func:`step_limit`.

    The remainder of the interval is split into equal sub-steps of at most the allowed length,
    so no sliver step is left at the end. Adds the sub-steps taken to sp[S_COUNT] (a float in
    the parameter vector: returning a count would create a Python int per call). ``w`` is
    (7, 3): the rows of :func:`rk4_advance` and the held torque."""
    tau = w[6]
    for i in range(3):
        tau[i] = tau_cmd[i] + tau_ext[i]
    h_max = sp[1]
    t = 0.0
    while True:
        rest = span - t
        q = x[0:3]
        v = x[3:6]
        d11, d22, d23, d33 = accel(th, p, q, v, tau, v_eps, d11_floor, w[2])
        h = step_limit(p, v, w[2], h_max if h_max < rest else rest, v_eps, d11, d22, d23, d33,
                       sp)
        last = h >= rest
        if last:
            h = rest
        else:
            h = rest / math.ceil(rest / h - 1e-9)
        _rk4_finish(th, p, x, tau, h, v_eps, d11_floor, w)
        sp[8] += 1.0
        if last:
            return
        t += h


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit
    def _advance_at(addr, span, v_eps, d11_floor):
        """:func:`rk4_adaptive` on the arrays of an address table [theta(6), p(15), x(6),
        tau_cmd(3), tau_ext(3), sp(S_SIZE = 10), w(7, 3)]: one compiled call without the
        dispatcher's unboxing (~2 us of a ~5 us period) or a MemInfo per array (rt/ptr.py)."""
        P = carray(ptr.i64p(addr), 7)
        rk4_adaptive(carray(ptr.f64p(P[0]), 6), carray(ptr.f64p(P[1]), 15),
                     carray(ptr.f64p(P[2]), 6), carray(ptr.f64p(P[3]), 3),
                     carray(ptr.f64p(P[4]), 3), span, v_eps, d11_floor,
                     carray(ptr.f64p(P[5]), 10), carray(ptr.f64p(P[6]), (7, 3)))
else:
    _advance_at = None


# -- contact ---------------------------------------------------------------------------------------
@jit
def _contact_torque(p, env, q, qd, tau, cw, out):
    """out <- tau - J^T F_e(q, qd): the command plus the environment's reaction on the tool.

    ``cw`` (6, 3) scratch: rows 0-2 hold x, xd, F_e; rows 3-5 the Jacobian. Returns the
    penetration."""
    forward_kinematics(p, q, cw[0])
    J = cw[3:6]
    jacobian(p, q, J)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += J[i, j] * qd[j]
        cw[1, i] = acc
    _, pen = contact_force(env, cw[0], cw[1], cw[2])
    for j in range(3):
        acc = 0.0
        for i in range(3):
            acc += J[i, j] * cw[2, i]
        out[j] = tau[j] - acc
    return pen


@jit
def _rk4_finish_contact(th, p, x, tau, dt, v_eps, d11_floor, w, env, cw, tt):
    """:func:`_rk4_finish` with the contact torque at stages 2-4 (twin kernels: one with a
    contact branch per stage was 40 % slower on free motion)."""
    qt, vt, a1, a2, a3, a4 = w[0], w[1], w[2], w[3], w[4], w[5]
    h2 = 0.5 * dt
    q = x[0:3]
    v = x[3:6]
    _rk4_stage(q, v, v, a1, h2, qt, vt)
    _contact_torque(p, env, qt, vt, tau, cw, tt)
    accel(th, p, qt, vt, tt, v_eps, d11_floor, a2)
    _rk4_stage(q, v, vt, a2, h2, qt, vt)
    _contact_torque(p, env, qt, vt, tau, cw, tt)
    accel(th, p, qt, vt, tt, v_eps, d11_floor, a3)
    _rk4_stage(q, v, vt, a3, dt, qt, vt)
    _contact_torque(p, env, qt, vt, tau, cw, tt)
    accel(th, p, qt, vt, tt, v_eps, d11_floor, a4)
    _rk4_update(x, dt, a1, a2, a3, a4)


@jit
def rk4_advance_contact(th, p, x, tau, dt, n_sub, v_eps, d11_floor, w, env, cw, tt):
    """:func:`rk4_advance` with the contact force of ``env`` evaluated at every RK4 stage.

    ``cw`` (6, 3) and ``tt`` (3,) are scratch. The command ``tau`` is held; the contact torque
    -J^T F_e(q, qd) follows the state inside the interval, so stiff contact stays integrable.
    """
    for _ in range(n_sub):
        _contact_torque(p, env, x[0:3], x[3:6], tau, cw, tt)
        accel(th, p, x[0:3], x[3:6], tt, v_eps, d11_floor, w[2])
        _rk4_finish_contact(th, p, x, tau, dt, v_eps, d11_floor, w, env, cw, tt)


@jit
def rk4_adaptive_contact(th, p, x, tau_cmd, tau_ext, span, v_eps, d11_floor, sp, w, env, cw, tt):
    """:func:`rk4_adaptive` with the contact force inside every stage and the sub-step also
    limited by :func:`contact_step_limit`. Away from the surface it takes the same sub-steps and
    gives the same bits as :func:`rk4_adaptive`."""
    tau = w[6]
    for i in range(3):
        tau[i] = tau_cmd[i] + tau_ext[i]
    h_max = sp[1]
    t = 0.0
    while True:
        rest = span - t
        q = x[0:3]
        v = x[3:6]
        pen = _contact_torque(p, env, q, v, tau, cw, tt)
        d11, d22, d23, d33 = accel(th, p, q, v, tt, v_eps, d11_floor, w[2])
        h = step_limit(p, v, w[2], h_max if h_max < rest else rest, v_eps, d11, d22, d23, d33,
                       sp)
        h = contact_step_limit(cw, pen, h, sp)
        last = h >= rest
        if last:
            h = rest
        else:
            h = rest / math.ceil(rest / h - 1e-9)
        _rk4_finish_contact(th, p, x, tau, h, v_eps, d11_floor, w, env, cw, tt)
        sp[8] += 1.0
        if last:
            return
        t += h


class Plant:
    """The true robot with a zero-order-hold torque input.

    ``command(tau)`` sets the torque held from now on; ``advance(dt)`` integrates. ``tau_ext``
    (joint torques from contact, written by an environment model) is added to the command.
    ``contact``: an optional :class:`hil.environment.Environment`; its contact force is then
    evaluated inside every RK4 stage (tau += -J^T F_e(q, qd)), its stiffness is set by
    ``contact.prepare(t)`` at the start of each interval, and after each ``advance``
    ``f_contact`` (3,) holds the force the tool exerts on the environment and ``fe`` its
    magnitude along the surface normal.

    Sub-steps: adaptive by default (module doc), between ``period / substeps_for(...)`` and
    ``max_substep``; ``substeps=N`` fixes N equal sub-steps per period instead. ``substeps`` is
    then the fixed count, else the finest count per period; ``substeps_taken`` counts the
    adaptive sub-steps integrated since the last reset.
    """

    def __init__(self, params: RobotParams, period: float = 0.005, *, substeps: int | None = None,
                 v_eps: float = DEFAULT_V_EPS, d11_floor: float = DEFAULT_D11_FLOOR,
                 q0=(0.0, 0.0, 0.0), qd0=(0.0, 0.0, 0.0), contact=None,
                 max_substep: float = DEFAULT_MAX_SUBSTEP):
        self.model = RobotModel(params)
        # writable copies: the pointer kernel's address table takes no read-only array
        self._th, self._p = np.array(self.model.theta), np.array(self.model.p)
        self.contact = contact
        self.f_contact = np.zeros(3)
        self.fe = 0.0
        self._cw = np.zeros((6, 3))
        self._tt = np.zeros(3)
        self.period = check_positive("period", period)
        self.v_eps = check_positive("v_eps", v_eps)
        self.d11_floor = float(d11_floor)
        if substeps is not None and (int(substeps) != substeps or substeps < 1):
            raise ConfigError("substeps", substeps, "an integer >= 1, or None (adaptive)")
        self.adaptive = substeps is None
        self.substeps = int(substeps) if substeps else substeps_for(params, period, v_eps)
        self.max_substep = check_positive("max_substep", max_substep)
        self._sp = step_params(self.period / self.substeps, self.max_substep)
        self.x = np.zeros(6)
        self.tau_cmd = np.zeros(3)
        self.tau_ext = np.zeros(3)
        self._tau = np.zeros(3)
        self._work = np.zeros((7, 3))
        self.q = self.x[0:3]      # views: stable objects, no per-step slicing
        self.qd = self.x[3:6]
        self.t = 0.0
        self._k = None            # free-motion kernel through an address table (rt/ptr.py)
        if _advance_at is not None and contact is None and self._p.shape == (15,):
            tab = self._table = ptr.AddressTable(7)
            for slot, a in enumerate((self._th, self._p, self.x, self.tau_cmd, self.tau_ext,
                                      self._sp, self._work)):
                tab.put(slot, a)
            self._addr = tab.address
            self._k = ptr.entry(_advance_at, self._addr, 0.1, 0.1, 0.1)
        self.reset(q0, qd0)

    def reset(self, q0, qd0=(0.0, 0.0, 0.0)):
        self.x[0:3] = q0
        self.x[3:6] = qd0
        self.tau_cmd[:] = 0.0
        self.tau_ext[:] = 0.0
        self.t = 0.0
        self._sp[S_COUNT] = 0.0
        if getattr(self, "contact", None) is not None:
            self.contact.prepare(0.0)
            self.update_contact()

    def command(self, tau):
        self.tau_cmd[:] = tau

    def advance(self, dt: float | None = None):
        """Integrate over ``dt`` (default: one period) with the held torque."""
        span = self.period if dt is None else float(dt)
        if self.contact is not None:
            self.contact.prepare(self.t)
        if self.adaptive:       # the kernel adds tau_ext (a ufunc call costs ~0.5 us)
            if self.contact is None and self._k is not None:
                self._k(self._addr, span, self.v_eps, self.d11_floor)
            elif self.contact is None:
                rk4_adaptive(self._th, self._p, self.x, self.tau_cmd, self.tau_ext, span,
                             self.v_eps, self.d11_floor, self._sp, self._work)
            else:
                rk4_adaptive_contact(self._th, self._p, self.x, self.tau_cmd, self.tau_ext,
                                     span, self.v_eps, self.d11_floor, self._sp, self._work,
                                     self.contact.params, self._cw, self._tt)
            self.t += span
        else:
            np.add(self.tau_cmd, self.tau_ext, out=self._tau)
            if dt is None or dt == self.period:
                n, h = self.substeps, self.period / self.substeps
            else:
                n = max(1, math.ceil(dt / (self.period / self.substeps) - 1e-9))
                h = dt / n
            if self.contact is None:
                rk4_advance(self.model.theta, self.model.p, self.x, self._tau, h, n, self.v_eps,
                            self.d11_floor, self._work)
            else:
                rk4_advance_contact(self.model.theta, self.model.p, self.x, self._tau, h, n,
                                    self.v_eps, self.d11_floor, self._work, self.contact.params,
                                    self._cw, self._tt)
            self.t += h * n
        if self.contact is not None:
            self.update_contact()

    @property
    def substeps_taken(self) -> int:
        """Adaptive sub-steps integrated since the last reset (0 for the fixed scheme, whose
        count is ``substeps`` per period)."""
        return int(self._sp[S_COUNT])

    def update_contact(self):
        """f_contact, fe <- the contact force at the current state (stiffness last prepared)."""
        cw = self._cw
        forward_kinematics(self.model.p, self.q, cw[0])
        jacobian(self.model.p, self.q, cw[3:6])
        cw[1] = cw[3:6] @ self.qd
        self.fe = float(contact_force(self.contact.params, cw[0], cw[1], self.f_contact)[0])

    def energy(self) -> float:
        return self.model.kinetic_energy(self.q, self.qd) + self.model.potential_energy(self.q)
