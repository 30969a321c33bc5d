"""The HIL run's clocks: lockstep (simulated time, the SYNC handshake paces the loop) and real
time (the one :class:`firmware_py.rt.realtime.RealtimeClock`: sleep, then a short spin to each
release), both recording per-cycle loop statistics (:class:`firmware_py.rt.realtime.LoopStats`:
response and wake-up percentiles, overruns, the health hook)."""
from __future__ import annotations

import time

from firmware_py.rt.clock import Clock
from firmware_py.rt.realtime import LoopStats, RealtimeClock


class HilLockstepClock(Clock, LoopStats):
    """Simulated time for the executive: never waits (the emulator advances per SYNC)."""

    def __init__(self, period: float, capacity: int):
        LoopStats.__init__(self, capacity)
        self.period = period
        self.t = 0.0
        self._cycle_start = None

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        w = time.perf_counter()
        if self._cycle_start is not None:
            i = next(self._resp_it, -1)
            if i >= 0:
                self.resp[i] = w - self._cycle_start
        self.t = t
        if self.hook is not None:
            self.hook()
        self._cycle_start = time.perf_counter()

    def begin(self) -> None:
        self._cycle_start = time.perf_counter()


def realtime_clock(period: float, capacity: int, spin_s: float = 0.0002) -> RealtimeClock:
    """The HIL's real-time clock: sleep to ``spin_s`` before each release, then spin to it,
    keeping the statistics of ``capacity`` cycles."""
    return RealtimeClock("spin", spin_s, stats=capacity)
