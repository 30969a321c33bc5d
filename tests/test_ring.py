"""RingBuffer: wrap-around, delayed(k), history order, spsc drop accounting, zero allocation."""
from __future__ import annotations

import gc
import itertools
import sys
import threading
import tracemalloc

import numpy as np
import pytest

from firmware_py._jit import NOJIT
from firmware_py.errors import ConfigError
from firmware_py.rt.ring import RingBuffer


# 10,000 calls of the compiled path; the pure-Python reference (FIRMWARE_PY_NOJIT=1) runs ~100x
# slower under tracemalloc, so it gets a shorter window
N_ALLOC = 200 if NOJIT else 10_000


def rows(n, width=3, start=0):
    """Row t = [t, 10 t, 100 t, ...]: every value names the sample it came from."""
    return [np.array([(start + t) * 10.0 ** c for c in range(width)]) for t in range(n)]


# -- delay line ---------------------------------------------------------------------------------

def test_wraparound_and_delayed_up_to_capacity_minus_one():
    cap = 5
    rb = RingBuffer(cap, 3)
    out = np.empty(3)
    data = rows(17)  # more than three full turns
    for t, r in enumerate(data):
        rb.push(r)
        assert len(rb) == min(t + 1, cap) == rb.count
        for k in range(cap):
            rb.delayed(k, out)
            expect = data[t - k] if t - k >= 0 else np.zeros(3)  # never-written rows read as fill
            np.testing.assert_array_equal(out, expect)
    assert rb.pushed == 17
    np.testing.assert_array_equal(rb.newest(out), data[-1])


@pytest.mark.parametrize("k", [-1, 5, 6, 100])
def test_delayed_beyond_capacity_raises(k):
    rb = RingBuffer(5, 3)
    rb.push(np.ones(3))
    with pytest.raises(IndexError):
        rb.delayed(k, np.empty(3))


def test_width_mismatch_raises():
    rb = RingBuffer(4, 3)
    with pytest.raises(ValueError):
        rb.push(np.ones(2))
    with pytest.raises(ValueError):
        rb.delayed(0, np.empty(4))


def test_history_newest_first_flattened():
    rb = RingBuffer(3, 3)
    X = np.empty(9)
    data = rows(7)
    for t, r in enumerate(data):
        rb.push(r)
        if t >= 2:
            rb.history(X)  # [x(t), x(t-1), x(t-2)] as in 4.5.2
            np.testing.assert_array_equal(X, np.concatenate([data[t], data[t - 1], data[t - 2]]))
    short = np.empty(6)  # n = 2 < capacity
    np.testing.assert_array_equal(rb.history(short), np.concatenate([data[6], data[5]]))
    for bad in (np.empty(8), np.empty(12), np.empty(0), np.empty((3, 3))):
        with pytest.raises(ValueError):
            rb.history(bad)


def test_fill_prefills_history_and_marks_full():
    rb = RingBuffer(3, 2)
    rb.fill(np.array([1.0, 2.0]))  # x(t-1) = x(t-2) = x(0) before the first sample
    assert len(rb) == 3
    rb.push(np.array([5.0, 6.0]))
    X = np.empty(6)
    np.testing.assert_array_equal(rb.history(X), [5, 6, 1, 2, 1, 2])
    rb.fill(7)
    np.testing.assert_array_equal(rb.history(X), np.full(6, 7.0))
    rb.clear()
    assert len(rb) == 0 and rb.pushed == 0
    np.testing.assert_array_equal(rb.history(X), np.zeros(6))


def test_tau_delay_line_gives_tau_t_minus_lambda():
    """tau(t - lambda) with lambda = d samples: push tau(t), read delayed(d) (8.8)."""
    d = 4
    rb = RingBuffer(d + 1, 3)
    out = np.empty(3)
    taus = [np.full(3, float(t)) for t in range(20)]
    for t, tau in enumerate(taus):
        rb.push(tau)
        rb.delayed(d, out)
        np.testing.assert_array_equal(out, taus[t - d] if t >= d else 0.0)


def test_typed_storage_and_capacity_one():
    rb = RingBuffer(1, 2, np.int32)
    rb.push(np.array([3, 4]))
    rb.push(np.array([5, 6]))
    out = np.empty(2, np.int32)
    np.testing.assert_array_equal(rb.delayed(0, out), [5, 6])
    assert rb.dtype == np.int32 and len(rb) == 1
    f32 = RingBuffer(2, 2, np.float32)
    f32.push(np.array([0.1, 0.2]))  # float64 row cast on the copy
    assert f32.delayed(0, np.empty(2, np.float32))[0] == np.float32(0.1)


def test_checkpoint_roundtrip():
    a, b = RingBuffer(4, 2), RingBuffer(4, 2)
    for r in rows(6, 2):
        a.push(r)
    b.set_state(a.get_state())
    X1, X2 = np.empty(8), np.empty(8)
    np.testing.assert_array_equal(a.history(X1), b.history(X2))
    with pytest.raises(ConfigError):
        b.set_state({"buf": np.zeros((3, 2)), "idx": np.zeros(3, np.int64)})


@pytest.mark.parametrize("kw", [dict(capacity=0, width=1), dict(capacity=2, width=0),
                                dict(capacity=2.5, width=1), dict(capacity=2, width=1, mode="x"),
                                dict(capacity=2, width=1, dtype=object)])
def test_bad_construction(kw):
    with pytest.raises(ConfigError):
        RingBuffer(**kw)


# -- spsc telemetry -----------------------------------------------------------------------------

def test_spsc_drops_new_records_when_full_and_counts():
    t = RingBuffer(4, 2, mode="spsc")
    data = rows(7, 2)
    accepted = [t.push(r) for r in data]
    assert accepted == [True] * 4 + [False] * 3
    assert t.dropped == 3 and len(t) == 4 and t.pushed == 4
    out = np.zeros((3, 2))
    assert t.drain(out) == 3
    np.testing.assert_array_equal(out, np.array(data[:3]))  # oldest first; the old ones kept
    assert t.push(data[4]) and t.push(data[5])
    big = np.zeros((10, 2))
    assert t.drain(big) == 3
    np.testing.assert_array_equal(big[:3], np.array([data[3], data[4], data[5]]))
    assert t.drain(big) == 0 and len(t) == 0 and t.dropped == 3
    with pytest.raises(RuntimeError):
        t.delayed(0, np.empty(2))
    with pytest.raises(RuntimeError):
        RingBuffer(2, 2).drain(big)
    with pytest.raises(ValueError):
        t.drain(np.zeros(4))


def test_spsc_wraps_many_times():
    t = RingBuffer(3, 1, mode="spsc")
    out = np.zeros((2, 1))
    got = []
    for i in range(50):
        assert t.push(np.array([float(i)]))
        if i % 2:
            n = t.drain(out)
            got.extend(out[:n, 0])
    n = t.drain(out)
    got.extend(out[:n, 0])
    assert got == [float(i) for i in range(50)] and t.dropped == 0


def test_spsc_two_threads_every_record_delivered_or_counted():
    """Producer pushes 0..N-1 as fast as it can; consumer drains concurrently. Every record is
    either received (in order, intact) or counted as dropped; none is duplicated or torn."""
    N, W = 20_000, 4
    t = RingBuffer(64, W, mode="spsc")
    received = []
    done = threading.Event()

    def consumer():
        out = np.zeros((16, W))
        while True:
            finished = done.is_set()
            n = t.drain(out)
            received.extend(out[:n].tolist())
            if finished and n == 0:
                return

    th = threading.Thread(target=consumer)
    th.start()
    row = np.zeros(W)
    for i in range(N):
        row[:] = i
        t.push(row)
    done.set()
    th.join(timeout=20)
    assert not th.is_alive()
    seq = [r[0] for r in received]
    assert all(r == [r[0]] * W for r in received)  # no torn record
    assert seq == sorted(set(seq))  # in order, no duplicates
    assert len(seq) + t.dropped == N


# -- zero allocation ----------------------------------------------------------------------------

def _growth(fn, n):
    """Net memory growth of n calls of fn after warm-up, measured two ways: (blocks, bytes).

    Method: ``gc.collect()`` first (a full collection also empties the free lists, which the
    first calls then refill: that must happen in the warm-up, not in the window), ``gc.disable()``
    so no collection runs inside the window, 200 warm-up calls, then n calls driven by
    ``itertools.repeat`` (a ``range`` loop would itself leave its last int alive).
    ``sys.getallocatedblocks()`` counts live pymalloc blocks of the whole process, so it is read
    only while no other thread runs (blocks = None otherwise: a daemon thread another test or a
    library left behind, e.g. a heartbeat sender, allocates at its own pace). ``tracemalloc``
    counts traced bytes of every Python-level allocation (including numpy's data buffers, which
    numpy reports to tracemalloc) whose traceback passes through this file, i.e. made by fn in
    this thread. Callers compare the growth of n calls against the growth of 0 calls.
    """
    alone = threading.active_count() == 1
    mine = [tracemalloc.Filter(True, __file__)]
    gc.collect()
    gc.disable()
    try:
        for _ in itertools.repeat(None, 200):
            fn()
        b0 = sys.getallocatedblocks()
        for _ in itertools.repeat(None, n):
            fn()
        b1 = sys.getallocatedblocks()
        tracemalloc.start(64)
        try:
            for _ in itertools.repeat(None, 200):
                fn()
            s0 = tracemalloc.take_snapshot().filter_traces(mine)
            for _ in itertools.repeat(None, n):
                fn()
            s1 = tracemalloc.take_snapshot().filter_traces(mine)
        finally:
            tracemalloc.stop()
    finally:
        gc.enable()
    grown = sum(st.size_diff for st in s1.compare_to(s0, "traceback"))
    return (b1 - b0 if alone else None), grown


def assert_allocation_free(fn, n=None):
    n = N_ALLOC if n is None else n
    base = _growth(fn, 0)
    grown = _growth(fn, n)
    assert grown == base, f"{n} calls grew memory by {grown} (blocks, bytes) vs {base} for 0 calls"


def test_push_delayed_history_allocate_nothing():
    rb = RingBuffer(7, 3)
    row, out, X = np.arange(3.0), np.empty(3), np.empty(9)
    push, delayed, history = rb.push, rb.delayed, rb.history
    assert_allocation_free(lambda: push(row))
    assert_allocation_free(lambda: delayed(6, out))
    assert_allocation_free(lambda: history(X))


def test_spsc_push_drain_allocate_nothing():
    t = RingBuffer(8, 5, mode="spsc")
    row, out = np.arange(5.0), np.empty((4, 5))
    assert_allocation_free(lambda: t.push(row))  # mostly dropping once full
    assert t.dropped > 0

    def cycle():
        t.push(row)
        t.drain(out)

    assert_allocation_free(cycle)


def test_allocation_check_detects_a_leak():
    """The method itself: a call that keeps one small object alive per call must fail it."""
    keep = []
    with pytest.raises(AssertionError):
        assert_allocation_free(lambda: keep.append(np.empty(1)), n=100)
