"""The true robot, integrated: the emulator's physics and the offline simulation's.

Method (docs/model.md, "Plant"): classical RK4 on x = [q, qd] with ``substeps`` equal sub-steps
inside each control period; the torque is held constant over the period (zero-order hold, as a
drive's current loop holds its setpoint between SYNCs). Coulomb friction uses
sgn(qd) ~ tanh(qd / v_eps): below |qd| ~ v_eps the friction acts as a stiff viscous term
(slope Kc / v_eps), which makes a joint whose net torque is under Kc creep at ~1e-3 rad/s
instead of chattering through zero. The sub-step is chosen so that RK4 is stable for that
stiffness (dt * Kc / (v_eps * D_min) well inside RK4's stability interval, see
:func:`substeps_for`). Deterministic: the same inputs give the same bits.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import check_positive
from firmware_py.model import RobotModel, RobotParams
from firmware_py.model.dynamics import forward_dynamics_lumped
from firmware_py.model.kinematics import forward_kinematics, jacobian
from hil.environment import contact_force

DEFAULT_V_EPS = 2e-3        # rad/s: width of the smoothed Coulomb sign
DEFAULT_D11_FLOOR = 1e-3    # kg m^2: keeps joint 1 invertible at r = 0 (thesis I1 = 0)
MIN_EFFECTIVE_INERTIA = 0.2  # kg m^2: a lower bound of the eigenvalues of D on the workspace


def substeps_for(params: RobotParams, period: float, v_eps: float = DEFAULT_V_EPS,
                 max_substep: float = 1e-4) -> int:
    """Sub-steps per period: at most ``max_substep`` long and RK4-stable for the friction slope."""
    slope = max(params.coulomb) / v_eps + max(params.viscous)
    lam = slope / MIN_EFFECTIVE_INERTIA                 # fastest friction pole, 1/s
    dt = max_substep if lam == 0 else min(max_substep, 2.0 / lam)   # RK4 is stable to 2.78
    return max(1, math.ceil(period / dt - 1e-9))


@jit
def rk4_advance(th, p, x, tau, dt, n_sub, v_eps, d11_floor, w):
    """Advance x = [q(3), qd(3)] by n_sub RK4 steps of dt under constant torque ``tau``.

    ``w`` is a (6, 3) scratch array: rows q_tmp, qd_tmp, a1, a2, a3, a4.
    """
    qt, vt, a1, a2, a3, a4 = w[0], w[1], w[2], w[3], w[4], w[5]
    h2 = 0.5 * dt
    for _ in range(n_sub):
        q = x[0:3]
        v = x[3:6]
        forward_dynamics_lumped(th, p, q, v, tau, v_eps, d11_floor, a1)
        for i in range(3):
            qt[i] = q[i] + h2 * v[i]
            vt[i] = v[i] + h2 * a1[i]
        forward_dynamics_lumped(th, p, qt, vt, tau, v_eps, d11_floor, a2)
        # velocities at the stages: k1 = v, k2 = v + h2 a1, k3 = v + h2 a2, k4 = v + dt a3
        for i in range(3):
            qt[i] = q[i] + h2 * (v[i] + h2 * a1[i])
            vt[i] = v[i] + h2 * a2[i]
        forward_dynamics_lumped(th, p, qt, vt, tau, v_eps, d11_floor, a3)
        for i in range(3):
            qt[i] = q[i] + dt * (v[i] + h2 * a2[i])
            vt[i] = v[i] + dt * a3[i]
        forward_dynamics_lumped(th, p, qt, vt, tau, v_eps, d11_floor, a4)
        for i in range(3):
            vi = v[i]
            k2 = vi + h2 * a1[i]
            k3 = vi + h2 * a2[i]
            k4 = vi + dt * a3[i]
            x[i] = q[i] + dt / 6.0 * (vi + 2.0 * k2 + 2.0 * k3 + k4)
            x[3 + i] = vi + dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])


@jit
def _contact_torque(p, env, q, qd, tau, cw, out):
    """out <- tau - J^T F_e(q, qd): the command plus the environment's reaction on the tool.

    ``cw`` (6, 3) scratch: rows 0-2 hold x, xd, F_e; rows 3-5 the Jacobian."""
    forward_kinematics(p, q, cw[0])
    J = cw[3:6]
    jacobian(p, q, J)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            acc += J[i, j] * qd[j]
        cw[1, i] = acc
    contact_force(env, cw[0], cw[1], cw[2])
    for j in range(3):
        acc = 0.0
        for i in range(3):
            acc += J[i, j] * cw[2, i]
        out[j] = tau[j] - acc


@jit
def rk4_advance_contact(th, p, x, tau, dt, n_sub, v_eps, d11_floor, w, env, cw, tt):
    """:func:`rk4_advance` with the contact force of ``env`` evaluated at every RK4 stage.

    ``cw`` (6, 3) and ``tt`` (3,) are scratch. The command ``tau`` is held; the contact torque
    -J^T F_e(q, qd) follows the state inside the interval, so stiff contact stays integrable.
    """
    qt, vt, a1, a2, a3, a4 = w[0], w[1], w[2], w[3], w[4], w[5]
    h2 = 0.5 * dt
    for _ in range(n_sub):
        q = x[0:3]
        v = x[3:6]
        _contact_torque(p, env, q, v, tau, cw, tt)
        forward_dynamics_lumped(th, p, q, v, tt, v_eps, d11_floor, a1)
        for i in range(3):
            qt[i] = q[i] + h2 * v[i]
            vt[i] = v[i] + h2 * a1[i]
        _contact_torque(p, env, qt, vt, tau, cw, tt)
        forward_dynamics_lumped(th, p, qt, vt, tt, v_eps, d11_floor, a2)
        for i in range(3):
            qt[i] = q[i] + h2 * (v[i] + h2 * a1[i])
            vt[i] = v[i] + h2 * a2[i]
        _contact_torque(p, env, qt, vt, tau, cw, tt)
        forward_dynamics_lumped(th, p, qt, vt, tt, v_eps, d11_floor, a3)
        for i in range(3):
            qt[i] = q[i] + dt * (v[i] + h2 * a2[i])
            vt[i] = v[i] + dt * a3[i]
        _contact_torque(p, env, qt, vt, tau, cw, tt)
        forward_dynamics_lumped(th, p, qt, vt, tt, v_eps, d11_floor, a4)
        for i in range(3):
            vi = v[i]
            k2 = vi + h2 * a1[i]
            k3 = vi + h2 * a2[i]
            k4 = vi + dt * a3[i]
            x[i] = q[i] + dt / 6.0 * (vi + 2.0 * k2 + 2.0 * k3 + k4)
            x[3 + i] = vi + dt / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i])


class Plant:
    """The true robot with a zero-order-hold torque input.

    ``command(tau)`` sets the torque held from now on; ``advance(dt)`` integrates. ``tau_ext``
    (joint torques from contact, written by an environment model) is added to the command.
    ``contact``: an optional :class:`hil.environment.Environment`; its contact force is then
    evaluated inside every RK4 stage (tau += -J^T F_e(q, qd)), its stiffness is set by
    ``contact.prepare(t)`` at the start of each interval, and after each ``advance``
    ``f_contact`` (3,) holds the force the tool exerts on the environment and ``fe`` its
    magnitude along the surface normal.
    """

    def __init__(self, params: RobotParams, period: float = 0.005, *, substeps: int | None = None,
                 v_eps: float = DEFAULT_V_EPS, d11_floor: float = DEFAULT_D11_FLOOR,
                 q0=(0.0, 0.0, 0.0), qd0=(0.0, 0.0, 0.0), contact=None):
        self.model = RobotModel(params)
        self.contact = contact
        self.f_contact = np.zeros(3)
        self.fe = 0.0
        self._cw = np.zeros((6, 3))
        self._tt = np.zeros(3)
        self.period = check_positive("period", period)
        self.v_eps = check_positive("v_eps", v_eps)
        self.d11_floor = float(d11_floor)
        self.substeps = int(substeps) if substeps else substeps_for(params, period, v_eps)
        self.x = np.zeros(6)
        self.tau_cmd = np.zeros(3)
        self.tau_ext = np.zeros(3)
        self._tau = np.zeros(3)
        self._work = np.zeros((6, 3))
        self.q = self.x[0:3]      # views: stable objects, no per-step slicing
        self.qd = self.x[3:6]
        self.t = 0.0
        self.reset(q0, qd0)

    def reset(self, q0, qd0=(0.0, 0.0, 0.0)):
        self.x[0:3] = q0
        self.x[3:6] = qd0
        self.tau_cmd[:] = 0.0
        self.tau_ext[:] = 0.0
        self.t = 0.0
        if getattr(self, "contact", None) is not None:
            self.contact.prepare(0.0)
            self.update_contact()

    def command(self, tau):
        self.tau_cmd[:] = tau

    def advance(self, dt: float | None = None):
        """Integrate over ``dt`` (default: one period) with the held torque."""
        if dt is None or dt == self.period:
            n, h = self.substeps, self.period / self.substeps
        else:
            n = max(1, math.ceil(dt / (self.period / self.substeps) - 1e-9))
            h = dt / n
        np.add(self.tau_cmd, self.tau_ext, out=self._tau)
        if self.contact is None:
            rk4_advance(self.model.theta, self.model.p, self.x, self._tau, h, n, self.v_eps,
                        self.d11_floor, self._work)
        else:
            self.contact.prepare(self.t)
            rk4_advance_contact(self.model.theta, self.model.p, self.x, self._tau, h, n,
                                self.v_eps, self.d11_floor, self._work, self.contact.params,
                                self._cw, self._tt)
        self.t += h * n
        if self.contact is not None:
            self.update_contact()

    def update_contact(self):
        """f_contact, fe <- the contact force at the current state (stiffness last prepared)."""
        cw = self._cw
        forward_kinematics(self.model.p, self.q, cw[0])
        jacobian(self.model.p, self.q, cw[3:6])
        cw[1] = cw[3:6] @ self.qd
        self.fe = float(contact_force(self.contact.params, cw[0], cw[1], self.f_contact)[0])

    def energy(self) -> float:
        return self.model.kinetic_energy(self.q, self.qd) + self.model.potential_energy(self.q)
