"""Fused compiled step of the neural schemes (every SchemeSpec of controllers/neural.py).

:class:`~firmware_py.controllers.neural.NeuralScheme` is generic: its ``update`` is numpy glue
around the network kernels (~20 small numpy calls and ~10 compiled calls per cycle, ~15 us and
20-60 allocator calls). For every spec this module recognises (:func:`unsupported` says why a
spec is not), :func:`attach` returns a :class:`FusedScheme` that does the whole cycle - measured
acceleration, training signal (v, v_PD, v_P, J_p^T e, Ishiguro's tau_e), network inputs (the
scheme's RingBuffer history, or the q/q_d derivatives), network ``update`` + ``forward`` (the
same kernels of :mod:`firmware_py.nn.kernels`), where the output enters (reference, servo input,
torque, K_P phi + K_D phi') and the base law (PD or computed torque at q or q_d) - in one
compiled call that receives a single address table (:mod:`firmware_py.rt.ptr`): no allocator
call, ~1-2 us.

It works on the scheme's *own* arrays (network buffer, input-history ring, previous-cycle state,
phi_min/phi_max): the generic ``update`` and the fused one are interchangeable cycle by cycle,
and tests/test_executive_fast.py checks that they give bit-identical torques over whole runs
for every scheme. The generic path stays the reference (``detach(controller)`` forces it;
``FIRMWARE_PY_NOJIT=1`` runs only it). A spec field this module does not know (a future scheme
option) makes the spec unsupported unless it has its default value.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from firmware_py.controllers import kernels as _ck
from firmware_py.controllers.kernels import pd_torque
from firmware_py.nn import kernels as _nk
from firmware_py.rt import ptr
from firmware_py.rt import ring as _ring
from firmware_py.rt.ring import ring_history, ring_push

KNOWN_FIELDS = {"name", "title", "equations", "chapter", "base", "place", "groups", "ref_mode",
                "fd_velocity", "fd_accel", "fd_reference", "signal", "inputs", "eta",
                "grad_gain", "bound"}
BASES = {"pd": 0, "ct": 1, "ct_desired": 2}
PLACES = {"ref": 0, "u": 1, "tau": 2, "tau_pd": 3}
SIGNAL_CODES = {"v_p": 0, "v_pd": 1, "v": 2, "jacobian": 3, "ishiguro": 4, "jp_product": 3}
INPUT_CODES = {"qd_hist": 0, "q_hist": 1, "qd_derivs": 2, "q_derivs": 3, "qd_vel": 4, "q_vel": 5}

# address-table slots
(S_MEM, S_NIN, S_NH, S_NOUT, S_NR, S_HBUF, S_TAPS, S_HIDX, S_X, S_E, S_PHI, S_A, S_QDP, S_QP,
 S_TAUP, S_PHIP, S_EPS, S_V, S_C, S_QR, S_QDR, S_QDDR, S_QRP, S_W3, S_PMIN, S_PMAX, S_KP, S_KD,
 S_GRAD, S_SIG, S_PUSHQ, S_FDV, S_FDR, S_MQ, S_MQD, S_RQ, S_RQD, S_RQDD, S_TAU,
 S_TH, S_JP, S_TNP, S_TM, S_QM, S_VM, S_U, S_BASE, S_PLACE, S_INP, S_NG, S_ADD, S_HASD,
 S_HASA, S_FDA, S_HOT, S_PRIMED, S_CONST, S_SIZE) = range(58)


def unsupported(spec, controller=None) -> str | None:
    """None if the fused step implements ``spec``, else the reason it does not."""
    for f in dataclasses.fields(spec):
        if f.name not in KNOWN_FIELDS and getattr(spec, f.name) != f.default:
            return f"spec field {f.name} = {getattr(spec, f.name)!r} is not implemented"
    checks = ((spec.base in BASES, f"base {spec.base}"),
              (spec.place in PLACES, f"place {spec.place}"),
              (set(spec.groups) <= {"p", "d", "a"} and len(spec.groups) >= 1
               and tuple(spec.groups) == tuple(g for g in "pda" if g in spec.groups),
               f"groups {spec.groups}"),
              (spec.ref_mode in ("add", "replace"), f"ref_mode {spec.ref_mode}"),
              (spec.signal in SIGNAL_CODES, f"signal {spec.signal}"),
              (spec.inputs in INPUT_CODES, f"inputs {spec.inputs}"),
              (spec.grad_gain in ("unit", "pd"), f"grad_gain {spec.grad_gain}"),
              (not (spec.signal == "ishiguro" and spec.place not in ("tau", "tau_pd")),
               "ishiguro signal outside place tau"))
    for ok, why in checks:
        if not ok:
            return why
    if controller is not None:
        n_out = 3 * len(spec.groups) if spec.place == "ref" else 3
        if controller.net.n_out != n_out:
            return "network output width does not match the spec"
    return None


def spec_codes(spec) -> tuple:
    """The integers a spec's fused step branches on, in :func:`_make_step`'s order (SIG, BASE,
    PLACE, INP, NG, ADD, HASD, HASA, FDV, FDR, FDA; the network's shape follows)."""
    return (SIGNAL_CODES[spec.signal], BASES[spec.base], PLACES[spec.place],
            INPUT_CODES[spec.inputs], len(spec.groups), 1 if spec.ref_mode == "add" else 0,
            1 if "d" in spec.groups else 0, 1 if "a" in spec.groups else 0,
            1 if spec.fd_velocity else 0, 1 if getattr(spec, "fd_reference", False) else 0,
            1 if spec.fd_accel else 0)


def attach(controller):
    """A :class:`FusedScheme` for ``controller`` if its spec is supported and compiled kernels
    are available, else None (the generic path runs)."""
    if not ptr.AVAILABLE or unsupported(controller.spec, controller) is not None:
        return None
    return FusedScheme(controller)


def detach(controller) -> None:
    """Force the generic (reference) path for this controller."""
    controller._fast = None


if ptr.AVAILABLE:
    from numba import carray

    import numba

    # the stages are inlined into nn_step at numba's IR level: one compiled function, as fast as
    # a single body (a plain call cost ~0.1 us per cycle), split only for the reader
    _stage = numba.njit(inline="always")

    # the network's kernels, inlined too (the same code as nn.kernels.forward / update): with the
    # shape constant their loops have fixed counts and the recurrent branches drop out
    _forward = _stage(_nk.forward.py_func)
    _update = _stage(_nk.update.py_func)
    _widen_range = _stage(_nk.widen_range.py_func)

    @_stage
    def _signal(P, sig, g, q, qd, rq, rqd, rqdd, a, e, n_out):
        """The training signal e (NeuralScheme._signal) from the errors [e; e'; e'']."""
        eps = carray(ptr.f64p(P[S_EPS]), (3, 3))
        v = carray(ptr.f64p(P[S_V]), 3)
        w3 = carray(ptr.f64p(P[S_W3]), 3)
        tau_prev = carray(ptr.f64p(P[S_TAUP]), 3)
        tm = carray(ptr.f64p(P[S_TM]), 3)
        tn_prev = carray(ptr.f64p(P[S_TNP]), 3)
        jp = carray(ptr.f64p(P[S_JP]), (3, 3, 3))
        kp = carray(ptr.f64p(P[S_KP]), 3)
        kd = carray(ptr.f64p(P[S_KD]), 3)
        grad = carray(ptr.f64p(P[S_GRAD]), 3)
        for i in range(3):
            eps[0, i] = rq[i] - q[i]
            eps[1, i] = rqd[i] - qd[i]
            eps[2, i] = rqdd[i] - a[i]
        if sig == 4:                                  # tau_e = (tau - tau_m) - tau_n at t - T
            for i in range(3):
                v[i] = tau_prev[i] - tm[i]
                v[i] = v[i] - tn_prev[i]
                e[i] = v[i]
        elif sig == 3:                                # J_p E or J_p^T E (the table _jp)
            orders = 3 if g == 3 else 2
            for gi in range(g):
                for i in range(3):
                    v[i] = 0.0
                for o in range(orders):
                    for i in range(3):
                        w3[i] = jp[gi, o, i] * eps[o, i]
                        v[i] = v[i] + w3[i]
                for i in range(3):
                    e[3 * gi + i] = v[i]
        else:                                         # v_P, v_PD, v
            for i in range(3):
                v[i] = kp[i] * eps[0, i]
                if sig >= 1:
                    w3[i] = kd[i] * eps[1, i]
                    v[i] = v[i] + w3[i]
                if sig == 2:
                    v[i] = v[i] + eps[2, i]
                v[i] = v[i] * grad[i]
            for k in range(3 * (n_out // 3)):
                e[k] = v[k % 3]
        return 0

    @_stage
    def _output(P, place, base, have, T, half_t, bound, q, qd, rq, rqd, rqdd, tau, phi,
                add, hasd, hasa, fdv, fdr, fda):
        """Where the network output enters (reference, servo input, torque) and the base law."""
        phi_prev = carray(ptr.f64p(P[S_PHIP]), P[S_NOUT])
        c = carray(ptr.f64p(P[S_C]), 3)
        qr = carray(ptr.f64p(P[S_QR]), 3)
        qdr = carray(ptr.f64p(P[S_QDR]), 3)
        qddr = carray(ptr.f64p(P[S_QDDR]), 3)
        qr_prev = carray(ptr.f64p(P[S_QRP]), 3)
        w3 = carray(ptr.f64p(P[S_W3]), 3)
        kp = carray(ptr.f64p(P[S_KP]), 3)
        kd = carray(ptr.f64p(P[S_KD]), 3)
        th = carray(ptr.f64p(P[S_TH]), 6)
        tn_prev = carray(ptr.f64p(P[S_TNP]), 3)
        qm = carray(ptr.f64p(P[S_QM]), 3)
        vm = carray(ptr.f64p(P[S_VM]), 3)
        u = carray(ptr.f64p(P[S_U]), 3)
        if place == 0:                                # reference (NeuralScheme._reference)
            for i in range(3):
                c[i] = phi[i]
                qr[i] = rq[i] + c[i] if add else c[i]
            for i in range(3):
                if hasd:
                    c[i] = phi[3 + i]
                elif fdv:
                    c[i] = phi[i]
                    c[i] = c[i] - phi_prev[i]
                    c[i] = c[i] / T
                else:
                    c[i] = 0.0
                qdr[i] = rqd[i] + c[i] if (add or not hasd) else c[i]
            if fdr:
                for i in range(3):
                    if have:
                        qdr[i] = qr[i] - qr_prev[i]
                        qdr[i] = qdr[i] / T
                    qr_prev[i] = qr[i]
            for i in range(3):
                if hasa:
                    c[i] = phi[6 + i]
                elif fda:
                    c[i] = phi[3 + i]
                    c[i] = c[i] - phi_prev[3 + i]
                    c[i] = c[i] / T
                else:
                    c[i] = 0.0
                if add or not hasa:
                    qddr[i] = rqdd[i] + c[i]
                else:
                    qddr[i] = c[i]
            if base == 0:
                pd_torque(kp, kd, q, qd, qr, qdr, tau)
            else:
                _ck.ct_torque_at(th, kp, kd, q, qd, qr, qdr, qddr, q, qd, half_t, qm, vm, u, tau)
        elif place == 1:                              # servo input: U + Phi
            for i in range(3):
                c[i] = phi[i]
                qddr[i] = rqdd[i] + c[i]
            if base == 2:
                _ck.ct_torque_at(th, kp, kd, q, qd, rq, rqd, qddr, rq, rqd, half_t, qm, vm, u,
                                 tau)
            else:
                _ck.ct_torque_at(th, kp, kd, q, qd, rq, rqd, qddr, q, qd, half_t, qm, vm, u, tau)
        else:                                         # torque: tau_base + Phi (FEL I, Ishiguro)
            if base == 0:
                pd_torque(kp, kd, q, qd, rq, rqd, tau)
            else:
                _ck.ct_torque_at(th, kp, kd, q, qd, rq, rqd, rqdd, q, qd, half_t, qm, vm, u, tau)
            for i in range(3):
                c[i] = phi[i]
            if place == 2:
                if bound > 0.0:
                    for i in range(3):
                        if c[i] < -bound:
                            c[i] = -bound
                        elif c[i] > bound:
                            c[i] = bound
                for i in range(3):
                    tn_prev[i] = c[i]
            else:                                     # tau_pd: K_P phi + K_D d(phi)/dt (FEL II)
                for i in range(3):
                    w3[i] = c[i] - phi_prev[i]
                    w3[i] = w3[i] / T
                    w3[i] = w3[i] * kd[i]
                    c[i] = c[i] * kp[i]
                    c[i] = c[i] + w3[i]
            for i in range(3):
                tau[i] = tau[i] + c[i]
        return 0

    def _make_step(codes):
        """The fused step for one spec's codes (:func:`spec_codes`): every branch on them is
        resolved before numba types the function (its dead-branch pruning sees closure
        constants), so only the stages and base laws this scheme runs are compiled: a first
        run compiles one scheme's step, not every scheme's (docs/executive.md, 'First run')."""
        SIG, BASE, PLACE, INP, NG, ADD, HASD, HASA, FDV, FDR, FDA, N_IN, N_H, N_OUT, N_R = codes

        @ptr.gil_jit(deps=(_nk, _ring, _ck))
        def nn_step(addr):
            """One NeuralScheme.update, fused (see the module docstring); every branch below mirrors
            the generic code's, operation by operation, so the results are bit-identical. The
            per-cycle scalars are read from memory, not passed (each argument a call passes from
            Python costs its unboxing): the controller's [have_prev, eta, alpha], the network's
            primed flag, and the fixed [T, T/2 or 0, bound]; have_prev and primed are set here."""
            P = carray(ptr.i64p(addr), S_SIZE)
            hot = carray(ptr.f64p(P[S_HOT]), 3)
            pflag = carray(ptr.f64p(P[S_PRIMED]), 1)
            const = carray(ptr.f64p(P[S_CONST]), 3)
            have = hot[0] != 0.0
            primed = pflag[0] != 0.0
            eta = hot[1] if have else 0.0
            alpha = hot[2]
            T = const[0]
            half_t = const[1]
            bound = const[2]
            n_in = N_IN         # the network's shape, constant too: fixed loop counts
            n_h = N_H
            n_out = N_OUT
            n_r = N_R
            m = carray(ptr.f32p(P[S_MEM]), _nk.layout(n_in, n_h, n_out, n_r)[15])
            q = carray(ptr.f64p(P[S_MQ]), 3)
            qd = carray(ptr.f64p(P[S_MQD]), 3)
            rq = carray(ptr.f64p(P[S_RQ]), 3)
            rqd = carray(ptr.f64p(P[S_RQD]), 3)
            rqdd = carray(ptr.f64p(P[S_RQDD]), 3)
            tau = carray(ptr.f64p(P[S_TAU]), 3)
            a = carray(ptr.f64p(P[S_A]), 3)
            qd_prev = carray(ptr.f64p(P[S_QDP]), 3)
            q_prev = carray(ptr.f64p(P[S_QP]), 3)
            tau_prev = carray(ptr.f64p(P[S_TAUP]), 3)
            phi_prev = carray(ptr.f64p(P[S_PHIP]), n_out)
            w3 = carray(ptr.f64p(P[S_W3]), 3)
            pmin = carray(ptr.f64p(P[S_PMIN]), n_out)
            pmax = carray(ptr.f64p(P[S_PMAX]), n_out)
            th = carray(ptr.f64p(P[S_TH]), 6)
            tm = carray(ptr.f64p(P[S_TM]), 3)
            qm = carray(ptr.f64p(P[S_QM]), 3)
            vm = carray(ptr.f64p(P[S_VM]), 3)
            x = carray(ptr.f32p(P[S_X]), n_in)
            e = carray(ptr.f32p(P[S_E]), n_out)
            phi = carray(ptr.f32p(P[S_PHI]), n_out)
            sig = SIG           # one assignment each: numba's pruning follows plain copies
            base = BASE
            place = PLACE
            inp = INP
            # -- measured mean acceleration; Ishiguro's delayed model torque
            if have:
                for i in range(3):
                    a[i] = qd[i] - qd_prev[i]
                    a[i] = a[i] / T
                if sig == 4:
                    _ck.delayed_model_torque(th, q, qd, q_prev, qd_prev, T, half_t, qm, vm, w3, tm)
            else:
                for i in range(3):
                    a[i] = rqdd[i]
            # -- training signal (NeuralScheme._signal)
            _signal(P, sig, NG, q, qd, rq, rqd, rqdd, a, e, n_out)
            # -- network inputs (NeuralScheme._inputs)
            if inp <= 1:
                hbuf = carray(ptr.f64p(P[S_HBUF]), (P[S_TAPS], 3))
                hidx = carray(ptr.i64p(P[S_HIDX]), 3)
                if inp == 1:
                    ring_push(hbuf, hidx, q)
                else:
                    ring_push(hbuf, hidx, rq)
                ring_history(hbuf, hidx, x)
            else:
                for i in range(3):
                    if inp == 2:
                        x[i], x[3 + i], x[6 + i] = rq[i], rqd[i], rqdd[i]
                    elif inp == 3:
                        x[i], x[3 + i], x[6 + i] = q[i], qd[i], a[i]
                    elif inp == 4:
                        x[i], x[3 + i] = rq[i], rqd[i]
                    else:
                        x[i], x[3 + i] = q[i], qd[i]
            # -- weights at the previous activations, then the forward pass
            if primed:
                _update(e, eta, alpha, m, n_in, n_h, n_out, n_r)
            _forward(x, phi, m, n_in, n_h, n_out, n_r)
            _widen_range(phi, pmin, pmax, n_out)
            # -- where the output enters, and the base law
            _output(P, place, base, have, T, half_t, bound, q, qd, rq, rqd, rqdd, tau, phi,
                    ADD, HASD, HASA, FDV, FDR, FDA)
            for k in range(n_out):
                phi_prev[k] = phi[k]
            for i in range(3):
                tau_prev[i] = tau[i]
                q_prev[i] = q[i]
                qd_prev[i] = qd[i]
            pflag[0] = 1.0          # net._primed = True
            hot[0] = 1.0            # controller._have_prev = True
            return 0
        return nn_step
    _STEPS = {}

    def step_for(codes):
        """The compiled fused step of these spec codes (made once per process)."""
        k = _STEPS.get(codes)
        if k is None:
            k = _STEPS[codes] = _make_step(codes)
        return k
else:
    step_for = None


class FusedScheme(ptr.FusedStep):
    """The fused cycle bound to one NeuralScheme (see the module docstring). Callable as
    ``fast(meas, ref, tau_out)``; binding, I/O rebinding and copies: :class:`ptr.FusedStep`."""

    SIZE = S_SIZE
    IO = (S_MQ, S_MQD, S_RQ, S_RQD, S_RQDD, S_TAU)

    def _build(self, t):
        c = self.c
        net = c.net
        mem, n_in, n_h, n_out, n_r = net._packed
        t.put(S_MEM, mem, np.float32, (_nk.layout.py_func(n_in, n_h, n_out, n_r)[15],))
        for slot, v in ((S_NIN, n_in), (S_NH, n_h), (S_NOUT, n_out), (S_NR, n_r)):
            t.put_int(slot, v)
        t.put(S_HBUF, c._hist._buf, np.float64, (c._hist.capacity, 3))
        t.put_int(S_TAPS, c._hist.capacity)
        t.put(S_HIDX, c._hist._idx, np.int64, (3,))
        want = {"qd_hist": 3 * c._hist.capacity, "q_hist": 3 * c._hist.capacity,
                "qd_derivs": 9, "q_derivs": 9, "qd_vel": 6, "q_vel": 6}[c.spec.inputs]
        if want != n_in:
            raise ValueError("fast_rct: network inputs do not match the input spec")
        t.put(S_X, c._x, np.float32, (n_in,))
        t.put(S_E, c._e, np.float32, (n_out,))
        t.put(S_PHI, c._phi, np.float32, (n_out,))
        self._gains = np.array([c.gains.kp, c.gains.kd, c._grad_pd], float)  # writable copies
        for slot, a in ((S_A, c._a), (S_QDP, c._qd_prev), (S_QP, c._q_prev), (S_TAUP, c._tau_prev),
                        (S_V, c._v), (S_C, c._c), (S_QR, c._qr), (S_QDR, c._qdr),
                        (S_QDDR, c._qddr), (S_QRP, c._qr_prev), (S_W3, c._w3),
                        (S_KP, self._gains[0]), (S_KD, self._gains[1]),
                        (S_GRAD, self._gains[2])):
            t.put(slot, a, np.float64, (3,))
        t.put(S_EPS, c._eps, np.float64, (3, 3))
        for slot, a in ((S_PHIP, c._phi_prev), (S_PMIN, c.phi_min), (S_PMAX, c.phi_max)):
            t.put(slot, a, np.float64, (n_out,))
        self._theta = np.array(c.model.theta, float)          # writable copy (fixed values)
        t.put(S_TH, self._theta, np.float64, (6,))
        t.put(S_JP, c._jp, np.float64, (3, 3, 3))
        for slot, a in ((S_TNP, c._tn_prev), (S_TM, c._tm), (S_QM, c._qm), (S_VM, c._vm),
                        (S_U, c._u)):
            t.put(slot, a, np.float64, (3,))
        spec = c.spec
        t.put_int(S_SIG, SIGNAL_CODES[spec.signal])
        t.put_int(S_INP, INPUT_CODES[spec.inputs])
        t.put_int(S_PUSHQ, 1 if spec.inputs == "q_hist" else 0)
        t.put_int(S_FDV, 1 if spec.fd_velocity else 0)
        t.put_int(S_FDR, 1 if getattr(spec, "fd_reference", False) else 0)
        t.put_int(S_FDA, 1 if spec.fd_accel else 0)
        t.put_int(S_BASE, BASES[spec.base])
        t.put_int(S_PLACE, PLACES[spec.place])
        t.put_int(S_NG, len(spec.groups))
        t.put_int(S_ADD, 1 if spec.ref_mode == "add" else 0)
        t.put_int(S_HASD, 1 if "d" in spec.groups else 0)
        t.put_int(S_HASA, 1 if "a" in spec.groups else 0)
        t.put(S_HOT, c._hot, np.float64, (3,))
        t.put(S_PRIMED, net._pflag, np.float64, (1,))
        self._const = np.array([c.period, c.half_t, float(spec.bound)], float)
        t.put(S_CONST, self._const, np.float64, (3,))
        return ptr.entry(step_for(spec_codes(spec) + (n_in, n_h, n_out, n_r)), t.address)

    def _stale(self) -> bool:
        c = self.c
        return not (self._t.same(S_HOT, c._hot) and self._t.same(S_PRIMED, c.net._pflag)
                    and self._t.same(S_MEM, c.net._packed[0]))

    def __call__(self, meas, ref, tau_out):
        io = self._io       # the I/O check inline (no call): rebinding is off the hot path
        if not (self._bound and meas.q is io[0] and meas.qd is io[1] and ref.q is io[2]
                and ref.qd is io[3] and ref.qdd is io[4] and tau_out is io[5]):
            self.prepare(meas, ref, tau_out)
        self._k(self._addr)

    def update(self, t, period, meas, ref, tau_out):
        """The controller's ``update`` while this step is attached (Controller._fast)."""
        io = self._io
        if not (self._bound and meas.q is io[0] and meas.qd is io[1] and ref.q is io[2]
                and ref.qd is io[3] and ref.qdd is io[4] and tau_out is io[5]):
            self.prepare(meas, ref, tau_out)
        self._k(self._addr)


FastRCT = FusedScheme   # the name the first version had
