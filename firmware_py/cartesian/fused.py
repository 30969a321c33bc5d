"""Fused compiled cycle of the Cartesian schemes (cartesian/schemes.py, Ch. 6).

Same pattern as :mod:`firmware_py.force.fused`: one compiled call per cycle on an address table
of the scheme's own arrays (no allocator call), the numpy ``CartesianScheme.update`` staying the
reference (``detach(controller)`` forces it). Schemes: none, s1-s4 (filters 1-3), fel, rct, pd.
"""
from __future__ import annotations

import numpy as np

from firmware_py.cartesian import kernels as _ck
from firmware_py.model import dynamics as _dyn
from firmware_py.model import kinematics as _kin
from firmware_py.nn import kernels as _nk
from firmware_py.rt import ptr
from firmware_py.rt import ring as _ring

SCHEME_CODES = {"none": 0, "s1": 1, "s2": 2, "s3": 3, "s4": 4, "fel": 5, "rct": 6, "pd": 7}

# address-table slots every task-space step has (TaskSpaceStep fills them; force/fused.py
# extends the list), then this module's own
(S_MQ, S_MQD, S_MW, S_RX, S_RXD, S_RXDD, S_RF, S_TAU, S_TX, S_TXD, S_TXDD, S_TF, S_TABN, S_P,
 S_TH, S_SC, S_X, S_XD, S_XDDM, S_J, S_JD, S_XDP, S_QDP, S_TBUF, S_TIDX, S_QBUF, S_QIDX, S_DEL,
 S_W, S_A, S_LU, S_D, S_CFG, S_KP, S_KD, S_MEM, S_NIN, S_NH, S_NOUT, S_NR, S_NX, S_NV, S_NPHI,
 S_PHI, S_HBUF, S_HIDX, S_TAPS, S_PMIN, S_PMAX, TASK_SLOTS) = range(50)
S_U, S_VV, S_ERR, S_F, S_PP, S_PP2, S_Y, S_GE, S_SIZE = range(TASK_SLOTS, TASK_SLOTS + 9)
# scheme cfg: code, filter, base ct, T, table T, periodic
G_SCH, G_FIL, G_CT, G_T, G_TT, G_PER, G_SIZE = range(7)
NNS = _ck.C_SIZE      # the scheme's "network started" scalar slot


def attach(controller):
    if not ptr.AVAILABLE or controller.scheme not in SCHEME_CODES:
        return None
    return FusedCartesian(controller)


def detach(controller) -> None:
    controller._fast = None


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit(deps=(_ck, _nk, _ring, _kin, _dyn))
    def cart_step(addr, t, eta, alpha, primed):
        """One CartesianScheme.update, fused; returns 1 if the network ran."""
        P = carray(ptr.i64p(addr), S_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)        # noqa: E731
        m33 = lambda s: carray(ptr.f64p(P[s]), (3, 3))  # noqa: E731
        q, qd, tau = v3(S_MQ), v3(S_MQD), v3(S_TAU)
        rx, rxd, rxdd, rf = v3(S_RX), v3(S_RXD), v3(S_RXDD), v3(S_RF)
        n = P[S_TABN]
        nt = max(n, 1)
        tx = carray(ptr.f64p(P[S_TX]), (nt, 3))
        txd = carray(ptr.f64p(P[S_TXD]), (nt, 3))
        txdd = carray(ptr.f64p(P[S_TXDD]), (nt, 3))
        tf = carray(ptr.f64p(P[S_TF]), nt)
        p = carray(ptr.f64p(P[S_P]), 15)
        th = carray(ptr.f64p(P[S_TH]), 6)
        sc = carray(ptr.f64p(P[S_SC]), NNS + 1)
        X, Xd, Xddm, Xdp, qdp = v3(S_X), v3(S_XD), v3(S_XDDM), v3(S_XDP), v3(S_QDP)
        J, Jd, A, LU, D = m33(S_J), m33(S_JD), m33(S_A), m33(S_LU), m33(S_D)
        dl = P[S_DEL]
        tbuf = carray(ptr.f64p(P[S_TBUF]), (dl, 3))
        tidx = carray(ptr.i64p(P[S_TIDX]), 3)
        qbuf = carray(ptr.f64p(P[S_QBUF]), (dl, 3))
        qidx = carray(ptr.i64p(P[S_QIDX]), 3)
        W = carray(ptr.f64p(P[S_W]), (8, 3))
        cfg = carray(ptr.f64p(P[S_CFG]), 7 + G_SIZE)
        kp, kd, U, v, err, F = v3(S_KP), v3(S_KD), v3(S_U), v3(S_VV), v3(S_ERR), v3(S_F)
        pp, pp2, y, ge = v3(S_PP), v3(S_PP2), v3(S_Y), v3(S_GE)
        g = cfg[7:]
        sch = int(g[G_SCH])
        fil = int(g[G_FIL])
        ct = g[G_CT] > 0.5
        T = g[G_T]
        if n > 0:
            _ck.load_row(tx, txd, txdd, tf, t, g[G_TT], g[G_PER] > 0.5, rx, rxd, rxdd, rf)
        _ck.sense(p, q, qd, rxdd, T, sc, X, Xd, Xddm, J, Jd, Xdp)
        pos = W[7]
        for i in range(3):
            e = rx[i] - X[i]
            ed = rxd[i] - Xd[i]
            pos[i] = kd[i] * ed + kp[i] * e
            if ct:
                v[i] = (rxdd[i] - Xddm[i]) + pos[i]            # (6.11)
            else:
                v[i] = pos[i]                                  # v' (6.27)
        nout = P[S_NOUT]
        phi = carray(ptr.f64p(P[S_PHI]), nout)
        ran = 0
        if sch != 0 and sch != 7:
            if sch == 1 or sch == 2:
                _dyn.inertia_lumped(th, q, D)
                for j in range(3):
                    F[j] = J[0, j] * v[0] + J[1, j] * v[1] + J[2, j] * v[2]   # J^T v
                _ck.solve3(D, F, y, LU)
                for i in range(3):
                    if sch == 1:
                        err[i] = y[i]
                    else:
                        err[i] = J[i, 0] * y[0] + J[i, 1] * y[1] + J[i, 2] * y[2]
            elif sch == 4:
                for i in range(3):
                    err[i] = ge[i] * v[i]
            else:
                for i in range(3):
                    err[i] = v[i]
            nin, nh, nr = P[S_NIN], P[S_NH], P[S_NR]
            taps = P[S_TAPS]
            mem = carray(ptr.f32p(P[S_MEM]), _nk.layout(nin, nh, nout, nr)[15])
            _ck.nn_step(rx, err, sc[NNS] > 0.5, eta, alpha, primed,
                        carray(ptr.f64p(P[S_HBUF]), (taps, 3)), carray(ptr.i64p(P[S_HIDX]), 3),
                        False, err, 0.0, carray(ptr.f32p(P[S_NX]), nin),
                        carray(ptr.f32p(P[S_NV]), nout), carray(ptr.f32p(P[S_NPHI]), nout),
                        phi, carray(ptr.f64p(P[S_PMIN]), nout),
                        carray(ptr.f64p(P[S_PMAX]), nout), mem, nin, nh, nout, nr)
            sc[NNS] = 1.0
            ran = 1
        if ct:
            for i in range(3):
                U[i] = rxdd[i] + pos[i]
                if sch == 3:
                    U[i] += phi[i]
                elif sch == 4:
                    U[i] += kp[i] * phi[i]
                    if fil >= 2:
                        U[i] += kd[i] * (phi[i] - pp[i]) / T
                    if fil >= 3:
                        U[i] += (phi[i] - 2.0 * pp[i] + pp2[i]) / (T * T)
            code = _ck.torque(th, q, qd, U, cfg, sc, J, Jd, tau, W, A, LU, tbuf, tidx, qbuf,
                              qidx, D)
            if code == 0 and sch == 2:
                _ck.add_jt(J, phi, tau)
            if sch == 1:
                for i in range(3):
                    tau[i] += phi[i]
        else:
            for i in range(3):
                F[i] = pos[i]
                if sch == 5:
                    F[i] += phi[i]
                elif sch == 6:
                    F[i] += kp[i] * phi[i]
                    if fil >= 2:
                        F[i] += kd[i] * (phi[i] - pp[i]) / T
            for j in range(3):
                tau[j] = J[0, j] * F[0] + J[1, j] * F[1] + J[2, j] * F[2]
        for i in range(3):
            pp2[i] = pp[i]
            pp[i] = phi[i]
        _ck.finish(qd, tau, sc, Xd, Xdp, qdp, tbuf, tidx, qbuf, qidx)
        return ran
else:
    cart_step = None


class TaskSpaceStep(ptr.FusedStep):
    """Base of the task-space fused steps (this module's, force/fused.py's), callable as
    ``fast(t, meas, ref, tau_out)``. I/O: meas.q, meas.qd, meas.wrench, ref.x, ref.xd, ref.xdd,
    ref.f, tau_out (one set for both: the Cartesian kernel ignores the wrench slot). The task's
    rows are copied into the table, so a new ``controller.task`` rebuilds it.
    :meth:`_put_common` fills the slots up to ``TASK_SLOTS`` but the network's (:meth:`_put_net`)."""

    IO = (S_MQ, S_MQD, S_MW, S_RX, S_RXD, S_RXDD, S_RF, S_TAU)
    IO_SHAPES = ((3,), (3,), (6,), (3,), (3,), (3,), (3,), (3,))
    W_ROWS = 8            # rows of the kernel's (W_ROWS, 3) scratch
    SC_SHAPE = None       # shape of the scalar slots the kernel reads (None: not checked)

    def io_arrays(self, meas, ref, tau_out) -> tuple:
        return (meas.q, meas.qd, meas.wrench, ref.x, ref.xd, ref.xdd, ref.f, tau_out)

    def _stale(self) -> bool:
        return self.c.task is not self._task

    def ready(self, meas, ref, tau_out) -> None:
        io = self._io
        if not (self._bound and self.c.task is self._task and meas.q is io[0]
                and meas.qd is io[1] and meas.wrench is io[2] and ref.x is io[3]
                and ref.xd is io[4] and ref.xdd is io[5] and ref.f is io[6] and tau_out is io[7]):
            self.prepare(meas, ref, tau_out)

    def _put_common(self, t, cfg_extra=()) -> None:
        """Task table, kinematics state, the inner loop's scratch, delay lines and its config
        (cartesian/kernels.py's cfg[0:7], then ``cfg_extra``)."""
        c = self.c
        task = self._task = c.task
        # writable copies (AddressTable refuses the table's read-only arrays); no task: the
        # reference is driven by hand (a one-row dummy, not loaded)
        if task is None:
            self._tab = [np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1)]
        else:
            self._tab = [np.ascontiguousarray(a, float).copy() for a in (task.x, task.xd,
                                                                          task.xdd, task.f)]
        n_tab = self._tab[3].shape[0]
        for slot, a in zip((S_TX, S_TXD, S_TXDD), self._tab[:3]):
            t.put(slot, a, np.float64, (n_tab, 3))
        t.put(S_TF, self._tab[3], np.float64, (n_tab,))
        t.put_int(S_TABN, n_tab if task is not None else 0)
        self._p = np.array(c._p, float)
        self._th = np.array(c.model.theta, float)
        t.put(S_P, self._p, np.float64, (15,))
        t.put(S_TH, self._th, np.float64, (6,))
        t.put(S_SC, c._sc, np.float64, self.SC_SHAPE)
        for slot, a in ((S_X, c.X), (S_XD, c.Xd), (S_XDDM, c.Xdd_m), (S_XDP, c._Xd_prev),
                        (S_QDP, c._qd_prev), (S_KP, c.kp), (S_KD, c.kd)):
            t.put(slot, a, np.float64, (3,))
        for slot, a in ((S_J, c.J), (S_JD, c.Jd)):
            t.put(slot, a, np.float64, (3, 3))
        self._W = np.zeros((self.W_ROWS, 3))
        self._mats = np.zeros((3, 3, 3))
        t.put(S_W, self._W, np.float64, (self.W_ROWS, 3))
        t.put(S_A, self._mats[0], np.float64, (3, 3))
        t.put(S_LU, self._mats[1], np.float64, (3, 3))
        t.put(S_D, self._mats[2], np.float64, (3, 3))
        t.put_int(S_DEL, c.delay)
        for (sb, si), ring in (((S_TBUF, S_TIDX), c._tau_hist), ((S_QBUF, S_QIDX), c._qd_hist)):
            t.put(sb, ring._buf, np.float64, (c.delay, 3))
            t.put(si, ring._idx, np.int64, (3,))
        self._cfg = np.array([c.sigma0, 1.0 if c.singular == "damp" else 0.0, c.k_hold,
                              c.half_t, 1.0 if c.inner == "tdc" else 0.0, float(c.delay), c.lam,
                              *cfg_extra], float)
        t.put(S_CFG, self._cfg, np.float64, (7 + len(cfg_extra),))

    def _put_net(self, t, nn) -> None:
        """The network's packed buffer, sizes, I/O buffers, output bounds and input history."""
        c = self.c
        mem, n_in, n_h, n_out, n_r = nn._packed
        t.put(S_MEM, mem, np.float32)
        for slot, v in ((S_NIN, n_in), (S_NH, n_h), (S_NOUT, n_out), (S_NR, n_r),
                        (S_TAPS, c._hist.capacity)):
            t.put_int(slot, v)
        t.put(S_NX, c._nx, np.float32, (n_in,))
        t.put(S_NV, c._nv, np.float32, (n_out,))
        t.put(S_NPHI, c._nphi, np.float32, (n_out,))
        for slot, a in ((S_PHI, c.phi), (S_PMIN, c.phi_min), (S_PMAX, c.phi_max)):
            t.put(slot, a, np.float64, (n_out,))
        t.put(S_HBUF, c._hist._buf, np.float64, (c._hist.capacity, 3))
        t.put(S_HIDX, c._hist._idx, np.int64, (3,))


class FusedCartesian(TaskSpaceStep):
    """The fused cycle bound to one CartesianScheme."""

    SIZE = S_SIZE
    SC_SHAPE = (NNS + 1,)

    def _build(self, t):
        c = self.c
        task = c.task
        self._put_common(t, (SCHEME_CODES[c.scheme], c.filter, 1.0 if c.base == "ct" else 0.0,
                             c.period, task.T if task else 1.0,
                             1.0 if task is not None and task.periodic else 0.0))
        for slot, a in ((S_U, c.U), (S_VV, c.v), (S_ERR, c.err), (S_F, c.F),
                        (S_PP, c._phi_prev), (S_PP2, c._phi_prev2)):
            t.put(slot, a, np.float64, (3,))
        self._y = np.zeros(3)
        t.put(S_Y, self._y, np.float64, (3,))
        t.put(S_GE, c.grad_gain, np.float64, (3,))
        nn = self._net = c.net
        if nn._packed[3] != 3:
            raise ValueError("cartesian fused step: the network must have 3 outputs")
        self._put_net(t, nn)
        return ptr.entry(cart_step, t.address, 0.1, 0.1, 0.1, True)

    def __call__(self, t, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        net = self._net
        if self._k(self._addr, t, c.eta, c.alpha, net._primed):
            net._primed = True
