"""Fused compiled steps of the non-NN joint controllers and Chapter 3's background schemes.

PD, computed torque, time-delay control, Craig's adaptive law and the direct/indirect inverse
schemes call their numba kernels from Python with array arguments: numba builds a ``MemInfo``
per array argument (``PyMem_RawMalloc`` + free) on every call, 7 to 34 allocator calls a cycle.
Here each gets one compiled call on an address table (:class:`firmware_py.rt.ptr.FusedStep`,
the mechanism of :mod:`.fast_rct`), calling the *same* kernels in the same order on the
controller's own arrays: no allocator call, and the fused and reference ``update`` are
interchangeable cycle by cycle (tests/test_fused_joint.py: bit-identical torques over whole
closed-loop runs). The reference path stays in each controller's ``update``: ``detach(c)``
forces it; ``FIRMWARE_PY_NOJIT=1`` runs only it.

Every kernel below mirrors its controller's ``update`` operation by operation (one IEEE
operation per numpy call there, one per statement here), which is what makes them bit-identical.
Values the reference reads from the controller each cycle (half_t, period, eta, flags) are
passed per call; fixed parameters (gains, nominal model) are copied once at binding, because
the table needs writable arrays and those are read-only.
"""
from __future__ import annotations

import numpy as np

from firmware_py.controllers import kernels as _ck
from firmware_py.controllers.kernels import (add_squares, craig_step, ct_torque, fd_jacobian,
                                             jacobian_t_error, pd_torque, tdc_delayed)
from firmware_py.model import dynamics as _dyn
from firmware_py.nn import kernels as _nk
from firmware_py.rt import ptr
from firmware_py.rt import ring as _ring
from firmware_py.rt.ring import ring_delayed, ring_history, ring_push

# address-table slots: the I/O and gains every step has, then each step's own
(S_MQ, S_MQD, S_RQ, S_RQD, S_RQDD, S_TAU, S_KP, S_KD, S_TH, S_QM, S_VM, S_U, S_COMMON) = range(13)
IO = (S_MQ, S_MQD, S_RQ, S_RQD, S_RQDD, S_TAU)
# time-delay control: delay line (buffer, indices, depth), its rows, scratch
(S_HBUF, S_HIDX, S_DEPTH, S_LAG, S_NXT, S_ROW, S_WS, TDC_SIZE) = range(S_COMMON, S_COMMON + 8)
# Craig: model vector, cfg, estimates and bound, scratch, previous qd, acceleration, 1/T
(S_P, S_CFG, S_THAT, S_TMIN, S_CWS, S_Y, S_W, S_D, S_QDP, S_QDD, S_INVT,
 CRAIG_SIZE) = range(S_COMMON, S_COMMON + 12)
# a network: packed buffer and its four dims (nn/network.py Network._packed)
N_MEM, N_IN, N_H, N_OUT, N_R, N_SIZE = range(6)
# direct inverse
(S_NET, S_XBUF, S_XIDX, S_TBUF, S_TIDX, S_X, S_PHI, S_PHI64, S_E, S_QP, S_T1, S_T2, S_J,
 DI_SIZE) = (S_COMMON,) + tuple(range(S_COMMON + N_SIZE, S_COMMON + N_SIZE + 13))
# indirect inverse: controller and identifier networks, then its arrays
S_CNET, S_INET = S_COMMON, S_COMMON + N_SIZE
(S_IXBUF, S_IXIDX, S_QHBUF, S_QHIDX, S_IX, S_XI, S_IPHI, S_QHAT, S_IE, S_EI, S_JAC, S_TAUP,
 S_IW, S_IW2, S_SQ, S_SCALE, II_SIZE) = range(S_COMMON + 2 * N_SIZE, S_COMMON + 2 * N_SIZE + 17)


def attach(cls, controller):
    """A ``cls`` fused step bound to ``controller`` if pointer kernels are available, else None
    (the reference ``update`` runs)."""
    return cls(controller) if ptr.AVAILABLE else None


def detach(controller) -> None:
    """Force the reference path for this controller."""
    controller._fast = None


if ptr.AVAILABLE:
    from numba import carray

    DEPS = (_ck, _dyn, _nk, _ring)

    @ptr.gil_jit(deps=DEPS)
    def pd_step(addr):
        """PD.update."""
        P = carray(ptr.i64p(addr), S_COMMON)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        pd_torque(v3(S_KP), v3(S_KD), v3(S_MQ), v3(S_MQD), v3(S_RQ), v3(S_RQD), v3(S_TAU))
        return 0

    @ptr.gil_jit(deps=DEPS)
    def ct_step(addr, half_t):
        """ComputedTorque.update."""
        P = carray(ptr.i64p(addr), S_COMMON)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        ct_torque(carray(ptr.f64p(P[S_TH]), 6), v3(S_KP), v3(S_KD), v3(S_MQ), v3(S_MQD),
                  v3(S_RQ), v3(S_RQD), v3(S_RQDD), half_t, v3(S_QM), v3(S_VM), v3(S_U),
                  v3(S_TAU))
        return 0

    @ptr.gil_jit(deps=DEPS)
    def tdc_step(addr, have, T, half_t):
        """TimeDelayControl.update: delayed rows out of the delay line, (8.8), row back in."""
        P = carray(ptr.i64p(addr), TDC_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        d = P[S_DEPTH]
        hbuf = carray(ptr.f64p(P[S_HBUF]), (d, 9))
        hidx = carray(ptr.i64p(P[S_HIDX]), 3)
        lag = carray(ptr.f64p(P[S_LAG]), 9)
        nxt = carray(ptr.f64p(P[S_NXT]), 9)
        row = carray(ptr.f64p(P[S_ROW]), 9)
        if have:
            ring_delayed(hbuf, hidx, d - 1, lag)
            if d > 1:
                ring_delayed(hbuf, hidx, d - 2, nxt)
        tdc_delayed(carray(ptr.f64p(P[S_TH]), 6), v3(S_KP), v3(S_KD), v3(S_MQ), v3(S_MQD),
                    v3(S_RQ), v3(S_RQD), v3(S_RQDD), T, half_t, lag, nxt, have, d == 1,
                    carray(ptr.f64p(P[S_WS]), (4, 3)), row, v3(S_TAU))
        ring_push(hbuf, hidx, row)
        return 0

    @ptr.gil_jit(deps=DEPS)
    def craig_fused(addr, have):
        """CraigAdaptive.update: measured mean acceleration, then kernels.craig_step."""
        P = carray(ptr.i64p(addr), CRAIG_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        qd, qd_prev, qdd, inv_t = v3(S_MQD), v3(S_QDP), v3(S_QDD), v3(S_INVT)
        if have:
            for i in range(3):
                qdd[i] = qd[i] - qd_prev[i]
            for i in range(3):
                qdd[i] = qdd[i] * inv_t[i]
        craig_step(carray(ptr.f64p(P[S_P]), 15), v3(S_KP), v3(S_KD), v3(S_MQ), qd, v3(S_RQ),
                   v3(S_RQD), v3(S_RQDD), qdd, carray(ptr.f64p(P[S_CFG]), 5),
                   carray(ptr.f64p(P[S_THAT]), 9), carray(ptr.f64p(P[S_TMIN]), 9),
                   carray(ptr.f64p(P[S_CWS]), (5, 6)), carray(ptr.f64p(P[S_Y]), (3, 6)),
                   carray(ptr.f64p(P[S_W]), (3, 9)), carray(ptr.f64p(P[S_D]), (3, 3)),
                   v3(S_TAU))
        for i in range(3):
            qd_prev[i] = qd[i]
        return 0

    @ptr.gil_jit(deps=DEPS)
    def net_step(P, s, v, eta, alpha, primed, x, out):
        """Network.update_forward on the network whose buffer and dims start at slot ``s``."""
        n_in, n_h, n_out, n_r = P[s + N_IN], P[s + N_H], P[s + N_OUT], P[s + N_R]
        m = carray(ptr.f32p(P[s + N_MEM]), _nk.layout(n_in, n_h, n_out, n_r)[15])
        if primed:
            _nk.update(v, eta, alpha, m, n_in, n_h, n_out, n_r)
        _nk.forward(x, out, m, n_in, n_h, n_out, n_r)
        return m

    @ptr.gil_jit(deps=DEPS)
    def di_step(addr, primed, eta, alpha, stabilised, clip):
        """DirectInverse.update: finite-difference Jacobian (3.10), J^T e, network, [PD +] phi."""
        P = carray(ptr.i64p(addr), DI_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        q, rq, tau = v3(S_MQ), v3(S_RQ), v3(S_TAU)
        t1, t2, j, q_prev, phi64 = v3(S_T1), v3(S_T2), v3(S_J), v3(S_QP), v3(S_PHI64)
        tbuf = carray(ptr.f64p(P[S_TBUF]), (2, 3))
        tidx = carray(ptr.i64p(P[S_TIDX]), 3)
        xbuf = carray(ptr.f64p(P[S_XBUF]), (3, 3))
        xidx = carray(ptr.i64p(P[S_XIDX]), 3)
        x = carray(ptr.f32p(P[S_X]), 9)
        e = carray(ptr.f32p(P[S_E]), 3)
        phi = carray(ptr.f32p(P[S_PHI]), 3)
        ring_delayed(tbuf, tidx, 0, t1)
        ring_delayed(tbuf, tidx, 1, t2)
        for i in range(3):
            t2[i] = t1[i] - t2[i]                       # dtau
        for i in range(3):
            t1[i] = q[i] - q_prev[i]                    # dq
        fd_jacobian(t1, t2, clip, j)
        for i in range(3):
            t1[i] = rq[i] - q[i]                        # e = q_d - q
        for i in range(3):
            t1[i] = j[i] * t1[i]                        # J^T e (diagonal J)
        for i in range(3):
            e[i] = t1[i]
        ring_push(xbuf, xidx, rq)
        ring_history(xbuf, xidx, x)
        net_step(P, S_NET, e, eta, alpha, primed, x, phi)
        if stabilised:
            pd_torque(v3(S_KP), v3(S_KD), q, v3(S_MQD), rq, v3(S_RQD), tau)
        else:
            for i in range(3):
                tau[i] = 0.0
        for i in range(3):
            phi64[i] = phi[i]
        for i in range(3):
            tau[i] = tau[i] + phi64[i]
        ring_push(tbuf, tidx, tau)
        for i in range(3):
            q_prev[i] = q[i]
        return 0

    @ptr.gil_jit(deps=DEPS)
    def ii_step(addr, primed_id, eta_id, primed, eta, alpha, learning, scale):
        """IndirectInverse.update: identifier error and step, its input Jacobian, e_c (3.12),
        controller network, PD + phi."""
        P = carray(ptr.i64p(addr), II_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        q, rq, tau = v3(S_MQ), v3(S_RQ), v3(S_TAU)
        w, w2, tau_prev, sc = v3(S_IW), v3(S_IW2), v3(S_TAUP), v3(S_SCALE)
        xbuf = carray(ptr.f64p(P[S_IXBUF]), (3, 3))
        xidx = carray(ptr.i64p(P[S_IXIDX]), 3)
        qhbuf = carray(ptr.f64p(P[S_QHBUF]), (2, 3))
        qhidx = carray(ptr.i64p(P[S_QHIDX]), 3)
        x = carray(ptr.f32p(P[S_IX]), 9)
        xi = carray(ptr.f32p(P[S_XI]), 9)
        phi = carray(ptr.f32p(P[S_IPHI]), 3)
        qhat = carray(ptr.f32p(P[S_QHAT]), 3)
        e = carray(ptr.f32p(P[S_IE]), 3)
        ei = carray(ptr.f32p(P[S_EI]), 3)
        jac = carray(ptr.f32p(P[S_JAC]), (3, 9))
        for i in range(3):
            w2[i] = qhat[i]
        for i in range(3):
            w[i] = q[i] - w2[i]
        for i in range(3):
            ei[i] = w[i]
        if learning:
            add_squares(w, carray(ptr.f64p(P[S_SQ]), 2))
        for i in range(3):
            w2[i] = tau_prev[i] * sc[i]                 # torques to ~rad (N m / 100)
        for i in range(3):
            xi[i] = w2[i]
        ring_history(qhbuf, qhidx, xi[3:9])
        mi = net_step(P, S_INET, ei, eta_id, alpha, primed_id, xi, qhat)
        _nk.input_jacobian(jac, mi, P[S_INET + N_IN], P[S_INET + N_H], P[S_INET + N_OUT],
                           P[S_INET + N_R])
        for i in range(3):
            w[i] = rq[i] - q[i]
        jacobian_t_error(jac, w, scale, e)
        ring_push(xbuf, xidx, rq)
        ring_history(xbuf, xidx, x)
        net_step(P, S_CNET, e, eta, alpha, primed, x, phi)
        pd_torque(v3(S_KP), v3(S_KD), q, v3(S_MQD), rq, v3(S_RQD), tau)
        for i in range(3):
            w2[i] = phi[i]
        for i in range(3):
            tau[i] = tau[i] + w2[i]
        for i in range(3):
            tau_prev[i] = tau[i]
        ring_push(qhbuf, qhidx, q)
        return 0


class _JointStep(ptr.FusedStep):
    """Slots every joint step has: I/O (bound per caller), gains and the nominal model."""

    IO = IO

    def _common(self, t) -> None:
        c = self.c
        self._gains = np.array([c.gains.kp, c.gains.kd], float)      # writable copies
        t.put(S_KP, self._gains[0], np.float64, (3,))
        t.put(S_KD, self._gains[1], np.float64, (3,))
        self._theta = np.array(c.model.theta, float)                  # (fixed values)
        t.put(S_TH, self._theta, np.float64, (6,))

    @staticmethod
    def _put_ring(t, buf_slot, idx_slot, ring, rows, width):
        t.put(buf_slot, ring._buf, np.float64, (rows, width))
        t.put(idx_slot, ring._idx, np.int64, (3,))

    @staticmethod
    def _put_net(t, slot, net, n_in, n_out):
        mem, ni, nh, no, nr = net._packed
        if (ni, no) != (n_in, n_out):
            raise ValueError(f"fused step: network {ni} -> {no}, the kernel reads "
                             f"{n_in} -> {n_out}")
        t.put(slot + N_MEM, mem, np.float32, (_nk.layout.py_func(ni, nh, no, nr)[15],))
        for k, v in ((N_IN, ni), (N_H, nh), (N_OUT, no), (N_R, nr)):
            t.put_int(slot + k, v)


class FusedPD(_JointStep):
    SIZE = S_COMMON

    def _build(self, t):
        self._common(t)
        return ptr.entry(pd_step, t.address)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        self._k(self._addr)

    def update(self, t, period, meas, ref, tau_out):
        """PD's ``update`` while this step is attached (Controller._fast): one frame."""
        io = self._io
        if not (self._bound and meas.q is io[0] and meas.qd is io[1] and ref.q is io[2]
                and ref.qd is io[3] and ref.qdd is io[4] and tau_out is io[5]):
            self.prepare(meas, ref, tau_out)
        self._k(self._addr)


class FusedCT(_JointStep):
    SIZE = S_COMMON

    def _build(self, t):
        c = self.c
        self._common(t)
        for slot, a in ((S_QM, c._qm), (S_VM, c._vm), (S_U, c._u)):
            t.put(slot, a, np.float64, (3,))
        return ptr.entry(ct_step, t.address, 0.1)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        self._k(self._addr, self.c.half_t)


class FusedTDC(_JointStep):
    SIZE = TDC_SIZE

    def _build(self, t):
        c = self.c
        self._common(t)
        self._put_ring(t, S_HBUF, S_HIDX, c._hist, c.delay, 9)
        t.put_int(S_DEPTH, c.delay)
        for slot, a in ((S_LAG, c._lag), (S_NXT, c._nxt), (S_ROW, c._row)):
            t.put(slot, a, np.float64, (9,))
        t.put(S_WS, c._ws, np.float64, (4, 3))
        return ptr.entry(tdc_step, t.address, True, 0.1, 0.1)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        have = c._pushed >= c.delay
        self._k(self._addr, have, c.period, c.half_t)
        if not have:
            c._pushed += 1.0


class FusedCraig(_JointStep):
    SIZE = CRAIG_SIZE

    def _build(self, t):
        c = self.c
        self._common(t)
        self._p = np.array(c.model.p, float)                          # writable copy
        t.put(S_P, self._p, np.float64, (15,))
        t.put(S_CFG, c._cfg, np.float64, (5,))
        t.put(S_THAT, c.theta_hat, np.float64, (9,))
        t.put(S_TMIN, c.theta_min, np.float64, (9,))
        t.put(S_CWS, c._ws, np.float64, (5, 6))
        t.put(S_Y, c._Y, np.float64, (3, 6))
        t.put(S_W, c._W, np.float64, (3, 9))
        t.put(S_D, c._D, np.float64, (3, 3))
        for slot, a in ((S_QDP, c._qd_prev), (S_QDD, c._qdd), (S_INVT, c._inv_t)):
            t.put(slot, a, np.float64, (3,))
        return ptr.entry(craig_fused, t.address, True)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        self._k(self._addr, c._have)
        if not c._have:
            c._have = True
            c._cfg[0] = 1.0


class FusedDirectInverse(_JointStep):
    SIZE = DI_SIZE

    def _build(self, t):
        c = self.c
        self._common(t)
        self._put_net(t, S_NET, c.net, 9, 3)
        self._put_ring(t, S_XBUF, S_XIDX, c._hist, 3, 3)
        self._put_ring(t, S_TBUF, S_TIDX, c._tau, 2, 3)
        t.put(S_X, c._x, np.float32, (9,))
        t.put(S_PHI, c._phi, np.float32, (3,))
        t.put(S_E, c._e, np.float32, (3,))
        for slot, a in ((S_PHI64, c._phi64), (S_QP, c._q_prev), (S_T1, c._t1), (S_T2, c._t2),
                        (S_J, c._j)):
            t.put(slot, a, np.float64, (3,))
        return ptr.entry(di_step, t.address, True, 0.1, 0.1, True, 0.1)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        net = c.net
        self._k(self._addr, net._primed, c.eta if c._n > 1 else 0.0, c.alpha, c.stabilised,
                _ck.JACOBIAN_CLIP)
        net._primed = True
        if c._n < 2:
            c._n += 1


class FusedIndirectInverse(_JointStep):
    SIZE = II_SIZE

    def _build(self, t):
        c = self.c
        self._common(t)
        self._put_net(t, S_CNET, c.ctrl, 9, 3)
        self._put_net(t, S_INET, c.ident, 9, 3)
        self._put_ring(t, S_IXBUF, S_IXIDX, c._hist, 3, 3)
        self._put_ring(t, S_QHBUF, S_QHIDX, c._qh, 2, 3)
        for slot, a, n in ((S_IX, c._x, 9), (S_XI, c._xi, 9), (S_IPHI, c._phi, 3),
                           (S_QHAT, c._qhat, 3), (S_IE, c._e, 3), (S_EI, c._ei, 3)):
            t.put(slot, a, np.float32, (n,))
        if not (np.shares_memory(c._xi_tau, c._xi) and np.shares_memory(c._xi_q, c._xi)):
            raise ValueError("fused indirect inverse: identifier input views were rebound")
        t.put(S_JAC, c._jac, np.float32, (3, 9))
        for slot, a in ((S_TAUP, c._tau_prev), (S_IW, c._w), (S_IW2, c._w2),
                        (S_SCALE, c._scale)):
            t.put(slot, a, np.float64, (3,))
        t.put(S_SQ, c._sq, np.float64, (2,))
        return ptr.entry(ii_step, t.address, True, 0.1, True, 0.1, 0.1, True, 0.1)

    def __call__(self, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        learning = c._n > 1
        self._k(self._addr, c.ident._primed, c.eta_id if learning else 0.0, c.ctrl._primed,
                c.eta if learning else 0.0, c.alpha, learning, _ck.TORQUE_SCALE)
        c.ident._primed = True
        c.ctrl._primed = True
        if c._n < 2:
            c._n += 1
