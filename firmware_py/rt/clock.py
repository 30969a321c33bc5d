"""The loop's time source and pacing (foundation: no I/O, no firmware imports).

:class:`Clock` is what :class:`firmware_py.executive.Executive` paces with: ``now()`` and
``sleep_until(t)`` on absolute deadlines. Implementations: :class:`firmware_py.rt.realtime.
RealtimeClock` (wall clock, HIL and the robot), the offline ``LockstepClock`` (integrates the
plant during each "sleep") and the HIL harness's lockstep clock (the emulator advances per SYNC).
"""
from __future__ import annotations

import abc


class Clock(abc.ABC):
    """Time source and pacing of the loop."""

    @abc.abstractmethod
    def now(self) -> float:
        ...

    @abc.abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return at (or as soon as possible after) time ``t``."""


class DeadlineClock(Clock):
    """Simulated time with nothing behind it: each sleep jumps to its deadline. For running the
    executive without a plant or wall time (benchmarks of the cycle itself, unit tests)."""

    def __init__(self, t: float = 0.0):
        self.t = float(t)

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        self.t = t
