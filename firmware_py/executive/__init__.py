"""The control executive (firmware): the loop that runs a controller against the drivers.

Parts, each one thing: :mod:`.loop` (the :class:`Executive`: state, the cycle, ``run``),
:mod:`.cycle` (the compiled per-cycle kernels on one address table), :mod:`.paths` (those
kernels bound to an executive, and the array-kernel reference path), :mod:`.stopping` (safe
stop and recovery), :mod:`.report` (timing table and summary), :mod:`.warmup`,
:mod:`.watchdog`, :mod:`.recorder` (offline log), :mod:`.blend` (re-arm blend).
The clock interface lives in the foundation layer (:mod:`firmware_py.rt.clock`).
"""
from __future__ import annotations

from firmware_py.executive.loop import Executive
from firmware_py.executive.recorder import Recorder
from firmware_py.executive.report import TIMING_COLUMNS
from firmware_py.executive.watchdog import Watchdog
from firmware_py.rt.clock import Clock

__all__ = ["Clock", "Executive", "Recorder", "TIMING_COLUMNS", "Watchdog"]
