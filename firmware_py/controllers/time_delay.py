"""Time-delay robust position control (Ch. 8.1, 8.8): the thesis's alternative to Ishiguro's NN."""
from __future__ import annotations

import numpy as np

from firmware_py.controllers.base import ModelBased
from firmware_py.controllers.kernels import tdc_torque


class TimeDelayControl(ModelBased):
    """tau(t) = D^ U + h^ + tau_N(t), tau_N(t) = tau(t - lambda) - tau_M(t - lambda) (8.8).

    lambda is the sampling period (the thesis's choice): the delayed values are the previous
    cycle's torque and state, kept in a preallocated history. The approximation leaves the error
    equation E'' + K_D E' + K_P E = D^-1 delta_tau (8.9); it needs D^-1 D^ to stay within
    (0, 2) (here the nominal model lacks the payload, so D^ < D).
    """

    name = "tdc"

    def __init__(self, model, gains, period, ct_eval="midpoint"):
        super().__init__(model, gains, period, ct_eval)
        self._hist = np.zeros((3, 3))     # rows: tau, q, qd at t - lambda
        self._have = False
        self._w = np.zeros(3)

    def reset(self, meas, ref):
        self._hist[:] = 0.0
        self._have = False

    def update(self, t, period, meas, ref, tau_out):
        tdc_torque(self.model.theta, self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q,
                   ref.qd, ref.qdd, self.period, self.half_t, self._hist, self._have, self._qm,
                   self._vm, self._u, self._w, tau_out)
        h = self._hist
        h[0] = tau_out
        h[1] = meas.q
        h[2] = meas.qd
        self._have = True
