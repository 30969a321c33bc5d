"""Time-delay robust position control (Ch. 8.1, 8.8): the thesis's alternative to Ishiguro's NN."""
from __future__ import annotations

import numpy as np

from firmware_py.controllers import kernels as _ck
from firmware_py.controllers.base import ModelBased
from firmware_py.controllers.kernels import ct_torque
from firmware_py.errors import ConfigError
from firmware_py.model import dynamics as _dyn
from firmware_py.model.dynamics import computed_torque_lumped
from firmware_py.rt.ptr import gil_jit
from firmware_py.rt.ring import RingBuffer


# gil_jit(deps=...): this kernel inlines kernels of two other files; their sources are part of
# its cache key (numba's own key is this file only: a stale cache was seen when dynamics.py
# changed under a cached controllers/kernels.py)
@gil_jit(deps=(_ck, _dyn))
def tdc_delayed(th, kp, kd, q, qd, qr, qdr, qddr, T, half_t, lag, nxt, have, use_now, ws, row,
                tau):
    """tau = D^ U + h^ + tau(t - lam) - tau_M(t - lam) (8.8) with lam = d T.

    ``lag`` = [tau, q, qd] at t - lam; the torque tau(t - lam) was held over the interval
    [t - lam, t - lam + T], so tau_M(t - lam) = D^ qdd + h^ with qdd the mean acceleration over
    that interval, (qd(t - lam + T) - qd(t - lam)) / T, exactly the acceleration that torque
    produced; the state at t - lam + T is ``nxt`` (d >= 2) or this cycle's q, qd (d = 1,
    ``use_now``). With half_t > 0 the model is evaluated at the interval's midpoint, as the
    computed-torque part is (kernels.hold_midpoint). ``ws`` (4, 3) scratch: qm, vm, u, w.
    Writes this cycle's [tau, q, qd] into ``row`` (for the delay line).
    """
    qm, vm, u, w = ws[0], ws[1], ws[2], ws[3]
    ct_torque(th, kp, kd, q, qd, qr, qdr, qddr, half_t, qm, vm, u, tau)
    if have:
        for i in range(3):
            qn = q[i] if use_now else nxt[3 + i]
            vn = qd[i] if use_now else nxt[6 + i]
            u[i] = (vn - lag[6 + i]) / T
            if half_t > 0.0:
                qm[i] = 0.5 * (qn + lag[3 + i])
                vm[i] = 0.5 * (vn + lag[6 + i])
            else:
                qm[i] = lag[3 + i]
                vm[i] = lag[6 + i]
        computed_torque_lumped(th, qm, vm, u, w)   # w = tau_M(t - lam)
        for i in range(3):
            tau[i] += lag[i] - w[i]
    for i in range(3):
        row[i] = tau[i]
        row[3 + i] = q[i]
        row[6 + i] = qd[i]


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

    def reset(self, meas, ref):
        self._hist.clear()
        self._pushed = 0.0

    def update(self, t, period, meas, ref, tau_out):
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
