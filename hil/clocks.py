"""The HIL run's clocks: lockstep (simulated time, the SYNC handshake paces the loop) and real
time (sleep, then a short spin to each release), both recording per-cycle loop statistics."""
from __future__ import annotations

import time

import numpy as np

from firmware_py.executive import Clock


def _percentiles(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0}
    us = a * 1e6
    return {"n": int(a.size), "mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
            "p90": float(np.percentile(us, 90)), "p99": float(np.percentile(us, 99)),
            "p999": float(np.percentile(us, 99.9)), "max": float(us.max())}


class _LoopStats:
    def __init__(self, capacity: int):
        self.resp = np.zeros(capacity)   # release -> end of the cycle's work (write done)
        self.wake = np.zeros(capacity)   # scheduled release -> actual wake-up
        self.n = 0
        self.nw = 0
        self.overruns = 0
        self.hook = None

    def summary(self) -> dict:
        return {"overruns": self.overruns, "latency_us": _percentiles(self.resp[:self.n]),
                "wake_us": _percentiles(self.wake[:self.nw])}


class HilLockstepClock(Clock, _LoopStats):
    """Simulated time for the executive: never waits (the emulator advances per SYNC)."""

    def __init__(self, period: float, capacity: int):
        _LoopStats.__init__(self, capacity)
        self.period = period
        self.t = 0.0
        self._cycle_start = None

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        w = time.perf_counter()
        if self._cycle_start is not None and self.n < self.resp.shape[0]:
            self.resp[self.n] = w - self._cycle_start
            self.n += 1
        self.t = t
        if self.hook is not None:
            self.hook()
        self._cycle_start = time.perf_counter()

    def begin(self) -> None:
        self._cycle_start = time.perf_counter()


class RealtimeClock(Clock, _LoopStats):
    """Wall-clock pacing: sleep to ``spin_s`` before each release, then spin to it.

    Records per cycle the response time (scheduled release -> the end of the cycle's work, i.e.
    the call of ``sleep_until``) and the wake-up lateness. A call with ``t`` already past is an
    overrun; the executive normally skips ahead to a future deadline itself (and counts it).
    """

    def __init__(self, period: float, capacity: int, spin_s: float = 0.0002):
        _LoopStats.__init__(self, capacity)
        self.period = period
        self.spin_s = spin_s
        self.origin = time.perf_counter()
        self._release = None

    def now(self) -> float:
        return time.perf_counter() - self.origin

    def begin(self) -> None:
        self._release = self.now()

    def sleep_until(self, t: float) -> None:
        now = self.now()
        if self._release is not None and self.n < self.resp.shape[0]:
            self.resp[self.n] = now - self._release
            self.n += 1
        self._release = t
        if self.hook is not None:
            self.hook()
            now = self.now()
        if now > t:
            self.overruns += 1
            self._release = now
            return
        left = t - now - self.spin_s
        if left > 0:
            time.sleep(left)
        while self.now() < t:
            pass
        if self.nw < self.wake.shape[0]:
            self.wake[self.nw] = self.now() - t
            self.nw += 1
