"""The executive's per-cycle bookkeeping, two interchangeable implementations.

Each cycle the loop (:mod:`firmware_py.executive.loop`) calls, on its path object:

    action = path.pre(seq, fseq, age, now, fstat)   # reference row k, latency, input checks
    kind   = path.nn()                        # NN divergence guard (when armed)
    bad    = path.filt()                      # NaN/Inf, following error, clamp, rate limit
    stop   = path.post(now, w0, w1, w2, w3, seq)   # accounting, rings, recorder, next deadline
    more   = path.blend(kf)                   # re-arm blend of the reference (1 while blending)

:class:`FastPath`: the compiled pointer kernels of :mod:`firmware_py.executive.cycle` on one
address table of every array involved (no numba MemInfo per call: zero allocator calls).
:class:`ReferencePath`: the same array kernels called from Python (what ``FIRMWARE_PY_NOJIT=1``
runs); tests/test_executive.py checks that both give identical torques, records and counts.
"""
from __future__ import annotations

import numpy as np

import firmware_py.executive.cycle as C
from firmware_py.executive.blend import blend_ptr, blend_reference
from firmware_py.executive.cycle import load_reference
from firmware_py.rt import ptr
from firmware_py.safety import (_R_DEADLINE_MISSED, _ST_SIZE, Reason, end_cycle_kernel, mark_kernel,
                                sent_kernel)

_R_WATCHDOG_CYCLE = int(Reason.WATCHDOG_CYCLE)


class FastPath:
    """Address tables + compiled entry points bound to one executive's arrays. Do not rebind
    the executive's ``meas``/``ref`` arrays (or the recorder's/telemetry's) afterwards:
    :meth:`stale` finds a rebinding at ``start()`` and the executive rebuilds."""

    name = "fast"

    def __init__(self, ex):
        t = self.table = ptr.AddressTable(C.P_SIZE)
        s, m, r = ex.safety, ex.meas, ex.ref
        self.meas, self.ref = m, r
        n = ex.n
        t.put(C.P_LS, ex.ls, np.float64, (C.L_SIZE,))
        t.put_int(C.P_TABN, ex._tab.shape[0])
        t.put_int(C.P_NJ, n)
        for slot, a, shape in ((C.P_MQ, m.q, (n,)), (C.P_MQD, m.qd, (n,)),
                               (C.P_MW, m.wrench, (6,)), (C.P_RQ, r.q, (n,)),
                               (C.P_RQD, r.qd, (n,)), (C.P_RQDD, r.qdd, (n,)), (C.P_RF, r.f, (3,)),
                               (C.P_LIM, s.lim, (5, n)), (C.P_ST, s.st, (_ST_SIZE,)),
                               (C.P_EVB, s._evbuf, (s._evbuf.shape[0], 4)),
                               (C.P_TAU, ex.tau, (n,)), (C.P_RAW, ex.tau_raw, (n,)),
                               (C.P_TM, ex._tm, (5,)),
                               (C.P_TIMB, ex.timing._buf, (ex.timing.capacity, 5)),
                               (C.P_TAB, ex._tab, (ex._tab.shape[0], 3 * n))):
            t.put(slot, a, np.float64, shape)
        t.put(C.P_CNT, s.counts, np.int64)
        t.put_int(C.P_NCNT, s.counts.shape[0])
        t.put_int(C.P_EVCAP, s._evbuf.shape[0])
        t.put(C.P_EVC, s._evctr, np.int64)
        t.put_int(C.P_TIMCAP, ex.timing.capacity)
        t.put(C.P_TIMIDX, ex.timing._idx, np.int64)
        self._put_telemetry(t, ex.telemetry, ex._net, n)
        self._put_recorder(t, ex.recorder, n)
        if ex._net is not None:
            t.put(C.P_PHI, ex._net.ws.phi, np.float32)
            t.put_int(C.P_PHIN, ex._net.ws.phi.shape[0])
            t.put(C.P_TH, ex._net.state.theta, np.float32)
            t.put_int(C.P_THN, ex._net.state.theta.shape[0])
        self.addr = a0 = t.address
        # compiled entry points for exactly these argument types (ints and floats)
        self._k_pre = ptr.entry(C.pre, a0, 1, 1, 1.0, 1.0, 1)
        self._k_nn = ptr.entry(C.nn, a0)
        self._k_filt = ptr.entry(C.filt, a0)
        self._k_post = ptr.entry(C.post, a0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1)
        self._now = ex._now
        b = self.btable = ptr.AddressTable(7)
        b.put(0, ex._tab, np.float64, (ex._tab.shape[0], 3 * n))
        b.put_int(1, ex._tab.shape[0])
        b.put_int(6, n)
        for slot, a in ((2, ex._bs), (3, r.q), (4, r.qd), (5, r.qdd)):
            b.put(slot, a)
        self.baddr = b.address
        self._k_blend = ptr.entry(blend_ptr, self.baddr, 1.0)

    @staticmethod
    def _put_telemetry(t, tel, net, n):
        if tel is None:
            return
        from firmware_py.rt.ringpush import storage

        buf, ctr = storage(tel.ring)
        if buf.shape[1] != 16 + 6 * n + tel.n_nn or tel.joints != n:
            raise ValueError(f"telemetry record width does not match the record kernel of {n} "
                             f"joints (use Telemetry.for_controller)")
        t.put(C.P_TELB, buf)
        t.put_int(C.P_TELCAP, buf.shape[0])
        t.put_int(C.P_TELW, buf.shape[1])
        t.put(C.P_TELC, ctr, np.int64)
        nn = net.ws.phi if net is not None else tel._nn
        if nn.shape[0] != tel.n_nn:
            raise ValueError(f"telemetry: {tel.n_nn} nn columns but the network has "
                             f"{nn.shape[0]} outputs (use Telemetry.for_controller)")
        t.put(C.P_NN, nn, np.float32)
        t.put_int(C.P_NNN, nn.shape[0])

    @staticmethod
    def _put_recorder(t, rec, nj):
        if rec is None:
            return
        if rec.q.shape[1] != nj:
            raise ValueError(f"recorder of {rec.q.shape[1]} joints for an executive of {nj}")
        t.put(C.P_RECC, rec._cnt, np.int64)
        t.put_int(C.P_RECCAP, rec.t.shape[0])
        n = rec.t.shape[0]
        t.put(C.P_REC_T, rec.t, np.float64, (n,))
        for slot, a in ((C.P_REC_Q, rec.q), (C.P_REC_QD, rec.qd), (C.P_REC_QR, rec.q_d),
                        (C.P_REC_QDR, rec.qd_d), (C.P_REC_QDDR, rec.qdd_d),
                        (C.P_REC_TAU, rec.tau)):
            t.put(slot, a, np.float64, (n, nj))

    def stale(self, ex) -> bool:
        """True if the executive rebound an array the table points at (start() time)."""
        t, m, r = self.table, ex.meas, ex.ref
        return not (t.same(C.P_MQ, m.q) and t.same(C.P_MQD, m.qd) and t.same(C.P_MW, m.wrench)
                    and t.same(C.P_RQ, r.q) and t.same(C.P_RQD, r.qd)
                    and t.same(C.P_RQDD, r.qdd) and t.same(C.P_RF, r.f))

    def pre(self, seq, fseq, age, now, fstat=0):
        return self._k_pre(self.addr, seq, fseq, age, now, fstat)

    def nn(self):
        return self._k_nn(self.addr)

    def filt(self):
        return self._k_filt(self.addr)

    def post(self, now, w0, w1, w2, w3, seq):
        return self._k_post(self.addr, now, self._now(), w0, w1, w2, w3, seq)

    def blend(self, kf):
        return self._k_blend(self.baddr, kf)


class ReferencePath:
    """The same cycle with the array kernels called from Python (the reference path)."""

    name = "reference"

    def __init__(self, ex):
        self.ex = ex

    def stale(self, ex) -> bool:
        return False

    def pre(self, seq, fseq, age, now, fstat=0):
        ex = self.ex
        ls = ex.ls
        kf = ls.item(C.L_K)
        ls[C.L_TNOW] = kf * ex.period
        lat = now - ls.item(C.L_DL)
        ls[C.L_LAT] = lat
        if lat > ls.item(C.L_LATMAX):
            ls[C.L_LATMAX] = lat
        load_reference(ex._tab, kf, ex.ref.q, ex.ref.qd, ex.ref.qdd)
        return ex.safety.check_inputs(kf, seq, ex.meas, age, fseq, fstat)

    def nn(self):
        ex = self.ex
        return ex.safety.check_nn(ex.ls.item(C.L_K), ex._net)

    def filt(self):
        ex = self.ex
        return not ex.safety.filter(ex.tau_raw, ex.tau, ex.meas.q, ex.ref.q)

    def blend(self, kf):
        ex = self.ex
        return blend_reference(ex._tab, kf, ex._bs, ex.ref.q, ex.ref.qd, ex.ref.qdd)

    def post(self, now, w0, w1, w2, w3, seq) -> bool:
        ex = self.ex
        meas, ref, safety, ls = ex.meas, ex.ref, ex.safety, ex.ls
        kf = ls.item(C.L_K)
        T = ex.period
        t = ls.item(C.L_TNOW)
        lat = ls.item(C.L_LAT)
        end = ex._now()
        st, evb, evc = safety.st, safety._evbuf, safety._evctr
        sent_kernel(st, ex.tau)
        work = end - now
        nk = kf + 1.0
        nd = ex.t0 + nk * T
        missed = C.overrun(end, nd, T)
        if missed > 0.0:
            nk += missed
            nd = ex.t0 + nk * T
            ls[C.L_MISSED] = ls.item(C.L_MISSED) + missed
            ls[C.L_OVR] = ls.item(C.L_OVR) + 1.0
            mark_kernel(st, evb, evc, kf, _R_DEADLINE_MISSED, missed, work * 1e6)
        if work > ls.item(C.L_BUDGET):
            ls[C.L_WDC] = ls.item(C.L_WDC) + 1.0
            mark_kernel(st, evb, evc, kf, _R_WATCHDOG_CYCLE, work * 1e6,
                        ls.item(C.L_BUDGET) * 1e6)
        else:
            ls[C.L_WDC] = 0.0
        flags = end_cycle_kernel(st, safety.counts, evb, evc, kf)
        tm = ex._tm
        tm[0] = (w1 - w0) * 1e6
        tm[1] = (w2 - w1) * 1e6
        tm[2] = (w3 - w2) * 1e6
        tm[3] = (w3 - w0) * 1e6
        tm[4] = lat * 1e6
        ex.timing.push(tm)
        if ex.telemetry is not None:
            ex.telemetry.record(t, kf, meas, ref, ex.tau, ex.tau_raw,
                                None if ex._net is None else ex._net.ws.phi, tm, missed,
                                flags, seq)
        if ex.recorder is not None:
            ex.recorder.push(t, meas, ref, ex.tau)
        ls[C.L_K] = nk
        ls[C.L_DT] = (nk - kf) * T
        ls[C.L_DL] = nd
        ls[C.L_CYC] = ls.item(C.L_CYC) + 1.0
        ls[C.L_FLAGS] = flags
        ls[C.L_MISS_LAST] = missed
        return ls.item(C.L_WDC) >= ls.item(C.L_WDLIM)
