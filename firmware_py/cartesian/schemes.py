"""Cartesian computed torque and its NN compensators (Ch. 6.3-6.7), one class, scheme as data.

Base law (6.5)-(6.6): U = Xdd_d + K_D (Xd_d - Xd) + K_P (X_d - X), F = D*^ U + h*^, tau = J^T F
(joint form, see :mod:`.base`). Training signal v = E'' + K_D E' + K_P E (6.11), E'' from the
measured acceleration. The network (inputs X_d(t), X_d(t-1), X_d(t-2); n_H = 6; w(0) = 0 unless
``init``) adds Phi at one place; its training error is v mapped by -dv/dPhi (6.23):

======  ==============================================  =========================================
scheme  control law                                      error back-propagated
======  ==============================================  =========================================
s1      tau = J^T [D*^ U + h*^] + Phi_tau   (6.9)        D^-1 J^T v  (= J^-1 D*^-1 v)
s2      tau = J^T [D*^ U + h*^ + Phi_f]     (6.13)       D*^-1 v = J D^-1 J^T v
s3      tau = J^T [D*^ (U + Phi_u) + h*^]   (6.16)       v
s4      U with X_d + Phi_x (6.19), filter 1              K_P v
======  ==============================================  =========================================

Scheme 4's error: ``grad="kp"`` (default) K_P v for every filter, the factor (6.23) states for
Scheme 4; ``"exact"`` the full dv/dPhi_x of the filter, K_P (+ K_D / T) (+ 1 / T^2); ``"unit"``
v itself. Measured at the printed eta of Table 6.2 (docs/schemes.md): "exact" diverges for
filters 2 and 3, "unit" learns ~100 x too slowly; "kp" reproduces filters 2 and 3.

Scheme 4 filters (Table 6.2; the thesis does not define them, ours): ``filter=1`` Phi_x enters
the position error only (6.19); ``filter=2`` also its finite difference in the velocity error
(E = X_d + Phi_x - X, E' = Xd_d + Phi_x' - Xd, as (6.29)); ``filter=3`` also the second
difference in the acceleration.

Uncompensated: "none" is Cartesian computed torque (6.5)-(6.6) without a network; "pd" is the
non-model Cartesian PD (6.26) with Phi = 0, F = K_D eps' + K_P eps, tau = J^T F (the baseline of
the non-model Table 6.3).

Non-model (6.26)-(6.29), ``base="pd"``: F = K_D eps' + K_P eps (+ Phi_f: Cartesian FEL, "fel"),
or with Phi_x in the reference (RCT, "rct", filters 1 and 2; inputs X_d(t), X_d(t-1)); training
signal v' = K_D eps' + K_P eps, back-propagated as v' for both (as the joint-space RCT of
Ch. 5 does; with K_P ~ 1e4 N/m the factor K_P of the exact gradient is absorbed in eta).
"""
from __future__ import annotations

import numpy as np

from firmware_py.cartesian.base import CartesianController, _scalar
from firmware_py.cartesian.kernels import C_SIZE
from firmware_py.cartesian.nn import NNMixin
from firmware_py.errors import ConfigError
from firmware_py.model import dyn

SCHEMES = ("none", "s1", "s2", "s3", "s4", "fel", "rct", "pd")
NO_NN = ("none", "pd")
GRADS = ("kp", "exact", "unit")            # no network: Cartesian computed torque / non-model PD


class CartesianScheme(CartesianController, NNMixin):
    """``update`` runs the fused compiled step of :mod:`firmware_py.cartesian.fused` when numba
    is there (no allocation per cycle), else the numpy code below (the reference)."""

    name = "cartesian-ct"
    _sc_size = C_SIZE + 1
    _nn_started = _scalar(C_SIZE, bool)

    def __init__(self, model, gains, period, *, task=None, scheme="s3", filter=1, eta=0.01,
                 alpha=0.9, hidden=6, init="zero", seed=0, taps=None, grad="kp", **kw):
        super().__init__(model, gains, period, task=task, **kw)
        if scheme not in SCHEMES:
            raise ConfigError("scheme", scheme, "one of " + ", ".join(SCHEMES))
        if filter not in (1, 2, 3):
            raise ConfigError("filter", filter, "1, 2 or 3")
        if task is None:
            raise ConfigError("task", task, "a CartesianTable (e.g. cartesian.circle_table)")
        self.scheme = scheme
        self.filter = int(filter)
        self.base = "pd" if scheme in ("fel", "rct", "pd") else "ct"
        self.name = f"cart-{scheme}" + (f"-f{filter}" if scheme in ("s4", "rct") else "")
        self.kp = np.array(self.gains.kp, float)
        self.kd = np.array(self.gains.kd, float)
        if grad not in GRADS:
            raise ConfigError("grad", grad, "one of " + ", ".join(GRADS))
        self.grad = grad
        g = {"kp": self.kp, "unit": np.ones(3),
             "exact": self.kp + (self.kd / self.period if self.filter >= 2 else 0.0)
             + (1.0 / self.period ** 2 if self.filter >= 3 else 0.0)}[grad]
        self.grad_gain = np.array(g, float)        # Scheme 4: error = grad_gain * v
        if taps is None:
            taps = 2 if scheme == "rct" else 3
        self._init_nn(3, eta if scheme not in NO_NN else 0.0, alpha, hidden, init, seed, taps=taps)
        self.U = np.zeros(3)
        self.v = np.zeros(3)
        self.err = np.zeros(3)
        self.F = np.zeros(3)
        self._phi_prev = np.zeros(3)
        self._phi_prev2 = np.zeros(3)
        self._Dinv = np.zeros((3, 3))
        self.phi_phys = np.zeros(3)
        from firmware_py.cartesian import fused

        self._fast = fused.attach(self)

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self._reset_nn()
        self._phi_prev[:] = 0.0
        self._phi_prev2[:] = 0.0

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(t, meas, ref, tau_out)
            return
        self.sense(t, meas, ref)
        kp, kd, T = self.kp, self.kd, self.period
        E = ref.x - self.X
        Ed = ref.xd - self.Xd
        pos = kd * Ed + kp * E
        if self.base == "ct":
            self.v[:] = (ref.xdd - self.Xdd_m) + pos                       # (6.11)
        else:
            self.v[:] = pos                                                # v' (6.27)
        sch = self.scheme
        if sch not in NO_NN:
            th = self.model.theta
            if sch in ("s1", "s2"):
                dyn.inertia_lumped(th, meas.q, self.D)
                Dinv_JT_v = np.linalg.solve(self.D, self.J.T @ self.v)
                self.err[:] = Dinv_JT_v if sch == "s1" else self.J @ Dinv_JT_v
            elif sch == "s4":
                np.multiply(self.grad_gain, self.v, out=self.err)
            else:
                self.err[:] = self.v
            self._nn_step(ref.x, self.err)
        phi = self.phi
        U = self.U
        if self.base == "ct":
            U[:] = ref.xdd + pos
            if sch == "s3":
                U += phi
            elif sch == "s4":
                U += kp * phi
                if self.filter >= 2:
                    U += kd * (phi - self._phi_prev) / T
                if self.filter >= 3:
                    U += (phi - 2.0 * self._phi_prev + self._phi_prev2) / (T * T)
            F_ff = phi if sch == "s2" else None
            self.torque(meas, U, tau_out, F_ff)
            if sch == "s1":
                tau_out += phi
        else:
            F = self.F
            F[:] = pos
            if sch == "fel":
                F += phi
            elif sch == "rct":
                F += kp * phi
                if self.filter >= 2:
                    F += kd * (phi - self._phi_prev) / T
            np.dot(self.J.T, F, out=tau_out)
        self._phi_prev2[:] = self._phi_prev
        self._phi_prev[:] = phi
        self.finish(meas, tau_out)

    def diagnostics(self):
        d = super().diagnostics()
        d["scheme"] = self.scheme
        d["filter"] = self.filter
        d["path"] = "fused" if self._fast is not None else "reference"
        return self._nn_diag(d) if self.scheme not in NO_NN else d
