"""Force controllers of Ch. 7 and 8.2, each a :class:`Controller` run by the same executive.

All work in the task frame of the table (``task.frame`` rows: n = force direction into the
environment, t1, t2): vectors are rotated in, the law is per axis, and the task acceleration V
is rotated back and mapped to joints by :class:`CartesianController.torque`. Gains per frame
axis: ``gains.kp``, ``gains.kd`` are K_P, K_D, with M = diag(m) (default I) the impedance is
B = M K_D, K = M K_P (7.19). The sensed force is meas.wrench[0:3] (force the tool exerts on
the environment, base frame); f_e = n . F_e.

Contact: ``f_on`` (N) is the sensed normal force above which a law counts as in contact (the
"f_e = 0" of (7.29), (7.67) below it, so no 1/f_e blows up at first touch); laws that switch
gains on contact latch the contact mode (``latch``) so a bounce does not chatter the gains.

Two paths run the same law: ``update`` calls the fused compiled step of
:mod:`firmware_py.force.fused` (one call, no allocation) when numba is there, else the numpy
code below (``_law`` per class), which stays the reference the tests compare against.

Position hold (force-sensor fault degrade): :meth:`ForceController.enter_position_hold` makes
the law ignore the measured wrench and hold the Cartesian point X_h it had when called,
V = K_D (0 - Xdot) + K_P (X_h - X) + K_I int (X_h - X) dt per task-frame axis with the position
gains ``gains`` and K_I = ``hold_ki`` (default K_P K_D / 4 per axis, a quarter of the
s^3 + K_D s^2 + K_P s + K_I stability limit: without it an unmodelled payload makes the
computed-torque hold sag, 5 cm for the 10 kg payload), no force feedforward, the network frozen.
The integral starts at the value that reproduces the last commanded task acceleration. :meth:`ForceController.leave_position_hold` resumes
force control *bumplessly*, meaning: the law restarts from the current state (contact latch
re-armed from the sensed force, PBIC impedance filter at rest, NN input history refilled and
its first step untrained, RAIC Omega and its delay lines cleared; learned weights kept), and
for ``hold_blend`` seconds its task acceleration and force feedforward are blended linearly
with the hold law, V = s V_force + (1 - s) V_hold, F_ff = s F_e, s rising from 1/N to 1 over
the N = round(hold_blend / T) cycles: no torque step beyond one ramp increment.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.cartesian.base import CartesianController, _scalar
from firmware_py.cartesian.nn import NNMixin
from firmware_py.errors import ConfigError, check_positive, check_range
from firmware_py.force.reference import offset_known, offset_sensed
from firmware_py.force.slots import (F_BLEND, F_CAP, F_CT, F_DXR, F_FD, F_FE, F_HOLD, F_INC,  # noqa: F401
                                     F_NNS, F_OMEGA, F_SIZE)
from firmware_py.rt.ring import RingBuffer

REFERENCES = ("sensed", "known", "fixed")



def _vec3(name, v, allow_zero=True):
    a = np.broadcast_to(np.asarray(v, float), (3,)).copy()
    for x in a:
        check_positive(name, x, allow_zero=allow_zero)
    return a


def _check_task(task):
    if task is None or getattr(task, "f", None) is None:
        raise ConfigError("task", task, "a CartesianTable with a desired force "
                          "(firmware_py.force.tasks)")


class ForceController(CartesianController):
    """Common task-frame machinery of the force laws (and the position-hold degrade mode)."""

    name = "force"
    needs_positive_fd = True
    _sc_size = F_SIZE
    in_contact = _scalar(F_INC, bool)
    fe = _scalar(F_FE, float)
    fd = _scalar(F_FD, float)
    dx_ref = _scalar(F_DXR, float)
    omega = _scalar(F_OMEGA, float)
    _nn_started = _scalar(F_NNS, bool)

    @property
    def contact_time(self):
        v = float(self._sc[F_CT])
        return None if math.isnan(v) else v

    @contact_time.setter
    def contact_time(self, v):
        self._sc[F_CT] = math.nan if v is None else float(v)

    def _init_impedance(self, reference, ke_hat, dxr, nn):
        """Reference law (7.22-7.29) and impedance B = m K_D, K = m K_P shared by TBIC/PBIC."""
        if reference not in REFERENCES:
            raise ConfigError("reference", reference, "one of " + ", ".join(REFERENCES))
        if reference == "known" and ke_hat is None:
            raise ConfigError("ke_hat", ke_hat, "a stiffness > 0 N/m (reference='known')")
        self.reference = reference
        self.ke_hat = None if ke_hat is None else check_positive("ke_hat", ke_hat)
        self.dxr = float(dxr)
        self.b = self.m * self.kd
        self.k = self.m * self.kp
        self.nn = bool(nn)

    def __init__(self, model, gains, period, *, task=None, m=1.0, inner="ct", f_on=0.5,
                 latch=True, feedforward=True, hold_blend=0.1, hold_ki=None, **kw):
        super().__init__(model, gains, period, task=task, inner=inner, **kw)
        _check_task(task)
        if self.needs_positive_fd and not np.all(np.asarray(task.f) > 0):
            raise ConfigError("fd", float(np.min(task.f)), f"a desired force > 0 N ("
                              f"'{self.name}' divides by or drives with f_d)")
        self.m = _vec3("m", m, allow_zero=False)
        self.f_on = check_positive("f_on", f_on)
        self.latch = bool(latch)
        self.feedforward = bool(feedforward)
        self.hold_blend = check_range("hold_blend", hold_blend, 0.0, 10.0)
        self.blend_cycles = int(round(self.hold_blend / self.period))
        self.R = np.array(task.frame, float)
        self.xe = float(task.xe)
        self.kp = np.array(self.gains.kp, float)
        self.kd = np.array(self.gains.kd, float)
        self.hold_ki = (0.25 * self.kp * self.kd if hold_ki is None
                        else _vec3("hold_ki", hold_ki))
        # frame quantities
        self.Xf = np.zeros(3)
        self.Vf = np.zeros(3)      # frame task acceleration
        self.Ff = np.zeros(3)      # sensed force in the frame
        self.Xdf = np.zeros(3)
        self.Xddf_m = np.zeros(3)
        self.Xr = np.zeros(3)      # reference in the frame
        self.Xdr = np.zeros(3)
        self.Xddr = np.zeros(3)
        self.V = np.zeros(3)
        self.Fe = np.zeros(3)
        self.Fb = np.zeros(3)      # force feedforward while blending out of position hold
        self.Vh = np.zeros(3)      # hold law (frame)
        self.x_hold = np.zeros(3)  # hold point (base frame)
        self.x_int = np.zeros(3)   # integral of the hold error (frame)
        self.position_hold = False
        self.hold_reason = None
        self.in_contact = False
        self.contact_time = None
        self.fe = 0.0
        self.fd = 0.0
        self._fast = None

    def _attach_fast(self):
        """Called last by each concrete constructor (the fused step reads the final arrays)."""
        from firmware_py.force import fused

        self._fast = fused.attach(self)

    def reset(self, meas, ref):
        """Start of a run: force control (position hold cleared), contact latch open."""
        super().reset(meas, ref)
        self.in_contact = False
        self.contact_time = None
        self.position_hold = False
        self.hold_reason = None
        self._sc[F_HOLD] = 0.0
        self._sc[F_CAP] = 0.0
        self._sc[F_BLEND] = 0.0

    # -- position hold (force-sensor fault degrade) -------------------------------------------------
    def enter_position_hold(self, reason: str) -> None:
        """From the next cycle on ignore the wrench and hold the Cartesian point of the last
        cycle (of the first cycle if none ran yet). Idempotent: a second call keeps the first
        hold point and reason."""
        if self.position_hold:
            return
        self.position_hold = True
        self.hold_reason = str(reason)
        np.copyto(self.x_hold, self.X)
        # bumpless entry: the integral starts where the hold law reproduces the last commanded
        # task acceleration (the force law's compensation of gravity / model error carries
        # over; its force feedforward J^T F_e is dropped with the wrench)
        self.x_int[:] = 0.0
        if self._have_prev:
            x0 = (self.Vf + self.kd * self.Xdf) / self.hold_ki
            if np.all(np.isfinite(x0)):
                self.x_int[:] = x0
        self._sc[F_CAP] = 0.0 if self._have_prev else 1.0
        self._sc[F_BLEND] = 0.0
        self._sc[F_HOLD] = 1.0

    def leave_position_hold(self) -> None:
        """Resume force control bumplessly (module docstring). No-op when not holding."""
        if not self.position_hold:
            return
        self._restart_law()
        self.position_hold = False
        self._sc[F_HOLD] = 0.0
        self._sc[F_BLEND] = float(self.blend_cycles)

    def _restart_law(self):
        """Force-law memory that would be stale after a hold (subclasses extend)."""
        self.in_contact = False
        if getattr(self, "net", None) is not None:
            self._nn_started = False

    # -- the cycle (reference path) -----------------------------------------------------------------
    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(t, meas, ref, tau_out)
            return
        self.frame_state(t, meas, ref)
        if self.position_hold:
            self._hold_law(self.Vf, True)
            self.apply(meas, tau_out, None)
            return
        self._law(t, meas, ref)
        F = self.Fe if self.feedforward else None
        nb = int(self._sc[F_BLEND])
        if nb > 0:      # leaving a hold: V = s V_force + (1 - s) V_hold, F_ff = s F_e
            s = 1.0 - (nb - 1) / self.blend_cycles
            self._hold_law(self.Vh, False)
            self.Vf *= s
            self.Vh *= 1.0 - s
            self.Vf += self.Vh
            if F is not None:
                np.multiply(F, s, out=self.Fb)
                F = self.Fb
            self._sc[F_BLEND] = nb - 1
        self.apply(meas, tau_out, F)

    def _law(self, t, meas, ref):
        """Vf (and the network step) of this law, after ``frame_state``."""
        raise NotImplementedError

    def _hold_law(self, out, integrate):
        """out <- K_P e + K_D (0 - Xdot_f) + K_I int e, e = X_h,f - X_f (frame): the hold law
        (the integral advances only while holding, not while blending out)."""
        if self._sc[F_CAP] > 0.5:
            np.copyto(self.x_hold, self.X)
            self._sc[F_CAP] = 0.0
        np.dot(self.R, self.x_hold, out=out)
        out -= self.Xf
        if integrate:
            self.x_int += self.period * out
        out *= self.kp
        out -= self.kd * self.Xdf
        out += self.hold_ki * self.x_int

    def frame_state(self, t, meas, ref):
        self.sense(t, meas, ref)
        R = self.R
        np.dot(R, self.X, out=self.Xf)
        np.dot(R, self.Xd, out=self.Xdf)
        np.dot(R, self.Xdd_m, out=self.Xddf_m)
        self.fd = float(ref.f[0])
        np.dot(R, ref.x, out=self.Xr)
        np.dot(R, ref.xd, out=self.Xdr)
        np.dot(R, ref.xdd, out=self.Xddr)
        if self.position_hold:      # the wrench is not read: a faulty sensor cannot act
            return
        self.Fe[:] = meas.wrench[0:3]
        np.dot(R, self.Fe, out=self.Ff)
        self.fe = float(self.Ff[0])
        touching = self.fe > self.f_on
        if touching and self.contact_time is None:
            self.contact_time = t
        self.in_contact = (self.in_contact and self.latch) or touching

    def apply(self, meas, tau_out, F_ff):
        np.dot(self.R.T, self.Vf, out=self.V)
        self.torque(meas, self.V, tau_out, F_ff)
        self.finish(meas, tau_out)

    def diagnostics(self):
        d = super().diagnostics()
        d["contact_time"] = self.contact_time
        d["position_hold"] = bool(self.position_hold)
        d["position_hold_reason"] = self.hold_reason
        d["path"] = "fused" if self._fast is not None else "reference"
        return d


# -- 7.2 hybrid position / force ----------------------------------------------------------------
class HybridForce(ForceController):
    """(7.2)-(7.7): S = diag(1, 0, 0) in the task frame. Position axes:
    V_p = Xdd_d + K_D dXdot + K_P dX (7.4); force axis:
    V_f = k_e^-1 (f_d'' + K_Df (f_d' - k_e xdot_n) + K_Pf (f_d - f_e)) (7.6, force version), with
    the stiffness estimate ``ke_hat`` (the thesis's weak point: k_e is needed) and
    f_e' = k_e xdot_n. F = D*^ V + h*^ + F_e (7.2)."""

    name = "hybrid"

    def __init__(self, model, gains, period, *, ke_hat=1000.0, kp_f=None, kd_f=None, **kw):
        super().__init__(model, gains, period, **kw)
        self.ke_hat = check_positive("ke_hat", ke_hat)
        self.kp_f = float(self.kp[0] if kp_f is None else check_positive("kp_f", kp_f))
        self.kd_f = float(self.kd[0] if kd_f is None else check_positive("kd_f", kd_f))
        self._attach_fast()

    def _law(self, t, meas, ref):
        Vf, Xr, Xf = self.Vf, self.Xr, self.Xf
        for i in (1, 2):
            Vf[i] = (self.Xddr[i] + self.kd[i] * (self.Xdr[i] - self.Xdf[i])
                     + self.kp[i] * (Xr[i] - Xf[i]))
        Vf[0] = (self.kd_f * (0.0 - self.ke_hat * self.Xdf[0])
                 + self.kp_f * (self.fd - self.fe)) / self.ke_hat


# -- 7.3 / 7.6.1 torque-based impedance (and TBNNIC) ----------------------------------------------
class TorqueImpedance(ForceController, NNMixin):
    """(7.8)-(7.11): F = D*^ U + h*^ + F_e, U = Xdd_r + M^-1 [B (Xdot_r - Xdot) + K (X_r - X) - F_e].

    The normal component of X_r is x_e + Delta x_r with ``reference``: "sensed" (7.29, k_e
    identified from the sensed force), "known" (7.22 with ``ke_hat``), or "fixed" (x_e + ``dxr``).
    Along n, xdot_r = xddot_r = 0 (a static surface; the offset changes are not differentiated).
    ``nn=True`` is TBNNIC (7.30)-(7.42): U + Phi, Phi trained on v = E'' + M^-1 [B E' + K E - F_e]
    (7.32) with E'' from the measured acceleration; inputs X_r(t), X_r(t-1), X_r(t-2).
    """

    name = "tbic"


    def __init__(self, model, gains, period, *, reference="sensed", ke_hat=None, dxr=0.0,
                 nn=False, eta=0.08, alpha=0.9, hidden=6, init="zero", seed=0, **kw):
        super().__init__(model, gains, period, **kw)
        self._init_impedance(reference, ke_hat, dxr, nn)
        if self.nn:
            self.name = "tbnnic"
            self._init_nn(3, eta, alpha, hidden, init, seed)
        self._v = np.zeros(3)
        self.dx_ref = 0.0
        self._attach_fast()

    def reset(self, meas, ref):
        super().reset(meas, ref)
        if self.nn:
            self._reset_nn()

    def normal_reference(self):
        if self.reference == "fixed":
            return self.xe + self.dxr
        if self.reference == "known":
            return self.xe + offset_known(self.fd, self.k[0], self.ke_hat)
        return self.xe + offset_sensed(self.fd, self.fe, self.Xf[0], self.xe, self.k[0],
                                       self.f_on)

    def _law(self, t, meas, ref):
        Xr, Xdr, Xddr = self.Xr, self.Xdr, self.Xddr
        Xr[0] = self.normal_reference()
        Xdr[0] = 0.0
        Xddr[0] = 0.0
        self.dx_ref = Xr[0] - self.xe
        Vf, m, b, k = self.Vf, self.m, self.b, self.k
        for i in range(3):
            imp = (b[i] * (Xdr[i] - self.Xdf[i]) + k[i] * (Xr[i] - self.Xf[i]) - self.Ff[i]) / m[i]
            Vf[i] = Xddr[i] + imp
            if self.nn:   # (7.32): v = E'' + M^-1 [B E' + K E - F_e], E'' measured
                self._v[i] = (Xddr[i] - self.Xddf_m[i]) + imp
        if self.nn:
            self._nn_step(Xr, self._v)
            Vf += self.phi

    def diagnostics(self):
        d = super().diagnostics()
        d["reference"] = self.reference
        return self._nn_diag(d) if self.nn else d


# -- 7.4 / 7.6.2 position-based impedance (and PBNNIC) ---------------------------------------------
class PositionImpedance(ForceController, NNMixin):
    """(7.12)-(7.16): the impedance filter M Xa'' + B Xa' + K Xa = F_e (integrated per sample,
    semi-implicit Euler) outside a Cartesian computed-torque position loop:
    X_c = X_r - X_a, U = Xc'' + K_D (Xc' - X') + K_P (X_c - X), F = D*^ U + h*^ + F_e.
    With B = M K_D, K = M K_P the loop realises (7.19). X_r as for :class:`TorqueImpedance`.

    ``nn=True`` is PBNNIC (7.44)-(7.50): F = D*^ U + h*^ with
    U = X_r'' + phi_a + K_D (X_r' - X' + phi_d) + K_P (X_r - X + phi_p) - M^-1 F_e, the network
    (inputs X_r(t), X_r(t-1), X_r(t-2), F_e(t): n_I = 12, n = 9) trained on
    v = M E'' + B E' + K E - F_e (7.49) with the thesis's unified rule dw = eta dPhi^T/dw v
    (7.36) for all three groups: dv/dphi = -(M K_P, M K_D, M) is a positive diagonal scaling,
    so v alone is still a descent direction, and dropping the K_P factor (up to 900) keeps one
    eta usable across the gains of Tables 7.1-7.2.
    """

    name = "pbic"


    def __init__(self, model, gains, period, *, reference="sensed", ke_hat=None, dxr=0.0,
                 nn=False, eta=0.0001, alpha=0.9, hidden=6, init="zero", seed=0, **kw):
        if nn:
            kw.setdefault("feedforward", False)
        super().__init__(model, gains, period, **kw)
        self._init_impedance(reference, ke_hat, dxr, nn)
        self.Xa = np.zeros(3)
        self.Xda = np.zeros(3)
        self.Xdda = np.zeros(3)
        if self.nn:
            self.name = "pbnnic"
            self._init_nn(9, eta, alpha, hidden, init, seed, with_force=True)
        self._v9 = np.zeros(9)
        self._attach_fast()

    def _restart_law(self):
        super()._restart_law()
        self.Xa[:] = 0.0         # impedance filter at rest
        self.Xda[:] = 0.0
        self.Xdda[:] = 0.0

    normal_reference = TorqueImpedance.normal_reference

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self.Xa[:] = 0.0
        self.Xda[:] = 0.0
        self.Xdda[:] = 0.0
        if self.nn:
            self._reset_nn()

    def _law(self, t, meas, ref):
        Xr, Xdr, Xddr = self.Xr, self.Xdr, self.Xddr
        Xr[0] = self.normal_reference()
        Xdr[0] = 0.0
        Xddr[0] = 0.0
        m, b, k, kp, kd, T = self.m, self.b, self.k, self.kp, self.kd, self.period
        Vf = self.Vf
        if not self.nn:
            # impedance filter (7.12), semi-implicit Euler at T
            for i in range(3):
                self.Xdda[i] = (self.Ff[i] - b[i] * self.Xda[i] - k[i] * self.Xa[i]) / m[i]
                self.Xda[i] += T * self.Xdda[i]
                self.Xa[i] += T * self.Xda[i]
                xc = Xr[i] - self.Xa[i]
                xdc = Xdr[i] - self.Xda[i]
                xddc = Xddr[i] - self.Xdda[i]
                Vf[i] = xddc + kd[i] * (xdc - self.Xdf[i]) + kp[i] * (xc - self.Xf[i])
        else:
            v9 = self._v9
            for i in range(3):
                v = (m[i] * (Xddr[i] - self.Xddf_m[i]) + b[i] * (Xdr[i] - self.Xdf[i])
                     + k[i] * (Xr[i] - self.Xf[i]) - self.Ff[i])
                v9[i] = v                        # phi_p
                v9[3 + i] = v                    # phi_d
                v9[6 + i] = v                    # phi_a
            self._nn_step(Xr, v9)
            phi = self.phi
            for i in range(3):
                Vf[i] = (Xddr[i] + phi[6 + i] + kd[i] * (Xdr[i] - self.Xdf[i] + phi[3 + i])
                         + kp[i] * (Xr[i] - self.Xf[i] + phi[i]) - self.Ff[i] / m[i])

    def diagnostics(self):
        d = super().diagnostics()
        d["reference"] = self.reference
        return self._nn_diag(d) if self.nn else d


# -- 7.9 nonlinear impedance with NN -----------------------------------------------------------------
class NonlinearImpedance(ForceController, NNMixin):
    """(7.60)-(7.67). Reference along n: the estimated environment x'_e (not x_r); with
    eps = x'_e - x the target is m eps'' + b eps' + k eps (1 - f_d / f_e) + f_d - f_e = 0 (7.65)
    in contact and m eps'' + b eps' + k eps + f_d = 0 (7.67) in free space.

    Control (normal axis): U = x'_e'' + (b eps' + k eps + f_d - f_e) / m + psi, tangent axes
    U = x_d'' + M^-1 [B e' + K e - f] + psi, F = D*^ U + h*^ + F_e. The network learns psi from
    v = (7.66) in contact (sensed f_e > f_on) and v = (7.67) otherwise (so f_e = 0 never divides),
    with eps'' from the measured acceleration; tangent v = m e'' + b e' + k e - f.
    ``law="explicit"`` puts the nonlinear term -k eps f_d / f_e into U directly (the ideal
    closed loop (7.65) without a network; psi then only has the model error to learn).
    """

    name = "nlimp"

    def __init__(self, model, gains, period, *, law="nn", eta=0.01, alpha=0.9, hidden=6,
                 init="zero", seed=0, **kw):
        kw.setdefault("latch", False)
        super().__init__(model, gains, period, **kw)
        if law not in ("nn", "explicit"):
            raise ConfigError("law", law, "nn or explicit")
        self.law = law
        self.b = self.m * self.kd
        self.k = self.m * self.kp
        self._init_nn(3, eta if law == "nn" else check_range("eta", eta, 0.0, 10.0), alpha,
                      hidden, init, seed)
        self._v = np.zeros(3)
        self._attach_fast()

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self._reset_nn()

    def _law(self, t, meas, ref):
        Xr, Xdr, Xddr = self.Xr, self.Xdr, self.Xddr
        Xr[0], Xdr[0], Xddr[0] = self.xe, 0.0, 0.0
        m, b, k = self.m, self.b, self.k
        eps = Xr[0] - self.Xf[0]
        epsd = -self.Xdf[0]
        epsdd = -self.Xddf_m[0]
        fe, fd = self.fe, self.fd
        contact = fe > self.f_on
        nonlin = -k[0] * eps * fd / fe if contact else 0.0
        u0 = (b[0] * epsd + k[0] * eps + fd - (fe if contact else 0.0)) / m[0]
        if contact:
            self._v[0] = m[0] * epsdd + b[0] * epsd + k[0] * eps * (1.0 - fd / fe) + fd - fe
        else:
            self._v[0] = m[0] * epsdd + b[0] * epsd + k[0] * eps + fd
        Vf = self.Vf
        Vf[0] = u0 + (nonlin / m[0] if self.law == "explicit" else 0.0)
        for i in (1, 2):
            imp = b[i] * (Xdr[i] - self.Xdf[i]) + k[i] * (Xr[i] - self.Xf[i]) - self.Ff[i]
            Vf[i] = Xddr[i] + imp / m[i]
            self._v[i] = m[i] * (Xddr[i] - self.Xddf_m[i]) + imp
        self._nn_step(Xr, self._v)
        Vf += self.phi

    def diagnostics(self):
        d = super().diagnostics()
        d["law"] = self.law
        return self._nn_diag(d)


# -- 7.10 simple robust NN force control --------------------------------------------------------------
class SimpleRobustNN(ForceController, NNMixin):
    """(7.87)-(7.92): the nonlinear impedance with k = 0 on contact along n.

    Free space (before contact): U_n = (-b_f x' + k_f eps' + f_d) / m + psi, v_f = (7.90)
    = -x'' + (-b_f x' + k_f eps' + f_d) / m (x'_e' = x'_e'' = 0, eps' = x'_e - x).
    Contact (latched once f_e > f_on): U_n = (-b_c x' + f_d - f_e) / m + psi, v_c = f_d - f_e
    (7.92): the network absorbs the offset m x'' + b x' of an unknown surface velocity as well as
    the model error. Tangent axes: position control with K_P, K_D and v = e'' + K_D e' + K_P e.
    Gains: ``gains`` (free space), ``kp_contact``, ``kd_contact`` (default K_P = 0 along n,
    K_D = 400) in contact. F = D*^ U + h*^ + F_e.
    """

    name = "srnn"

    def __init__(self, model, gains, period, *, kp_contact=None, kd_contact=None, eta=0.01,
                 alpha=0.9, hidden=6, init="uniform", seed=0, **kw):
        super().__init__(model, gains, period, **kw)
        self.kp_c = self.kp.copy() if kp_contact is None else _vec3("kp_contact", kp_contact)
        self.kd_c = self.kd.copy() if kd_contact is None else _vec3("kd_contact", kd_contact)
        if kp_contact is None:
            self.kp_c[0] = 0.0
        self._init_nn(3, eta, alpha, hidden, init, seed)
        self._v = np.zeros(3)
        self._attach_fast()

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self._reset_nn()

    def _law(self, t, meas, ref):
        Xr, Xdr, Xddr = self.Xr, self.Xdr, self.Xddr
        Xr[0], Xdr[0], Xddr[0] = self.xe, 0.0, 0.0
        kp, kd = (self.kp_c, self.kd_c) if self.in_contact else (self.kp, self.kd)
        m = self.m
        eps = Xr[0] - self.Xf[0]
        Vf, v = self.Vf, self._v
        if self.in_contact:
            Vf[0] = (-kd[0] * m[0] * self.Xdf[0] + kp[0] * m[0] * eps + self.fd - self.fe) / m[0]
            v[0] = self.fd - self.fe
        else:
            Vf[0] = (-kd[0] * m[0] * self.Xdf[0] + kp[0] * m[0] * eps + self.fd) / m[0]
            v[0] = Vf[0] - self.Xddf_m[0]
        for i in (1, 2):
            e_, ed = Xr[i] - self.Xf[i], Xdr[i] - self.Xdf[i]
            Vf[i] = Xddr[i] + kd[i] * ed + kp[i] * e_
            v[i] = (Xddr[i] - self.Xddf_m[i]) + kd[i] * ed + kp[i] * e_
        self._nn_step(Xr, v)
        Vf += self.phi

    def diagnostics(self):
        return self._nn_diag(super().diagnostics())


# -- 8.2 robust adaptive impedance with the time-delay inner loop -----------------------------------
class RobustAdaptiveImpedance(ForceController):
    """(8.11)-(8.18) outer loop, (8.35)-(8.42) time-delay inner loop (``inner="tdc"``).

    Along n, with e' = x'_e - x and x'_e' = x'_e'' = 0 (the surface profile is unknown):
      free space  (8.13): V_n = (f_d + b e' + k e') / m
      contact     (8.17): V_n = (f_d - f_e - b x' + b Omega) / m     (k = 0 on contact, latched)
      Omega(t) = Omega(t - lam) + eta (f_d - f_e)(t - lam) / b          (8.18)
    Sign (SPEC section 3): with f_e = k_e (x - x_e) the Omega term must enter the commanded
    acceleration *towards* the surface: m x'' + b x' - b Omega = f_d - f_e, so Omega -> x_e'
    (the unknown surface velocity) and a force deficit (f_d > f_e) pushes harder. Writing
    "+ b Omega" in this x-form (the literal reading of (8.17) with e replaced by -x) together with
    the "+ eta (f_d - f_e) / b" update is positive feedback; ``omega_sign=-1`` reproduces it for
    the test that shows so. Tangent axes: V = x_d'' + M^-1 [B e' + K e]. No force feedforward:
    the time-delay estimate absorbs the contact torque with the rest of h-bar (8.35).
    Omega(t - lam) and the force error (t - lam) are kept in ring buffers (delay lam / T samples).
    With lam > T (the law run faster than the delay, e.g. T = 1 ms, lam = 5 ms), ``omega_update``
    says how (8.18) is read: "held" (default) updates Omega once per lam and holds it in between
    (one recursion sampled at lam, the thesis's sampled adaptation); "per_sample" evaluates the
    recursion over lam at every cycle (lam / T interleaved chains; measured unstable on the crack
    at T = 1 ms, lam = 5 ms, eta = 0.3: docs/force.md). At lam = T the two are the same law.
    """

    name = "raic"

    def __init__(self, model, gains, period, *, eta=0.0, omega_sign=1.0, ke_estimate=None,
                 force_unstable=False, plant=None, omega_update="held", **kw):
        kw.setdefault("inner", "tdc")
        kw.setdefault("feedforward", False)
        super().__init__(model, gains, period, **kw)
        self.eta = check_range("eta", eta, 0.0, 100.0)
        if omega_sign not in (1, -1, 1.0, -1.0):
            raise ConfigError("omega_sign", omega_sign, "+1 (correct) or -1 (the sign trap)")
        self.omega_sign = float(omega_sign)
        if omega_update not in ("held", "per_sample"):
            raise ConfigError("omega_update", omega_update, "held or per_sample")
        self.omega_update = omega_update
        self.b = self.m * self.kd
        self.k = self.m * self.kp
        self.stability = None
        if ke_estimate is not None and self.eta > 0.0:
            self.stability = self._gate(float(ke_estimate), plant, force_unstable)
        self._omega = RingBuffer(self.delay, 1)
        self._ferr = RingBuffer(self.delay, 1)
        self._o = np.zeros(1)
        self._e = np.zeros(1)
        self.omega = 0.0
        self._attach_fast()

    def _gate(self, ke, plant, forced):
        """Refuse (unless ``forced``) an eta the loop does not keep stable: first the impedance
        law on an ideal inner loop (firmware_py.stability.impedance, "sampled_impedance"), then,
        with the time-delay inner loop, the loop that runs (firmware_py.stability.loop: law +
        TDC + the arm ``plant`` along the contact normal at every pose of the task, at this
        period; ``plant``: the arm's true parameters, default the controller's own model)."""
        from firmware_py.stability.impedance import check_impedance_eta, require_impedance_eta

        args = (float(self.m[0]), float(self.b[0]), ke, self.delay * self.period, self.eta)
        v = check_impedance_eta(*args) if forced else require_impedance_eta(*args)
        if self.inner != "tdc" or not v.stable:
            return v
        from firmware_py.stability.loop import check_loop_eta, require_loop_eta

        fn = check_loop_eta if forced else require_loop_eta
        return fn(*args, self.period, self.model.params,
                  self.model.params if plant is None else plant, self.task.x, self.R[0])

    def _restart_law(self):
        super()._restart_law()
        self._omega.clear()
        self._ferr.clear()
        self.omega = 0.0

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self._omega.clear()
        self._ferr.clear()
        self.omega = 0.0

    def _law(self, t, meas, ref):
        Xr, Xdr, Xddr = self.Xr, self.Xdr, self.Xddr
        m, b, k = self.m, self.b, self.k
        Vf = self.Vf
        e = self.xe - self.Xf[0]
        if self.in_contact:
            if self.eta > 0.0 and (self.omega_update == "per_sample"
                                   or int(round(t / self.period)) % self.delay == 0):
                self._omega.delayed(self.delay - 1, self._o)     # Omega(t - lam)
                self._ferr.delayed(self.delay - 1, self._e)      # (f_d - f_e)(t - lam)
                self.omega = float(self._o[0] + self.eta * self._e[0] / b[0])
            Vf[0] = (self.fd - self.fe - b[0] * self.Xdf[0]
                     + self.omega_sign * b[0] * self.omega) / m[0]
        else:
            Vf[0] = (self.fd + b[0] * (-self.Xdf[0]) + k[0] * e) / m[0]
        self._o[0] = self.omega
        self._omega.push(self._o)
        self._e[0] = (self.fd - self.fe) if self.in_contact else 0.0
        self._ferr.push(self._e)
        for i in (1, 2):
            Vf[i] = Xddr[i] + (b[i] * (Xdr[i] - self.Xdf[i]) + k[i] * (Xr[i] - self.Xf[i])) / m[i]

    def diagnostics(self):
        d = super().diagnostics()
        d.update(eta=self.eta, omega=self.omega)
        if self.stability is not None:
            d["stability"] = {"stable": self.stability.stable, "reason": self.stability.reason}
        return d
