"""PD control (5.1): the non-model base controller of Chapter 5."""
from __future__ import annotations

from firmware_py.controllers import fused_joint
from firmware_py.controllers.base import Controller
from firmware_py.controllers.kernels import pd_torque


class PD(Controller):
    """tau = K_P (q_d - q) + K_D (qd_d - qd). No model, no gravity compensation."""

    name = "pd"

    def __init__(self, model, gains, period):
        super().__init__(model, gains, period)
        self._fast = fused_joint.attach(fused_joint.FusedPD, self)   # None: reference below

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        pd_torque(self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q, ref.qd, tau_out)

    update.binds_fast = True     # Controller._fast binds the fused step's update
