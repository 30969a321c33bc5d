"""Task-space base of every Cartesian and force controller (Ch. 6.2-6.3, 7, 8.2).

Per cycle: X = FK(q), Xdot = J qdot, J, Jdot, and the measured mean acceleration
Xdd_m = (Xdot(t) - Xdot(t-T)) / T. The Cartesian law produces a task acceleration V (the servo
input U of (6.5)-(6.6)); :meth:`CartesianController.torque` maps it to joints:

* ``inner="ct"``: computed torque in Cartesian space, F = D*^ V + h*^ (6.5) with
  D* = J^-T D J^-1 and h* = J^-T h - D* Jdot J^-1 Xdot (6.4), sent as tau = J^T F (6.3). We use
  the identical joint form tau = D^ J^-1 (V - Jdot qdot) + h^, which needs no J^-T. A force
  feedforward F_e (7.8, 7.15) adds J^T F_e; a force-level term Phi_f adds J^T Phi_f.
* ``inner="tdc"``: the time-delay robust inner loop (8.35-8.42),
  tau = D^ J^-1 (V - Jdot qdot) + tau(t - lam) - D^ qdd(t - lam), qdd(t - lam) the mean
  acceleration over the last period; tau(t - lam), qdot(t - lam) kept in ring buffers.

Singularities (J singular where q3 = 0, arm stretched, or on joint axis 1): ``singular`` is
"damp" (default: damped least squares J^T (J J^T + mu^2 I)^-1 with mu^2 = sigma0^2 - sigma_min^2
once sigma_min < sigma0, so the joint acceleration stays bounded), "hold" (below sigma0 the
task law is dropped and the joints are braked to rest, tau = D^ (-K_hold qdot) + h^), or
"refuse" (the constructor raises ConfigError if the task table passes within sigma0 of a
singularity; at run time it then acts as "hold"). ``singular_events`` counts guarded cycles.
"""
from __future__ import annotations

import numpy as np

from firmware_py.cartesian.kernels import C_HAVE, C_SIGMA, C_SING, C_SIZE
from firmware_py.controllers.base import Controller
from firmware_py.controllers.kernels import hold_midpoint
from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import dyn, kin
from firmware_py.rt.ring import RingBuffer

SINGULAR_POLICIES = ("damp", "hold", "refuse")
INNER_LOOPS = ("ct", "tdc")


def sigma_min(J) -> float:
    return float(np.linalg.svd(J, compute_uv=False)[-1])


def _scalar(slot, kind=float, doc=""):
    """An attribute kept in the controller's float64 scalar array ``_sc`` (the fused compiled
    step reads and writes the same slot, so both paths share the state)."""
    def get(self):
        return kind(self._sc[slot])

    def put(self, v):
        self._sc[slot] = float(v)
    return property(get, put, doc=doc)


class CartesianController(Controller):
    """Base: kinematics per cycle, the Cartesian reference from ``task``, V -> tau."""

    name = "cartesian"
    _sc_size = C_SIZE       # scalar-state slots (subclasses extend, cartesian.kernels.C_*)
    _have_prev = _scalar(C_HAVE, bool)
    singular_events = _scalar(C_SING, int, "cycles the singularity guard acted")
    sigma_seen = _scalar(C_SIGMA, float, "smallest sigma_min(J) seen")

    def __init__(self, model, gains, period, *, task=None, inner="ct", singular="damp",
                 sigma0=0.03, lam=None, k_hold=20.0, ct_eval="midpoint"):
        super().__init__(model, gains, period)
        if ct_eval not in ("midpoint", "sample"):
            raise ConfigError("ct_eval", ct_eval, "midpoint or sample")
        self.ct_eval = ct_eval
        self.half_t = 0.5 * self.period if ct_eval == "midpoint" else 0.0
        self._qm = np.zeros(3)
        self._vm = np.zeros(3)
        if inner not in INNER_LOOPS:
            raise ConfigError("inner", inner, "one of " + ", ".join(INNER_LOOPS))
        if singular not in SINGULAR_POLICIES:
            raise ConfigError("singular", singular, "one of " + ", ".join(SINGULAR_POLICIES))
        self.inner = inner
        self.singular = singular
        self.sigma0 = check_positive("sigma0", sigma0)
        self.k_hold = check_positive("k_hold", k_hold)
        self.task = task
        lam = self.period if lam is None else check_positive("lam", lam)
        self.delay = max(1, int(round(lam / self.period)))
        self.lam = self.delay * self.period
        if task is not None and singular == "refuse":
            J = np.empty((3, 3))
            for k in range(task.n):
                model.jacobian(task.q[k], out=J)
                if sigma_min(J) < self.sigma0:
                    raise ConfigError("task", f"sample {k} (t = {k * task.T:g} s) within "
                                      f"sigma_min < {self.sigma0} of a singularity",
                                      "a path away from q3 = 0 and joint axis 1 "
                                      "(or singular='damp' / 'hold')")
        p = model.p
        self._p = p
        self.X = np.zeros(3)
        self.Xd = np.zeros(3)
        self.Xdd_m = np.zeros(3)
        self.J = np.zeros((3, 3))
        self.Jd = np.zeros((3, 3))
        self.D = np.zeros((3, 3))
        self._Xd_prev = np.zeros(3)
        self._qd_prev = np.zeros(3)
        self._qdd = np.zeros(3)
        self._r = np.zeros(3)
        self._w = np.zeros(3)
        self._tau_hist = RingBuffer(self.delay, 3)
        self._qd_hist = RingBuffer(self.delay, 3)
        self._tau_d = np.zeros(3)
        self._qd_d = np.zeros(3)
        self._sc = np.zeros(self._sc_size)
        self._have_prev = False
        self.singular_events = 0
        self.sigma_seen = np.inf

    # -- cycle helpers ---------------------------------------------------------------------------
    def reset(self, meas, ref):
        self._have_prev = False
        self._tau_hist.clear()
        self._qd_hist.clear()
        self.singular_events = 0
        self.sigma_seen = np.inf

    def sense(self, t, meas, ref):
        """Reference row into ``ref`` (from the task table) and the task-space state."""
        if self.task is not None:
            self.task.load(t, ref)
        p = self._p
        kin.forward_kinematics(p, meas.q, self.X)
        kin.jacobian(p, meas.q, self.J)
        kin.jacobian_dot(p, meas.q, meas.qd, self.Jd)
        np.dot(self.J, meas.qd, out=self.Xd)
        if self._have_prev:
            np.subtract(self.Xd, self._Xd_prev, out=self.Xdd_m)
            self.Xdd_m /= self.period
        else:
            self.Xdd_m[:] = ref.xdd

    def finish(self, meas, tau):
        """End of cycle: remember Xdot, qdot and tau for the next one."""
        self._Xd_prev[:] = self.Xd
        self._qd_prev[:] = meas.qd
        self._tau_hist.push(tau)
        self._qd_hist.push(meas.qd)
        self._have_prev = True

    def joint_accel(self, V, out):
        """out <- J^-1 (V - Jdot qdot) with the singularity guard; False when holding."""
        r = self._r
        np.dot(self.Jd, self._qd_now, out=r)
        np.subtract(V, r, out=r)
        s = sigma_min(self.J)
        self.sigma_seen = min(self.sigma_seen, s)
        if s >= self.sigma0:
            out[:] = np.linalg.solve(self.J, r)
            return True
        self.singular_events += 1
        if self.singular == "damp":
            mu2 = self.sigma0 ** 2 - s * s
            J = self.J
            out[:] = J.T @ np.linalg.solve(J @ J.T + mu2 * np.eye(3), r)
            return True
        return False

    def torque(self, meas, V, tau_out, F_ff=None):
        """tau_out <- the joint torque realising task acceleration V (inner loop ``inner``);
        ``F_ff`` (3,) is added as J^T F_ff (contact-force feedforward or a force-level term)."""
        th = self.model.theta
        self._qd_now = meas.qd
        qdd = self._qdd
        if not (np.isfinite(V).all() and np.isfinite(self.J).all()
                and np.isfinite(meas.qd).all()):
            tau_out[:] = np.nan     # the executive's safe stop (NONFINITE_TORQUE) takes over
            return
        ok = self.joint_accel(V, qdd)
        if not ok:   # hold: brake the joints, no task law
            np.multiply(meas.qd, -self.k_hold, out=qdd)
            dyn.computed_torque_lumped(th, meas.q, meas.qd, qdd, tau_out)
            return
        if self.inner == "ct" or not self._have_prev:
            # model at the hold interval's midpoint (controllers.kernels.hold_midpoint)
            hold_midpoint(meas.q, meas.qd, qdd, self.half_t, self._qm, self._vm)
            dyn.computed_torque_lumped(th, self._qm, self._vm, qdd, tau_out)
        else:
            # tau = D^ qdd_cmd + tau(t - lam) - D^ qdd(t - lam)   (8.42)
            self._tau_hist.delayed(self.delay - 1, self._tau_d)
            self._qd_hist.delayed(self.delay - 1, self._qd_d)
            w = self._w
            if self.delay > 1:   # qdd(t - lam): the period that tau(t - lam) drove
                self._qd_hist.delayed(self.delay - 2, self._qm)
                np.subtract(self._qm, self._qd_d, out=w)
                w /= self.period
            else:
                np.subtract(meas.qd, self._qd_d, out=w)
                w /= self.lam
            np.subtract(qdd, w, out=w)
            dyn.inertia_lumped(th, meas.q, self.D)
            np.dot(self.D, w, out=tau_out)
            tau_out += self._tau_d
        if F_ff is not None:
            tau_out += self.J.T @ F_ff

    def diagnostics(self):
        return {"inner": self.inner, "singular": self.singular,
                "singular_events": int(self.singular_events),
                "sigma_min_seen": float(self.sigma_seen)}
