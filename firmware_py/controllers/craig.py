"""Craig, Hsu and Sastry's adaptive computed-torque control (thesis Appendix A)."""
from __future__ import annotations

import numpy as np

from firmware_py.controllers import fused_joint
from firmware_py.controllers.base import ModelBased
from firmware_py.controllers.kernels import craig_step
from firmware_py.errors import ConfigError, check_positive

PARAM_NAMES = ("M2", "M3", "m_p", "Kc1", "Kv1", "Kc2", "Kv2", "Kc3", "Kv3")


class CraigAdaptive(ModelBased):
    """Computed torque whose masses, payload and friction are estimated on line.

    theta = [M2, M3, m_p, Kc1, Kv1, Kc2, Kv2, Kc3, Kv3], starting from the nominal model
    (m_p = 0, no friction); theta^' = gamma W^T D^-1 (E' + beta E) (A.5) with W derived from the
    dynamics (the printed W is damaged; see kernels.craig_regressor). The acceleration in W is
    the measured mean acceleration over the last period, (qd(t) - qd(t - T)) / T.
    gamma: adaptive gain; beta: filter parameter (10, as Table 4.1).
    ``gamma_units``: "per_sample" (default; the thesis's reading, SPEC section 6): gamma is a
    per-sample increment like eta, theta^(k+1) = theta^(k) + gamma W^T D^-1 S, so the
    continuous-time gain is gamma / T (Table 4.1's 0.01 / 0.05 / 0.01 -> 2, 10, 2 1/s at 5 ms);
    "per_second": gamma is the continuous gain itself (the earlier reading, kept by name).
    The default 0.05 per sample is the earlier default of 10 1/s at T = 5 ms.
    """

    name = "craig"

    def __init__(self, model, gains, period, gamma: float = 0.05, beta: float = 10.0,
                 ct_eval: str = "midpoint", gamma_units: str = "per_sample"):
        super().__init__(model, gains, period, ct_eval)
        self.gamma = check_positive("gamma", gamma)
        if gamma_units not in ("per_sample", "per_second"):
            raise ConfigError("gamma_units", gamma_units, "per_sample or per_second")
        self.gamma_units = gamma_units
        self.gamma_rate = self.gamma / self.period if gamma_units == "per_sample" else self.gamma
        self.beta = check_positive("beta", beta)
        par = model.params
        self.theta0 = np.array([par.M2, par.M3, par.payload, par.coulomb[0], par.viscous[0],
                                par.coulomb[1], par.viscous[1], par.coulomb[2], par.viscous[2]])
        self.theta_min = np.array([0.1 * par.M2, 0.1 * par.M3, 0, 0, 0, 0, 0, 0, 0], float)
        self.theta_hat = self.theta0.copy()
        self._qd_prev = np.zeros(3)
        self._qdd = np.zeros(3)
        self._inv_t = np.full(3, 1.0 / self.period)
        self._have = False
        self._ws = np.zeros((5, 6))      # lumped theta, qm, vm, u, s (kernels.craig_step)
        self._cfg = np.array([0.0, self.gamma_rate, self.beta, self.period, self.half_t])
        self._Y = np.zeros((3, 6))
        self._W = np.zeros((3, 9))
        self._D = np.zeros((3, 3))
        self._fast = fused_joint.attach(fused_joint.FusedCraig, self)  # None: reference below

    def learned(self) -> tuple:
        return (self.theta_hat,)

    def reset(self, meas, ref):
        self.theta_hat[:] = self.theta0
        self._have = False
        self._cfg[0] = 0.0

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        if self._have:
            np.subtract(meas.qd, self._qd_prev, out=self._qdd)
            np.multiply(self._qdd, self._inv_t, out=self._qdd)   # array operand: no allocation
        craig_step(self.model.p, self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q, ref.qd,
                   ref.qdd, self._qdd, self._cfg, self.theta_hat, self.theta_min, self._ws,
                   self._Y, self._W, self._D, tau_out)
        np.copyto(self._qd_prev, meas.qd)
        if not self._have:
            self._have = True
            self._cfg[0] = 1.0

    def diagnostics(self):
        return {"theta_hat": dict(zip(PARAM_NAMES, map(float, self.theta_hat))),
                "gamma": self.gamma, "gamma_units": self.gamma_units,
                "gamma_per_second": self.gamma_rate}
