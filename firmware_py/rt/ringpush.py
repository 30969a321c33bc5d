"""Allocation-free producer side of :class:`firmware_py.rt.ring.RingBuffer` in ``mode="spsc"``.

``RingBuffer.push`` (spsc) reads and writes its counters from Python (``c[_WRITTEN]``...), and
every such numpy element access creates a numpy scalar object: ~8 Python objects per push,
which the allocator-call counter of :mod:`firmware_py.rt.alloccount` sees (``getallocatedblocks``
does not: they are freed before it is read). These kernels do the same push - same storage,
same counters, same semantics (a full ring drops the *new* record and counts it; never blocks,
never overwrites unread data) - in one compiled call.

Memory ordering: unlike the ring's own kernels these are compiled with ``nogil=False``, so the
whole push (row copy, then the write counter) happens under the GIL. The consumer
(``RingBuffer.drain``) reads the write counter under the GIL and releases slots (read counter)
only after its copy returned, so it never sees a counter ahead of its data and the producer
never overwrites a slot being copied out. Not a second ring: the storage and the consumer are
RingBuffer's; this is the push path it should adopt (``RingBuffer._buf`` / ``_idx`` are read
once, at setup).
"""
from __future__ import annotations

import numpy as np

from firmware_py._jit import NOJIT

if NOJIT:
    def _gil_jit(fn):
        fn.py_func = fn
        return fn
else:
    try:
        import numba

        def _gil_jit(fn):
            return numba.njit(cache=True, nogil=False)(fn)
    except ImportError:  # pragma: no cover
        def _gil_jit(fn):
            fn.py_func = fn
            return fn


@_gil_jit
def spsc_push(buf, ctr, row):
    """Push ``row`` into the spsc ring storage ``buf`` with counters ``ctr`` = [written, read,
    dropped]; False (and dropped += 1) when full."""
    if row.shape[0] != buf.shape[1]:
        raise ValueError("spsc_push: len(row) != ring width")
    cap = buf.shape[0]
    w = ctr[0]
    if w - ctr[1] >= cap:
        ctr[2] += 1
        return False
    s = w % cap
    for c in range(buf.shape[1]):
        buf[s, c] = row[c]
    ctr[0] = w + 1
    return True


@_gil_jit
def spsc_push4(buf, ctr, a, b, c, d):
    """Push the record [a, b, c, d] (4-wide rings, e.g. the safety event queue)."""
    if buf.shape[1] != 4:
        raise ValueError("spsc_push4: the ring must be 4 wide")
    cap = buf.shape[0]
    w = ctr[0]
    if w - ctr[1] >= cap:
        ctr[2] += 1
        return False
    s = w % cap
    buf[s, 0] = a
    buf[s, 1] = b
    buf[s, 2] = c
    buf[s, 3] = d
    ctr[0] = w + 1
    return True


def storage(ring):
    """(buf, ctr) of a spsc RingBuffer, for the kernels above."""
    if ring.mode != "spsc":
        raise ValueError("ringpush: the ring must be mode='spsc'")
    buf, ctr = ring._buf, ring._idx
    assert isinstance(buf, np.ndarray) and ctr.shape == (3,)
    return buf, ctr
