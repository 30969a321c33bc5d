"""Sync-offset compensation: the measurement predicted to the instant the command will act.

A drive that receives its set-point a known time ``offset`` after the SYNC that sampled the
encoders holds the previous set-point until then; the controller's output acts on the state at
SYNC + offset, not on the sampled one. Real drive stacks compensate the same way (EtherCAT DC
"shift time", CiA 402 interpolated position with a sync offset): predict the state at the
actuation instant and control that. :class:`SyncOffsetEncoder` wraps any encoder and writes

    q^  = q  + offset qd + offset^2 / 2 a
    qd^ = qd + offset a,       a = (qd_k - qd_{k-1}) / T   (mean acceleration of the last period)

into the executive's measurement. It is a measurement stage, not a controller change: every
controller runs unchanged on the predicted state; ``offset = 0`` passes the sample through
untouched (bit-identical). Why a finite-difference a and not the model's D^-1 (tau - h): it needs
no model (Ch. 5 schemes have none), and it contains the true payload and friction; see
docs/schemes.md, "Actuation latency", for the measured effect.

Rules: a repeated sample (same sequence number) is predicted with the last acceleration, it does
not reset it; a non-finite sample passes through unchanged (the safety layer stops on it) and
the next finite one starts over with a = 0. After a missed deadline the sample interval is
(1 + missed) T, so the first acceleration after it is over-estimated once by that factor.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_positive
from firmware_py.rt import ptr

# state slots
_QD_PREV, _ACC, _HAVE, _SEQ, _SIZE = 0, 3, 6, 7, 8


@jit
def sync_offset_predict(q, qd, st, seq, offset, period):
    """Predict (q, qd) in place ``offset`` s ahead; ``st`` (8,) carries qd_prev, a, have, seq."""
    for i in range(3):
        if not (math.isfinite(q[i]) and math.isfinite(qd[i])):
            st[_HAVE] = 0.0
            st[_SEQ] = seq
            return False
    if seq != st[_SEQ]:
        for i in range(3):
            st[_ACC + i] = (qd[i] - st[_QD_PREV + i]) / period if st[_HAVE] > 0.0 else 0.0
            st[_QD_PREV + i] = qd[i]
        st[_HAVE] = 1.0
        st[_SEQ] = seq
    h = 0.5 * offset * offset
    for i in range(3):
        a = st[_ACC + i]
        q[i] = q[i] + offset * qd[i] + h * a
        qd[i] = qd[i] + offset * a
    return True


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit
    def _predict_at(addr, seq, offset, period):
        """:func:`sync_offset_predict` on the arrays of an address table [q, qd, st]: no
        per-call MemInfo (see firmware_py.rt.ptr), so the hot path makes no allocator call."""
        P = carray(ptr.i64p(addr), 3)
        return sync_offset_predict(carray(ptr.f64p(P[0]), 3), carray(ptr.f64p(P[1]), 3),
                                   carray(ptr.f64p(P[2]), _SIZE), seq, offset, period)
else:
    _predict_at = None


class SyncOffsetEncoder:
    """An encoder whose samples are predicted ``offset`` s ahead (see the module docstring).

    ``stamp`` and ``close`` are the wrapped encoder's (``inner``)."""

    def __init__(self, encoder, offset: float, period: float):
        self._enc = encoder
        self.period = check_positive("period", period)
        self.offset = check_positive("sync-offset", offset, allow_zero=True)
        if self.offset >= self.period:
            raise ConfigError("sync-offset", offset,
                              f"a time in [0, {self.period:g}) s (less than one period)")
        self._st = np.zeros(_SIZE)
        self._tab = self._q = self._qd = None
        self._k = None
        if self.offset > 0.0 and _predict_at is not None:
            # compile (or load) now, at configuration: not inside the first control cycle
            self._k = ptr.entry(_predict_at, 0, 1, 0.1, 0.1)
        self.reset()

    def reset(self) -> None:
        self._st[:] = 0.0
        self._st[_SEQ] = -1e9          # no sequence number seen

    def _bind(self, q_out, qd_out) -> None:
        t = self._tab = ptr.AddressTable(3)
        t.put(0, q_out, np.float64, (3,))
        t.put(1, qd_out, np.float64, (3,))
        t.put(2, self._st, np.float64, (_SIZE,))
        self._q, self._qd, self._addr = q_out, qd_out, t.address

    def read(self, q_out, qd_out):
        seq = self._enc.read(q_out, qd_out)
        if self.offset > 0.0:
            if _predict_at is None or type(seq) is not int:
                sync_offset_predict(q_out, qd_out, self._st, seq, self.offset, self.period)
            else:
                if q_out is not self._q or qd_out is not self._qd:
                    self._bind(q_out, qd_out)        # first call, or other buffers
                self._k(self._addr, seq, self.offset, self.period)
        return seq

    # Explicit forwarding, no __getattr__: a class with __getattr__ loses CPython's method-call
    # fast path and every ``enc.read(...)`` then allocates a bound-method object.
    @property
    def inner(self):
        return self._enc

    @property
    def stamp(self):
        """The wrapped encoder's sample time (the executive's sample-age check), if it has one."""
        return getattr(self._enc, "stamp", None)

    def close(self) -> None:
        self._enc.close()
