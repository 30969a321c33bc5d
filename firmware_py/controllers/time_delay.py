"""Time-delay robust position control (Ch. 8.1, 8.8): the thesis's alternative to Ishiguro's NN."""
from __future__ import annotations

import numpy as np

from firmware_py.controllers import fused_joint
from firmware_py.controllers.base import ModelBased
from firmware_py.controllers.kernels import tdc_delayed   # (moved there from this file)
from firmware_py.errors import ConfigError
from firmware_py.rt.ring import RingBuffer


class TimeDelayControl(ModelBased):
    """tau(t) = D^ U + h^ + tau_N(t), tau_N(t) = tau(t - lambda) - tau_M(t - lambda) (8.8).

    lambda = ``delay`` sampling periods (d >= 1; the thesis's choice, and the default, is one
    period). The delayed torque and state come from one delay line
    (:class:`~firmware_py.rt.ring.RingBuffer`, ``d`` rows of [tau, q, qd], pushed at the end
    of every update); until it holds ``d`` rows the tau_N term is left out (zero initial
    conditions). The approximation leaves the error equation E'' + K_D E' + K_P E =
    D^-1 delta_tau (8.9); it needs D^-1 D^ to stay within (0, 2) (here the nominal model lacks
    the payload, so D^ < D), and delta_tau grows with lambda.
    """

    name = "tdc"

    def __init__(self, model, gains, period, ct_eval="midpoint", delay=1):
        super().__init__(model, gains, period, ct_eval)
        if isinstance(delay, bool) or int(delay) != delay or not 1 <= delay <= 1000:
            raise ConfigError("delay", delay, "an integer number of samples in [1, 1000]")
        self.delay = int(delay)
        self.lam = self.delay * self.period
        self._hist = RingBuffer(self.delay, 9)     # rows [tau, q, qd], newest = t - T
        self._lag = np.zeros(9)                    # row at t - lambda
        self._nxt = np.zeros(9)                    # row at t - lambda + T (delay >= 2)
        self._row = np.zeros(9)
        self._ws = np.zeros((4, 3))
        self._pushed = 0.0                         # float: no int object per cycle
        self._fast = fused_joint.attach(fused_joint.FusedTDC, self)  # None: reference below

    def reset(self, meas, ref):
        self._hist.clear()
        self._pushed = 0.0

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        d = self.delay
        have = self._pushed >= d
        if have:
            self._hist.delayed(d - 1, self._lag)
            if d > 1:
                self._hist.delayed(d - 2, self._nxt)
        tdc_delayed(self.model.theta, self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q,
                    ref.qd, ref.qdd, self.period, self.half_t, self._lag, self._nxt, have,
                    d == 1, self._ws, self._row, tau_out)
        self._hist.push(self._row)
        if not have:
            self._pushed += 1.0
