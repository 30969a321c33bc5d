"""Fused compiled cycle of the force controllers (every class of force/controllers.py).

``ForceController.update`` in numpy is ~40 small numpy calls and ~200 allocator calls per
cycle. :func:`attach` returns a :class:`FusedForce` that does the whole cycle - task-table row,
kinematics, task-frame rotation, contact latch, the law (by code), the network step, the
position-hold law and the blend out of it, the Cartesian inner loop (computed torque or
time-delay, singularity guard) and the end-of-cycle bookkeeping - in one compiled call that
receives a single address table (:mod:`firmware_py.rt.ptr`): no allocator call.

It works on the controller's *own* arrays and scalar slots (``_sc``), so the numpy path (the
reference, ``detach(controller)`` forces it) and the fused one are interchangeable cycle by
cycle; tests/test_alloc_force.py compares them over closed-loop runs. The pieces are the
kernels of :mod:`firmware_py.cartesian.kernels` (LAPACK calls replaced there, last-bit
differences) and of :mod:`firmware_py.nn.kernels`.
"""
from __future__ import annotations

import numpy as np

from firmware_py.cartesian import fused as _cf
from firmware_py.cartesian import kernels as _ck
from firmware_py.cartesian.fused import (  # noqa: F401 - the slots the kernel reads
    S_A, S_CFG, S_D, S_DEL, S_HBUF, S_HIDX, S_J, S_JD, S_KD, S_KP, S_LU, S_MEM, S_MQ, S_MQD,
    S_MW, S_NH, S_NIN, S_NOUT, S_NPHI, S_NR, S_NV, S_NX, S_P, S_PHI, S_PMAX, S_PMIN, S_QBUF,
    S_QDP, S_QIDX, S_RF, S_RX, S_RXD, S_RXDD, S_SC, S_TABN, S_TAPS, S_TAU, S_TBUF, S_TF,
    S_TH, S_TIDX, S_TX, S_TXD, S_TXDD, S_W, S_X, S_XD, S_XDDM, S_XDP)
from firmware_py.force import slots as _fc
from firmware_py.model import dynamics as _dyn
from firmware_py.model import kinematics as _kin
from firmware_py.nn import kernels as _nk
from firmware_py.rt import ptr
from firmware_py.rt import ring as _ring

F_INC, F_CT, F_FE, F_FD, F_DXR = _fc.F_INC, _fc.F_CT, _fc.F_FE, _fc.F_FD, _fc.F_DXR
F_OMEGA, F_NNS, F_HOLD, F_CAP, F_BLEND = (_fc.F_OMEGA, _fc.F_NNS, _fc.F_HOLD, _fc.F_CAP,
                                          _fc.F_BLEND)

LAWS = {"hybrid": 0, "tbic": 1, "tbnnic": 1, "pbic": 2, "pbnnic": 2, "nlimp": 3, "srnn": 4,
        "raic": 5}
REF_CODES = {"sensed": 0, "known": 1, "fixed": 2}

# address-table slots: the task-space ones of cartesian/fused.py, then the force laws' own
(S_FCFG, S_R, S_XF, S_VF, S_FF, S_XDF, S_XDDF, S_XR, S_XDR, S_XDDR, S_V, S_FE, S_FB, S_VH, S_XH,
 S_M, S_B, S_K, S_XA, S_XDA, S_XDDA, S_LV, S_NLV, S_KPC, S_KDC, S_OBUF, S_OIDX, S_EBUF, S_EIDX,
 S_O1, S_E1, S_NN, S_KI, S_XI, S_SIZE) = range(_cf.TASK_SLOTS, _cf.TASK_SLOTS + 35)

# fcfg[] slots (parameters, fixed after construction)
(G_LAW, G_FON, G_LATCH, G_FF, G_XE, G_REF, G_KEHAT, G_DXR, G_KPF, G_KDF, G_NN, G_WF, G_FSC,
 G_OSIGN, G_EXPL, G_T, G_TT, G_PER, G_NB, G_OHOLD, G_SIZE) = range(21)


def attach(controller):
    """A :class:`FusedForce` for ``controller`` when compiled kernels are available."""
    if not ptr.AVAILABLE or controller.name not in LAWS:
        return None
    return FusedForce(controller)


def detach(controller) -> None:
    """Force the numpy (reference) path for this controller."""
    controller._fast = None


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit(deps=(_cf, _ck, _nk, _ring, _kin, _dyn))
    def force_step(addr, t, eta, alpha, primed):
        """One ForceController.update, fused; returns 1 if the network ran a forward pass."""
        P = carray(ptr.i64p(addr), S_SIZE)
        v3 = lambda s: carray(ptr.f64p(P[s]), 3)      # noqa: E731
        m33 = lambda s: carray(ptr.f64p(P[s]), (3, 3))  # noqa: E731
        q, qd, tau = v3(S_MQ), v3(S_MQD), v3(S_TAU)
        wr = carray(ptr.f64p(P[S_MW]), 6)
        rx, rxd, rxdd, rf = v3(S_RX), v3(S_RXD), v3(S_RXDD), v3(S_RF)
        n = P[S_TABN]
        nt = max(n, 1)
        tx = carray(ptr.f64p(P[S_TX]), (nt, 3))
        txd = carray(ptr.f64p(P[S_TXD]), (nt, 3))
        txdd = carray(ptr.f64p(P[S_TXDD]), (nt, 3))
        tf = carray(ptr.f64p(P[S_TF]), nt)
        p = carray(ptr.f64p(P[S_P]), 15)
        th = carray(ptr.f64p(P[S_TH]), 6)
        sc = carray(ptr.f64p(P[S_SC]), F_BLEND + 1)
        X, Xd, Xddm, Xdp, qdp = v3(S_X), v3(S_XD), v3(S_XDDM), v3(S_XDP), v3(S_QDP)
        J, Jd, A, LU, D, R = m33(S_J), m33(S_JD), m33(S_A), m33(S_LU), m33(S_D), m33(S_R)
        dl = P[S_DEL]
        tbuf = carray(ptr.f64p(P[S_TBUF]), (dl, 3))
        tidx = carray(ptr.i64p(P[S_TIDX]), 3)
        qbuf = carray(ptr.f64p(P[S_QBUF]), (dl, 3))
        qidx = carray(ptr.i64p(P[S_QIDX]), 3)
        W = carray(ptr.f64p(P[S_W]), (7, 3))
        cfg = carray(ptr.f64p(P[S_CFG]), 7)
        g = carray(ptr.f64p(P[S_FCFG]), G_SIZE)
        Xf, Vf, Ff, Xdf, Xddf = v3(S_XF), v3(S_VF), v3(S_FF), v3(S_XDF), v3(S_XDDF)
        Xr, Xdr, Xddr, V, Fe = v3(S_XR), v3(S_XDR), v3(S_XDDR), v3(S_V), v3(S_FE)
        Fb, Vh, Xh = v3(S_FB), v3(S_VH), v3(S_XH)
        kp, kd, m, b, k = v3(S_KP), v3(S_KD), v3(S_M), v3(S_B), v3(S_K)
        law = int(g[G_LAW])
        T = g[G_T]
        # -- reference row and task-space state (base.sense, frame_state)
        if n > 0:
            _ck.load_row(tx, txd, txdd, tf, t, g[G_TT], g[G_PER] > 0.5, rx, rxd, rxdd, rf)
        _ck.sense(p, q, qd, rxdd, T, sc, X, Xd, Xddm, J, Jd, Xdp)
        for i in range(3):
            Xf[i] = R[i, 0] * X[0] + R[i, 1] * X[1] + R[i, 2] * X[2]
            Xdf[i] = R[i, 0] * Xd[0] + R[i, 1] * Xd[1] + R[i, 2] * Xd[2]
            Xddf[i] = R[i, 0] * Xddm[0] + R[i, 1] * Xddm[1] + R[i, 2] * Xddm[2]
            Xr[i] = R[i, 0] * rx[0] + R[i, 1] * rx[1] + R[i, 2] * rx[2]
            Xdr[i] = R[i, 0] * rxd[0] + R[i, 1] * rxd[1] + R[i, 2] * rxd[2]
            Xddr[i] = R[i, 0] * rxdd[0] + R[i, 1] * rxdd[1] + R[i, 2] * rxdd[2]
        fd = rf[0]
        sc[F_FD] = fd
        hold = sc[F_HOLD] > 0.5
        ran_nn = 0
        if not hold:
            for i in range(3):
                Fe[i] = wr[i]
            for i in range(3):
                Ff[i] = R[i, 0] * Fe[0] + R[i, 1] * Fe[1] + R[i, 2] * Fe[2]
            fe = Ff[0]
            sc[F_FE] = fe
            touching = fe > g[G_FON]
            if touching and sc[F_CT] != sc[F_CT]:
                sc[F_CT] = t
            sc[F_INC] = 1.0 if ((sc[F_INC] > 0.5 and g[G_LATCH] > 0.5) or touching) else 0.0
            eta_l = eta
            if law == 5 and g[G_OHOLD] > 0.5 and int(round(t / T)) % P[S_DEL] != 0:
                eta_l = 0.0     # omega_update "held": (8.18) once per lambda, held in between
            ran_nn = _law(P, law, g, sc, T, eta_l, alpha, primed, Xf, Vf, Ff, Xdf, Xddf, Xr, Xdr,
                          Xddr, kp, kd, m, b, k)
        use_ff = (not hold) and g[G_FF] > 0.5
        ki, xi = v3(S_KI), v3(S_XI)
        if hold:
            _hold(sc, R, X, Xh, Xf, Xdf, kp, kd, ki, xi, T, True, Vf)
        elif sc[F_BLEND] > 0.5:           # leaving a hold: blend with the hold law
            nb = sc[F_BLEND]
            s = 1.0 - (nb - 1.0) / g[G_NB]
            _hold(sc, R, X, Xh, Xf, Xdf, kp, kd, ki, xi, T, False, Vh)
            for i in range(3):
                Vf[i] *= s
                Vh[i] *= 1.0 - s
                Vf[i] += Vh[i]
                Fb[i] = Fe[i] * s
            sc[F_BLEND] = nb - 1.0
        else:
            for i in range(3):
                Fb[i] = Fe[i]
        # -- V = R^T Vf, inner loop, force feedforward, end of cycle (apply)
        for i in range(3):
            V[i] = R[0, i] * Vf[0] + R[1, i] * Vf[1] + R[2, i] * Vf[2]
        code = _ck.torque(th, q, qd, V, cfg, sc, J, Jd, tau, W, A, LU, tbuf, tidx, qbuf, qidx, D)
        if code == 0 and use_ff:
            _ck.add_jt(J, Fb, tau)
        _ck.finish(qd, tau, sc, Xd, Xdp, qdp, tbuf, tidx, qbuf, qidx)
        return ran_nn

    @ptr.gil_jit(deps=(_ck, _nk, _ring))
    def _hold(sc, R, X, Xh, Xf, Xdf, kp, kd, ki, xi, T, integrate, out):
        """ForceController._hold_law."""
        if sc[F_CAP] > 0.5:
            for i in range(3):
                Xh[i] = X[i]
            sc[F_CAP] = 0.0
        for i in range(3):
            o = R[i, 0] * Xh[0] + R[i, 1] * Xh[1] + R[i, 2] * Xh[2]
            o = o - Xf[i]
            if integrate:
                xi[i] += T * o
            o = o * kp[i]
            o = o - kd[i] * Xdf[i]
            out[i] = o + ki[i] * xi[i]

    @ptr.gil_jit(deps=(_ck, _nk, _ring))
    def _nn(P, sc, eta, alpha, primed, xr, v, Ff, g):
        nin, nh, nout, nr = P[S_NIN], P[S_NH], P[S_NOUT], P[S_NR]
        taps = P[S_TAPS]
        mem = carray(ptr.f32p(P[S_MEM]), _nk.layout(nin, nh, nout, nr)[15])
        _ck.nn_step(xr, v, sc[F_NNS] > 0.5, eta, alpha, primed,
                    carray(ptr.f64p(P[S_HBUF]), (taps, 3)), carray(ptr.i64p(P[S_HIDX]), 3),
                    g[G_WF] > 0.5, Ff, g[G_FSC], carray(ptr.f32p(P[S_NX]), nin),
                    carray(ptr.f32p(P[S_NV]), nout), carray(ptr.f32p(P[S_NPHI]), nout),
                    carray(ptr.f64p(P[S_PHI]), nout), carray(ptr.f64p(P[S_PMIN]), nout),
                    carray(ptr.f64p(P[S_PMAX]), nout), mem, nin, nh, nout, nr)
        sc[F_NNS] = 1.0

    @ptr.gil_jit(deps=(_ck, _nk, _ring))
    def _law(P, law, g, sc, T, eta, alpha, primed, Xf, Vf, Ff, Xdf, Xddf, Xr, Xdr, Xddr, kp, kd,
             m, b, k):
        """The laws of force/controllers.py (each class's ``_law``), by code."""
        fe, fd, xe = sc[F_FE], sc[F_FD], g[G_XE]
        nl = P[S_NLV]
        lv = carray(ptr.f64p(P[S_LV]), nl)
        has_nn = P[S_NN] != 0
        if P[S_NN] != 0:
            phi = carray(ptr.f64p(P[S_PHI]), P[S_NOUT])
        else:
            phi = carray(ptr.f64p(P[S_LV]), nl)      # unused placeholder of the same type
        if law == 0:                                  # hybrid (7.2)-(7.7)
            for i in (1, 2):
                Vf[i] = (Xddr[i] + kd[i] * (Xdr[i] - Xdf[i]) + kp[i] * (Xr[i] - Xf[i]))
            ke = g[G_KEHAT]
            Vf[0] = (g[G_KDF] * (0.0 - ke * Xdf[0]) + g[G_KPF] * (fd - fe)) / ke
            return 0
        if law == 1 or law == 2:                      # TBIC / PBIC reference along n
            ref = int(g[G_REF])
            if ref == 2:
                xr0 = xe + g[G_DXR]
            elif ref == 1:
                ke = g[G_KEHAT]
                xr0 = xe + fd / (k[0] * ke / (k[0] + ke))
            elif fe <= g[G_FON] or fe == 0.0:
                xr0 = xe + fd / k[0]
            else:
                xr0 = xe + fd * (k[0] * (Xf[0] - xe) + fe) / (k[0] * fe)
            Xr[0] = xr0
            Xdr[0] = 0.0
            Xddr[0] = 0.0
            if law == 1:
                sc[F_DXR] = Xr[0] - xe
        if law == 1:                                  # TBIC / TBNNIC (7.8)-(7.11), (7.32)
            for i in range(3):
                imp = (b[i] * (Xdr[i] - Xdf[i]) + k[i] * (Xr[i] - Xf[i]) - Ff[i]) / m[i]
                Vf[i] = Xddr[i] + imp
                if has_nn:
                    lv[i] = (Xddr[i] - Xddf[i]) + imp
            if has_nn:
                _nn(P, sc, eta, alpha, primed, Xr, lv, Ff, g)
                for i in range(3):
                    Vf[i] += phi[i]
                return 1
            return 0
        if law == 2:                                  # PBIC (7.12)-(7.16) / PBNNIC (7.44)-(7.50)
            if not has_nn:
                Xa = carray(ptr.f64p(P[S_XA]), 3)
                Xda = carray(ptr.f64p(P[S_XDA]), 3)
                Xdda = carray(ptr.f64p(P[S_XDDA]), 3)
                for i in range(3):
                    Xdda[i] = (Ff[i] - b[i] * Xda[i] - k[i] * Xa[i]) / m[i]
                    Xda[i] += T * Xdda[i]
                    Xa[i] += T * Xda[i]
                    xc = Xr[i] - Xa[i]
                    xdc = Xdr[i] - Xda[i]
                    xddc = Xddr[i] - Xdda[i]
                    Vf[i] = xddc + kd[i] * (xdc - Xdf[i]) + kp[i] * (xc - Xf[i])
                return 0
            for i in range(3):
                v = (m[i] * (Xddr[i] - Xddf[i]) + b[i] * (Xdr[i] - Xdf[i])
                     + k[i] * (Xr[i] - Xf[i]) - Ff[i])
                lv[i] = v
                lv[3 + i] = v
                lv[6 + i] = v
            _nn(P, sc, eta, alpha, primed, Xr, lv, Ff, g)
            for i in range(3):
                Vf[i] = (Xddr[i] + phi[6 + i] + kd[i] * (Xdr[i] - Xdf[i] + phi[3 + i])
                         + kp[i] * (Xr[i] - Xf[i] + phi[i]) - Ff[i] / m[i])
            return 1
        if law == 3 or law == 4:
            Xr[0] = xe
            Xdr[0] = 0.0
            Xddr[0] = 0.0
        if law == 3:                                  # nonlinear impedance (7.60)-(7.67)
            eps = Xr[0] - Xf[0]
            epsd = -Xdf[0]
            epsdd = -Xddf[0]
            contact = fe > g[G_FON]
            nonlin = -k[0] * eps * fd / fe if contact else 0.0
            u0 = (b[0] * epsd + k[0] * eps + fd - (fe if contact else 0.0)) / m[0]
            if contact:
                lv[0] = m[0] * epsdd + b[0] * epsd + k[0] * eps * (1.0 - fd / fe) + fd - fe
            else:
                lv[0] = m[0] * epsdd + b[0] * epsd + k[0] * eps + fd
            Vf[0] = u0 + (nonlin / m[0] if g[G_EXPL] > 0.5 else 0.0)
            for i in (1, 2):
                imp = b[i] * (Xdr[i] - Xdf[i]) + k[i] * (Xr[i] - Xf[i]) - Ff[i]
                Vf[i] = Xddr[i] + imp / m[i]
                lv[i] = m[i] * (Xddr[i] - Xddf[i]) + imp
            _nn(P, sc, eta, alpha, primed, Xr, lv, Ff, g)
            for i in range(3):
                Vf[i] += phi[i]
            return 1
        if law == 4:                                  # simple robust NN (7.87)-(7.92)
            inc = sc[F_INC] > 0.5
            if inc:
                gp = carray(ptr.f64p(P[S_KPC]), 3)
                gd = carray(ptr.f64p(P[S_KDC]), 3)
            else:
                gp, gd = kp, kd
            eps = Xr[0] - Xf[0]
            if inc:
                Vf[0] = (-gd[0] * m[0] * Xdf[0] + gp[0] * m[0] * eps + fd - fe) / m[0]
                lv[0] = fd - fe
            else:
                Vf[0] = (-gd[0] * m[0] * Xdf[0] + gp[0] * m[0] * eps + fd) / m[0]
                lv[0] = Vf[0] - Xddf[0]
            for i in (1, 2):
                e_, ed = Xr[i] - Xf[i], Xdr[i] - Xdf[i]
                Vf[i] = Xddr[i] + gd[i] * ed + gp[i] * e_
                lv[i] = (Xddr[i] - Xddf[i]) + gd[i] * ed + gp[i] * e_
            _nn(P, sc, eta, alpha, primed, Xr, lv, Ff, g)
            for i in range(3):
                Vf[i] += phi[i]
            return 1
        # law 5: robust adaptive impedance (8.11)-(8.18)
        dl = P[S_DEL]
        obuf = carray(ptr.f64p(P[S_OBUF]), (dl, 1))
        oidx = carray(ptr.i64p(P[S_OIDX]), 3)
        ebuf = carray(ptr.f64p(P[S_EBUF]), (dl, 1))
        eidx = carray(ptr.i64p(P[S_EIDX]), 3)
        o1 = carray(ptr.f64p(P[S_O1]), 1)
        e1 = carray(ptr.f64p(P[S_E1]), 1)
        e = xe - Xf[0]
        inc = sc[F_INC] > 0.5
        if inc:
            if eta > 0.0:
                _ring.ring_delayed(obuf, oidx, dl - 1, o1)
                _ring.ring_delayed(ebuf, eidx, dl - 1, e1)
                sc[F_OMEGA] = o1[0] + eta * e1[0] / b[0]
            Vf[0] = (fd - fe - b[0] * Xdf[0] + g[G_OSIGN] * b[0] * sc[F_OMEGA]) / m[0]
        else:
            Vf[0] = (fd + b[0] * (-Xdf[0]) + k[0] * e) / m[0]
        o1[0] = sc[F_OMEGA]
        _ring.ring_push(obuf, oidx, o1)
        e1[0] = (fd - fe) if inc else 0.0
        _ring.ring_push(ebuf, eidx, e1)
        for i in (1, 2):
            Vf[i] = Xddr[i] + (b[i] * (Xdr[i] - Xdf[i]) + k[i] * (Xr[i] - Xf[i])) / m[i]
        return 0
else:
    force_step = None


class FusedForce(_cf.TaskSpaceStep):
    """The fused cycle bound to one force controller (binding, I/O rebinding, copies and a new
    task: :class:`~firmware_py.cartesian.fused.TaskSpaceStep`)."""

    SIZE = S_SIZE
    W_ROWS = 7

    def _build(self, t):
        c = self.c
        task = c.task
        self._put_common(t)
        for slot, a in ((S_XF, c.Xf), (S_VF, c.Vf), (S_FF, c.Ff), (S_XDF, c.Xdf),
                        (S_XDDF, c.Xddf_m), (S_XR, c.Xr), (S_XDR, c.Xdr), (S_XDDR, c.Xddr),
                        (S_V, c.V), (S_FE, c.Fe), (S_FB, c.Fb), (S_VH, c.Vh), (S_XH, c.x_hold),
                        (S_M, c.m), (S_KI, c.hold_ki), (S_XI, c.x_int)):
            t.put(slot, a, np.float64, (3,))
        self._bk = np.array([getattr(c, "b", c.m * c.kd), getattr(c, "k", c.m * c.kp)], float)
        t.put(S_B, self._bk[0], np.float64, (3,))
        t.put(S_K, self._bk[1], np.float64, (3,))
        self._R = np.array(c.R, float)
        t.put(S_R, self._R, np.float64, (3, 3))
        law = LAWS[c.name]
        nn = getattr(c, "net", None)
        g = self._g = np.zeros(G_SIZE)
        g[G_LAW] = law
        g[G_FON], g[G_LATCH], g[G_FF], g[G_XE] = c.f_on, c.latch, c.feedforward, c.xe
        g[G_REF] = REF_CODES.get(getattr(c, "reference", "sensed"), 0)
        g[G_KEHAT] = c.ke_hat if getattr(c, "ke_hat", None) is not None else 1.0
        g[G_DXR] = getattr(c, "dxr", 0.0)
        g[G_KPF], g[G_KDF] = getattr(c, "kp_f", 0.0), getattr(c, "kd_f", 0.0)
        g[G_NN] = nn is not None
        g[G_WF] = getattr(c, "with_force", False)
        g[G_FSC] = getattr(c, "force_scale", 0.0)
        g[G_OSIGN] = getattr(c, "omega_sign", 1.0)
        g[G_EXPL] = getattr(c, "law", "nn") == "explicit"
        g[G_T], g[G_TT] = c.period, (task.T if task is not None else 1.0)
        g[G_PER] = task is not None and task.periodic
        g[G_NB] = max(1, c.blend_cycles)
        g[G_OHOLD] = getattr(c, "omega_update", "held") == "held"
        t.put(S_FCFG, g, np.float64, (G_SIZE,))
        self._z3 = np.zeros((6, 3))                   # placeholders for absent law arrays
        lv = getattr(c, "_v9", None) if law == 2 else getattr(c, "_v", None)
        if lv is None:
            lv = self._z3[0]
        t.put(S_LV, lv, np.float64)
        t.put_int(S_NLV, lv.shape[0])
        for slot, name, i in ((S_XA, "Xa", 1), (S_XDA, "Xda", 2), (S_XDDA, "Xdda", 3),
                              (S_KPC, "kp_c", 4), (S_KDC, "kd_c", 5)):
            t.put(slot, getattr(c, name, self._z3[i]), np.float64, (3,))
        if law == 5:
            for (sb, si), ring in (((S_OBUF, S_OIDX), c._omega), ((S_EBUF, S_EIDX), c._ferr)):
                t.put(sb, ring._buf, np.float64, (c.delay, 1))
                t.put(si, ring._idx, np.int64, (3,))
            t.put(S_O1, c._o, np.float64, (1,))
            t.put(S_E1, c._e, np.float64, (1,))
        t.put_int(S_NN, 1 if nn is not None else 0)
        if nn is not None:
            self._put_net(t, nn)
        self._net = nn
        self._has_eta = hasattr(c, "eta")
        return ptr.entry(force_step, t.address, 0.1, 0.1, 0.1, True)

    def __call__(self, t, meas, ref, tau_out):
        self.ready(meas, ref, tau_out)
        c = self.c
        net = self._net
        if net is None:
            self._k(self._addr, t, c.eta if self._has_eta else 0.0, 0.0, False)
            return
        if self._k(self._addr, t, c.eta, c.alpha, net._primed):
            net._primed = True
