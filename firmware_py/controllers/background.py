"""Chapter 3's background schemes, so each system of the thesis can be run and judged:
direct inverse neural control with the finite-difference dynamic Jacobian (3.9-3.10), on the bare
arm (Fig. 3.4) or PD-stabilised (Fig. 3.5), and indirect inverse control through an on-line
neural identifier (3.11-3.12, Fig. 3.6). The thesis's claim about them (sensitivity to eta and
initial weights, instability) is shown by runs (``nnctl reproduce ch3``), not asserted here.
"""
from __future__ import annotations

import numpy as np

from firmware_py.controllers import fused_joint
from firmware_py.controllers.base import Controller
from firmware_py.controllers.kernels import (JACOBIAN_CLIP, TORQUE_SCALE,  # noqa: F401
                                             add_squares, fd_jacobian, jacobian_t_error,
                                             pd_torque)
from firmware_py.errors import ConfigError, check_range
from firmware_py.nn.network import Network
from firmware_py.rt.ring import RingBuffer


class DirectInverse(Controller):
    """tau = [PD +] NN(q_d(t), q_d(t-1), q_d(t-2)), trained on J^T e with the dynamic Jacobian
    estimated per joint as (q(t) - q(t-1)) / (tau(t-1) - tau(t-2)) (3.10), clipped to
    +-JACOBIAN_CLIP and zero where the torque did not change."""

    name = "direct-inverse"

    def __init__(self, model, gains, period, eta=1e-4, alpha=0.9, hidden=6, init="zero", seed=0,
                 stabilised=False):
        super().__init__(model, gains, period)
        self.eta = check_range("eta", eta, 0.0, 10.0)
        self.alpha = check_range("alpha", alpha, 0.0, 1.0, hi_open=True)
        if init not in ("zero", "uniform"):
            raise ConfigError("init", init, "zero or uniform")
        self.stabilised = bool(stabilised)
        self.net = Network(9, int(hidden), 3, init=init, seed=seed)
        self._hist = RingBuffer(3, 3)
        self._x = np.zeros(9, np.float32)
        self._phi = np.zeros(3, np.float32)
        self._phi64 = np.zeros(3)
        self._e = np.zeros(3, np.float32)
        self._q_prev = np.zeros(3)
        self._tau = RingBuffer(2, 3)          # tau(t-1), tau(t-2)
        self._t1 = np.zeros(3)
        self._t2 = np.zeros(3)
        self._j = np.zeros(3)
        self._n = 0
        self._fast = fused_joint.attach(fused_joint.FusedDirectInverse, self)  # None: reference

    def reset(self, meas, ref):
        self.net.reset()
        self._hist.fill(ref.q)
        self._tau.fill(0.0)
        self._q_prev[:] = meas.q
        self._n = 0

    def _jacobian(self, meas):
        self._tau.delayed(0, self._t1)
        self._tau.delayed(1, self._t2)
        np.subtract(self._t1, self._t2, out=self._t2)            # dtau
        np.subtract(meas.q, self._q_prev, out=self._t1)          # dq
        fd_jacobian(self._t1, self._t2, JACOBIAN_CLIP, self._j)

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        self._jacobian(meas)
        np.subtract(ref.q, meas.q, out=self._t1)                  # e = q_d - q
        np.multiply(self._j, self._t1, out=self._t1)              # J^T e (diagonal J)
        np.copyto(self._e, self._t1)
        self._hist.push(ref.q)
        self._hist.history(self._x)
        eta = self.eta if self._n > 1 else 0.0
        self.net.update_forward(self._e, eta, self.alpha, self._x, self._phi)
        if self.stabilised:
            pd_torque(self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q, ref.qd, tau_out)
        else:
            tau_out.fill(0.0)
        np.copyto(self._phi64, self._phi)
        np.add(tau_out, self._phi64, out=tau_out)
        self._tau.push(tau_out)
        np.copyto(self._q_prev, meas.q)
        if self._n < 2:          # only "first cycles" matter; a growing int would allocate
            self._n += 1

    def diagnostics(self):
        return {"eta": self.eta, "weight_norm": float(self.net.weight_norm())}


class IndirectInverse(Controller):
    """PD-stabilised indirect inverse control (Fig. 3.6): an identifier NN_f learns on line to
    predict q(t) from [tau(t-1), q(t-1), q(t-2)]; its input Jacobian dq^/dtau replaces the
    unknown dynamic Jacobian in the controller NN's gradient, e_c = (dq^/dtau)^T e (3.12)."""

    name = "indirect-inverse"

    def __init__(self, model, gains, period, eta=1e-3, eta_id=1e-3, alpha=0.9, hidden=6,
                 init="zero", seed=0):
        super().__init__(model, gains, period)
        self.eta = check_range("eta", eta, 0.0, 10.0)
        self.eta_id = check_range("eta_id", eta_id, 0.0, 10.0)
        self.alpha = check_range("alpha", alpha, 0.0, 1.0, hi_open=True)
        self.ctrl = Network(9, int(hidden), 3, init=init, seed=seed)
        self.ident = Network(9, int(hidden), 3, init=init, seed=seed + 1)
        self._hist = RingBuffer(3, 3)
        self._qh = RingBuffer(2, 3)
        self._x = np.zeros(9, np.float32)
        self._xi = np.zeros(9, np.float32)
        self._phi = np.zeros(3, np.float32)
        self._qhat = np.zeros(3, np.float32)
        self._e = np.zeros(3, np.float32)
        self._ei = np.zeros(3, np.float32)
        self._jac = np.zeros((3, 9), np.float32)
        self._tau_prev = np.zeros(3)
        self._w = np.zeros(3)
        self._w2 = np.zeros(3)
        self._xi_tau = self._xi[0:3]      # views made once, not per cycle
        self._xi_q = self._xi[3:9]
        self._sq = np.zeros(2)
        self._scale = np.full(3, TORQUE_SCALE)
        self._n = 0
        self._fast = fused_joint.attach(fused_joint.FusedIndirectInverse, self)  # None: reference

    def __setstate__(self, state):
        # deepcopy / pickle copy a view as a detached array: re-cut the identifier input views
        # into the copy's own _xi, else the copy's torque inputs would never reach its network
        self.__dict__.update(state)
        self._xi_tau = self._xi[0:3]
        self._xi_q = self._xi[3:9]

    def learned(self) -> tuple:
        return (self.ctrl.state.theta, self.ident.state.theta)

    def reset(self, meas, ref):
        self.ctrl.reset()
        self.ident.reset()
        self._hist.fill(ref.q)
        self._qh.fill(meas.q)
        self._tau_prev[:] = 0.0
        self._n = 0
        self._sq[:] = 0.0

    def update(self, t, period, meas, ref, tau_out):
        if self._fast is not None:
            self._fast(meas, ref, tau_out)
            return
        # identifier: its last prediction q^(t) against the measured q(t), then predict anew
        np.copyto(self._w2, self._qhat)                 # float32 -> float64 (a mixed-type
        np.subtract(meas.q, self._w2, out=self._w)      # ufunc call allocates)
        np.copyto(self._ei, self._w)
        if self._n > 1:
            add_squares(self._w, self._sq)
        np.multiply(self._tau_prev, self._scale, out=self._w2)   # torques to ~rad (N m / 100)
        np.copyto(self._xi_tau, self._w2)
        self._qh.history(self._xi_q)
        self.ident.update_forward(self._ei, self.eta_id if self._n > 1 else 0.0, self.alpha,
                                  self._xi, self._qhat)
        self.ident.input_jacobian(self._jac)            # dq^/dx; torque columns 0..2
        # controller: e_c = (dq^/dtau)^T e (scale of the torque inputs folded in)
        np.subtract(ref.q, meas.q, out=self._w)
        jacobian_t_error(self._jac, self._w, TORQUE_SCALE, self._e)
        self._hist.push(ref.q)
        self._hist.history(self._x)
        self.ctrl.update_forward(self._e, self.eta if self._n > 1 else 0.0, self.alpha, self._x,
                                 self._phi)
        pd_torque(self.gains.kp, self.gains.kd, meas.q, meas.qd, ref.q, ref.qd, tau_out)
        np.copyto(self._w2, self._phi)
        np.add(tau_out, self._w2, out=tau_out)
        np.copyto(self._tau_prev, tau_out)
        self._qh.push(meas.q)
        if self._n < 2:          # only "first cycles" matter; a growing int would allocate
            self._n += 1

    def diagnostics(self):
        return {"eta": self.eta, "eta_id": self.eta_id,
                "identifier_mean_sq_error": float(self._sq[0]) / max(1.0, float(self._sq[1]))}
