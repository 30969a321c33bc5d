"""Computed-torque control with the nominal model (4.3-4.4)."""
from __future__ import annotations

from firmware_py.controllers import fused_joint
from firmware_py.controllers.base import ModelBased
from firmware_py.controllers.kernels import ct_torque


class ComputedTorque(ModelBased):
    """tau = D^(q) U + h^(q, qd), U = qdd_d + K_D E' + K_P E. With an exact model the error
    obeys E'' + K_D E' + K_P E = 0 (4.6); model errors and friction drive it (4.5)."""

    name = "ct"

    def __init__(self, model, gains, period, ct_eval="midpoint"):
        super().__init__(model, gains, period, ct_eval)
        self._fast = fused_joint.attach(fused_joint.FusedCT, self)   # None: reference below

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        ct_torque(self.model.theta, self.gains.kp, self.gains.kd, meas.q, meas.qd,
                  ref.q, ref.qd, ref.qdd, self.half_t, self._qm, self._vm, self._u, tau_out)
