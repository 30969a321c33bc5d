"""The control executive: read -> update -> write at a fixed period.

One loop for every deployment: the offline simulation runs it with in-memory drivers and a
lockstep clock that advances the plant; the HIL run and the robot use the same loop with CAN and
serial drivers and a real-time clock. Everything is allocated in ``__init__``; a cycle makes no
allocation. A non-finite torque puts the robot in the safe state (zero torque, brake) with a
logged reason, and the loop stops.
"""
from __future__ import annotations

import abc
import logging
import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.controllers.base import Controller, Measurement, Reference
from firmware_py.trajectories import TrajectoryTable

log = logging.getLogger("firmware_py.executive")


class Clock(abc.ABC):
    """Time source and pacing of the loop."""

    @abc.abstractmethod
    def now(self) -> float:
        ...

    @abc.abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return at (or as soon as possible after) time ``t``."""


@jit
def copy_row(src, i, dst):
    for j in range(dst.shape[0]):
        dst[j] = src[i, j]


@jit
def all_finite(a):
    for j in range(a.shape[0]):
        if not math.isfinite(a[j]):
            return False
    return True


class Recorder:
    """Preallocated per-cycle log of the quantities the metrics and plots need."""

    FIELDS = ("q", "qd", "q_d", "qd_d", "qdd_d", "tau")

    def __init__(self, n_steps: int):
        self.n = 0
        self.t = np.zeros(n_steps)
        for f in self.FIELDS:
            setattr(self, f, np.zeros((n_steps, 3)))

    def push(self, t, meas, ref, tau):
        k = self.n
        if k >= self.t.shape[0]:
            return
        self.t[k] = t
        self.q[k] = meas.q
        self.qd[k] = meas.qd
        self.q_d[k] = ref.q
        self.qd_d[k] = ref.qd
        self.qdd_d[k] = ref.qdd
        self.tau[k] = tau
        self.n = k + 1


class Executive:
    """Runs ``controller`` against ``hardware`` along a trajectory table at its period."""

    def __init__(self, controller: Controller, hardware, table: TrajectoryTable, clock: Clock,
                 recorder: Recorder | None = None):
        self.controller = controller
        self.hw = hardware
        self.table = table
        self.clock = clock
        self.period = table.T
        self.recorder = recorder
        self.meas = Measurement()
        self.ref = Reference()
        self.tau = np.zeros(3)
        self.k = 0
        self.stopped_reason: str | None = None

    def _reference(self, k):
        i = k % self.table.n
        copy_row(self.table.q, i, self.ref.q)
        copy_row(self.table.qd, i, self.ref.qd)
        copy_row(self.table.qdd, i, self.ref.qdd)

    def safe_stop(self, reason: str):
        self.tau[:] = 0.0
        self.hw.amplifier.brake()
        self.stopped_reason = reason
        log.error("safe stop at cycle %d: %s", self.k, reason)

    def start(self):
        self.k = 0
        self.stopped_reason = None
        self.meas.seq = self.hw.encoder.read(self.meas.q, self.meas.qd)
        self._reference(0)
        self.controller.reset(self.meas, self.ref)
        self.t0 = self.clock.now()

    def step(self) -> bool:
        """One cycle; False once the loop has stopped."""
        k = self.k
        t = k * self.period
        self.meas.seq = self.hw.encoder.read(self.meas.q, self.meas.qd)       # read
        self._reference(k)
        self.controller.update(t, self.period, self.meas, self.ref, self.tau)  # update
        if not all_finite(self.tau):
            self.safe_stop("NONFINITE_TORQUE: controller output is NaN/Inf")
            return False
        self.hw.amplifier.write(self.tau)                                      # write
        if self.recorder is not None:
            self.recorder.push(t, self.meas, self.ref, self.tau)
        self.k = k + 1
        self.clock.sleep_until(self.t0 + self.k * self.period)
        return True

    def run(self, n_steps: int) -> int:
        self.start()
        for _ in range(n_steps):
            if not self.step():
                break
        return self.k
