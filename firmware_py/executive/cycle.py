"""The executive's per-cycle bookkeeping as three compiled kernels over one address table.

:class:`firmware_py.executive.Executive` calls, per cycle (through
:class:`firmware_py.executive.paths.FastPath`):

    action = pre(table, seq, fseq, age, now, fstat)  # reference row k, latency, input checks
    ... controller.update(...) ...
    kind   = nn(table)                          # NN divergence guard (when armed)
    bad    = filt(table)                        # NaN/Inf, following error, clamp, rate limit
    ... amplifier.write(tau) ...
    stop   = post(table, now, end, w0, w1, w2, w3, seq)
             # last command, overrun skip-ahead, watchdog, reaction counts and events,
             # timing ring, telemetry ring, recorder; next deadline in ls[L_DL]

Each takes the address of an int64 table (:class:`~firmware_py.rt.ptr.AddressTable`) holding
the addresses of every array involved, so a call passes only Python ints and floats: no numba
MemInfo per array argument, hence no allocator call, and ~0.2 us per call. The logic is not
duplicated: these kernels call the array kernels of :mod:`firmware_py.safety`,
:mod:`firmware_py.rt.ring`, :mod:`firmware_py.telemetry` and :func:`load_reference` /
:func:`recorder_push` on ``carray`` views. The executive's reference path calls those same
array kernels directly (and is what runs with ``FIRMWARE_PY_NOJIT=1``).

Loop state ``ls`` (float64, cycle counters as floats: integers up to 2^53 exact).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py import safety as _safety
from firmware_py import telemetry as _telemetry
from firmware_py._jit import from_helper, jit
from firmware_py.rt import ring as _ring
from firmware_py.rt.ptr import AVAILABLE, f32p, f64p, gil_jit, i64p

# -- address table slots ---------------------------------------------------------------------------
(P_LS, P_TAB, P_TABN, P_MQ, P_MQD, P_MW, P_RQ, P_RQD, P_RQDD, P_RF, P_LIM, P_ST, P_CNT, P_NCNT,
 P_EVB, P_EVCAP, P_EVC, P_TAU, P_RAW, P_TM, P_TIMB, P_TIMCAP, P_TIMIDX, P_TELB, P_TELCAP, P_TELW,
 P_TELC, P_NN, P_NNN, P_RECC, P_RECCAP, P_REC_T, P_REC_Q, P_REC_QD, P_REC_QR, P_REC_QDR,
 P_REC_QDDR, P_REC_TAU, P_PHI, P_PHIN, P_TH, P_THN, P_NJ, P_SIZE) = range(44)

# -- loop state slots ------------------------------------------------------------------------------
(L_K, L_T, L_T0, L_DL, L_DT, L_TNOW, L_CYC, L_MISSED, L_OVR, L_WDC, L_WDLIM, L_BUDGET, L_LAT,
 L_LATMAX, L_FLAGS, L_MISS_LAST, L_DEC, L_PHASE, L_NNOB, L_NNWB, L_HASTEL, L_HASREC,
 L_SIZE) = range(23)


@jit
def load_reference(tab, kf, q, qd, qdd):
    """Reference sample k of the periodic table (rows [q_d, qd_d, qdd_d], n joints each)."""
    i = np.int64(kf) % tab.shape[0]
    n = q.shape[0]
    for j in range(n):
        q[j] = tab[i, j]
        qd[j] = tab[i, n + j]
        qdd[j] = tab[i, 2 * n + j]


@jit
def recorder_push(cnt, t_arr, q_a, qd_a, qr_a, qdr_a, qddr_a, tau_a, t, q, qd, qr, qdr, qddr, tau):
    k = cnt[0]
    if k >= t_arr.shape[0]:
        return
    t_arr[k] = t
    for j in range(q.shape[0]):
        q_a[k, j] = q[j]
        qd_a[k, j] = qd[j]
        qr_a[k, j] = qr[j]
        qdr_a[k, j] = qdr[j]
        qddr_a[k, j] = qddr[j]
        tau_a[k, j] = tau[j]
    cnt[0] = k + 1


@jit
def overrun(end, nd, T):
    """Deadlines missed when a cycle ends at ``end`` after the next deadline ``nd``: the count
    that puts the new deadline strictly after ``end`` (0.0 when on time)."""
    if end <= nd:
        return 0.0
    m = (end - nd) / T
    return float(math.floor(m)) + 1.0


_DEPS = (_safety, _telemetry, _ring)
_R_WATCHDOG_CYCLE = int(_safety.Reason.WATCHDOG_CYCLE)

if AVAILABLE:
    from numba import carray as numba_carray

    @gil_jit(deps=_DEPS)
    def pre(addr, seq, fseq, age, now, fstat):
        P = numba_carray(i64p(addr), P_SIZE)
        nj = P[P_NJ]
        ls = numba_carray(f64p(P[P_LS]), L_SIZE)
        kf = ls[L_K]
        ls[L_TNOW] = kf * ls[L_T]
        lat = now - ls[L_DL]
        ls[L_LAT] = lat
        if lat > ls[L_LATMAX]:
            ls[L_LATMAX] = lat
        tab = numba_carray(f64p(P[P_TAB]), (P[P_TABN], 3 * nj))
        rq = numba_carray(f64p(P[P_RQ]), nj)
        rqd = numba_carray(f64p(P[P_RQD]), nj)
        rqdd = numba_carray(f64p(P[P_RQDD]), nj)
        load_reference(tab, kf, rq, rqd, rqdd)
        mq = numba_carray(f64p(P[P_MQ]), nj)
        mqd = numba_carray(f64p(P[P_MQD]), nj)
        mw = numba_carray(f64p(P[P_MW]), 6)
        lim = numba_carray(f64p(P[P_LIM]), (5, nj))
        st = numba_carray(f64p(P[P_ST]), _safety._ST_SIZE)
        return _safety.check_inputs_kernel(mq, mqd, mw, lim, st, seq, fseq, age, fstat)

    @gil_jit(deps=_DEPS)
    def nn(addr):
        P = numba_carray(i64p(addr), P_SIZE)
        ls = numba_carray(f64p(P[P_LS]), L_SIZE)
        phi = numba_carray(f32p(P[P_PHI]), P[P_PHIN])
        th = numba_carray(f32p(P[P_TH]), P[P_THN])
        kind = _safety.nn_check(phi, th, ls[L_NNOB], ls[L_NNWB])
        if kind:
            st = numba_carray(f64p(P[P_ST]), _safety._ST_SIZE)
            evb = numba_carray(f64p(P[P_EVB]), (P[P_EVCAP], 4))
            evc = numba_carray(i64p(P[P_EVC]), 3)
            _safety.mark_kernel(st, evb, evc, ls[L_K], _safety._R_NN_DIVERGED, 0.0,
                                float(kind))   # float: post's signature, one compile
        return kind

    @gil_jit(deps=_DEPS)
    def filt(addr):
        P = numba_carray(i64p(addr), P_SIZE)
        nj = P[P_NJ]
        raw = numba_carray(f64p(P[P_RAW]), nj)
        tau = numba_carray(f64p(P[P_TAU]), nj)
        lim = numba_carray(f64p(P[P_LIM]), (5, nj))
        st = numba_carray(f64p(P[P_ST]), _safety._ST_SIZE)
        mq = numba_carray(f64p(P[P_MQ]), nj)
        rq = numba_carray(f64p(P[P_RQ]), nj)
        return _safety.filter_kernel(raw, lim, st, tau, mq, rq)

    @gil_jit(deps=_DEPS)
    def post(addr, now, end, w0, w1, w2, w3, seq):
        P = numba_carray(i64p(addr), P_SIZE)
        nj = P[P_NJ]
        ls = numba_carray(f64p(P[P_LS]), L_SIZE)
        st = numba_carray(f64p(P[P_ST]), _safety._ST_SIZE)
        tau = numba_carray(f64p(P[P_TAU]), nj)
        _safety.sent_kernel(st, tau)
        evb = numba_carray(f64p(P[P_EVB]), (P[P_EVCAP], 4))
        evc = numba_carray(i64p(P[P_EVC]), 3)
        kf = ls[L_K]
        T = ls[L_T]
        work = end - now
        nk = kf + 1.0
        nd = ls[L_T0] + nk * T
        missed = overrun(end, nd, T)
        if missed > 0.0:                  # skip ahead to the first deadline still ahead
            nk += missed
            nd = ls[L_T0] + nk * T
            ls[L_MISSED] += missed
            ls[L_OVR] += 1.0
            _safety.mark_kernel(st, evb, evc, kf, _safety._R_DEADLINE_MISSED, missed, work * 1e6)
        if work > ls[L_BUDGET]:
            ls[L_WDC] += 1.0
            _safety.mark_kernel(st, evb, evc, kf, np.int64(_R_WATCHDOG_CYCLE), work * 1e6,
                                ls[L_BUDGET] * 1e6)
        else:
            ls[L_WDC] = 0.0
        cnt = numba_carray(i64p(P[P_CNT]), P[P_NCNT])
        flags = _safety.end_cycle_kernel(st, cnt, evb, evc, kf)
        tm = numba_carray(f64p(P[P_TM]), 5)
        tm[0] = (w1 - w0) * 1e6
        tm[1] = (w2 - w1) * 1e6
        tm[2] = (w3 - w2) * 1e6
        tm[3] = (w3 - w0) * 1e6
        tm[4] = ls[L_LAT] * 1e6
        timb = numba_carray(f64p(P[P_TIMB]), (P[P_TIMCAP], 5))
        timi = numba_carray(i64p(P[P_TIMIDX]), 3)
        _ring.ring_push(timb, timi, tm)
        t = ls[L_TNOW]
        mq = numba_carray(f64p(P[P_MQ]), nj)
        mqd = numba_carray(f64p(P[P_MQD]), nj)
        rq = numba_carray(f64p(P[P_RQ]), nj)
        rqd = numba_carray(f64p(P[P_RQD]), nj)
        if ls[L_HASTEL] > 0.0:
            go = True
            if ls[L_DEC] > 1.0:
                ls[L_PHASE] += 1.0
                if ls[L_PHASE] < ls[L_DEC]:
                    go = False
                else:
                    ls[L_PHASE] = 0.0
            if go:
                telb = numba_carray(f64p(P[P_TELB]), (P[P_TELCAP], P[P_TELW]))
                telc = numba_carray(i64p(P[P_TELC]), 3)
                raw = numba_carray(f64p(P[P_RAW]), nj)
                mw = numba_carray(f64p(P[P_MW]), 6)
                rf = numba_carray(f64p(P[P_RF]), 3)
                nnv = numba_carray(f32p(P[P_NN]), P[P_NNN])
                _telemetry.record_kernel(telb, telc, t, kf, mq, mqd, rq, rqd, tau, raw, mw, rf,
                                         nnv, tm, missed, flags, seq)
        if ls[L_HASREC] > 0.0:
            n = P[P_RECCAP]
            rqdd = numba_carray(f64p(P[P_RQDD]), nj)
            recorder_push(numba_carray(i64p(P[P_RECC]), 1), numba_carray(f64p(P[P_REC_T]), n),
                          numba_carray(f64p(P[P_REC_Q]), (n, nj)),
                          numba_carray(f64p(P[P_REC_QD]), (n, nj)),
                          numba_carray(f64p(P[P_REC_QR]), (n, nj)),
                          numba_carray(f64p(P[P_REC_QDR]), (n, nj)),
                          numba_carray(f64p(P[P_REC_QDDR]), (n, nj)),
                          numba_carray(f64p(P[P_REC_TAU]), (n, nj)), t, mq, mqd, rq, rqd, rqdd,
                          tau)
        ls[L_K] = nk
        ls[L_DT] = (nk - kf) * T
        ls[L_DL] = nd
        ls[L_CYC] += 1.0
        ls[L_FLAGS] = flags
        ls[L_MISS_LAST] = missed
        return 1 if ls[L_WDC] >= ls[L_WDLIM] else 0
    from numba import types as _t

    _i, _f = _t.int64, _t.float64
    #: what a first run's compile helper (firmware_py._jit.start_helper) compiles into the cache
    #: while the host compiles the controller: the two big ones, in the order FastPath binds
    #: them (paths.py), with its signatures; the host compiles nn and filt (~1.5 s) meanwhile
    HELPER_KERNELS = ((pre, (_i, _i, _i, _f, _f, _i)), (post, (_i, _f, _f, _f, _f, _f, _f, _i)))
    for _k, _sig in HELPER_KERNELS:
        from_helper(_k)
else:   # reference-only build (FIRMWARE_PY_NOJIT=1 / no numba): the executive's array path
    pre = nn = filt = post = None
    HELPER_KERNELS = ()
