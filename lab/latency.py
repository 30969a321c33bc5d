"""Offline actuation latency: the lockstep simulation with the new torque acting ``d`` s late.

In real-time HIL (and on the robot) the torque computed from SYNC k's sample reaches the drive
some time d after SYNC k (read -> update -> write -> CAN frame; measured 0.6-0.8 ms in
``nnctl hil --clock realtime``), so over period k -> k+1 the drive holds the *previous* command
for d and the new one for T - d. The lockstep clock of :mod:`lab.simulate` has d = 0.

:class:`LatencyAmplifier` keeps the command the executive wrote as *pending*;
:class:`LatencyClock` integrates the plant for d under the held (old) command, applies the
pending one, and integrates the rest of the period (zero-order hold each side, the
sub-period ``Plant.advance(dt)``). Same executive, same controller code, same drivers' interface:
only where the torque lands in time changes. With d = 0 the sequence of plant calls is exactly
the lockstep simulation's, so :func:`simulate_latency` is bit-identical to
:func:`lab.simulate.simulate` (tests/test_latency.py).
"""
from __future__ import annotations

import numpy as np

from drivers.base import Amplifier, Hardware
from drivers.memory import MemoryEncoder
from firmware_py.controllers.sync_offset import SyncOffsetEncoder
from firmware_py.errors import ConfigError, check_positive
from firmware_py.executive import Executive, Recorder
from firmware_py.model import nominal, true_robot
from hil.plant import Plant
from firmware_py.system.setup import RunSetup, reference_at, tracking_result
from lab.simulate import LockstepClock, _final_meas


class LatencyAmplifier(Amplifier):
    """Holds the written torque until the clock applies it (d after the cycle's sample)."""

    def __init__(self, plant: Plant):
        self.plant = plant
        self.pending = np.zeros(3)
        self.has_pending = False
        self.enabled = True
        self.braked = False

    def write(self, tau):
        np.copyto(self.pending, tau)
        self.has_pending = True

    def apply(self) -> None:
        if self.has_pending:
            np.copyto(self.plant.tau_cmd, self.pending)
            self.has_pending = False

    def enable(self):
        self.enabled, self.braked = True, False

    def disable(self):       # a drive disable acts at once (no transport in between)
        self.enabled = False
        self.pending.fill(0.0)
        self.has_pending = False
        self.plant.tau_cmd.fill(0.0)

    def brake(self):
        self.disable()
        self.braked = True


class LatencyClock(LockstepClock):
    """Lockstep time in which the pending command takes effect ``latency`` s into the period."""

    def __init__(self, plant: Plant, amplifier: LatencyAmplifier, latency: float):
        super().__init__(plant)
        self.amp = amplifier
        self.latency = check_positive("latency", latency, allow_zero=True)
        if self.latency >= plant.period:
            raise ConfigError("latency", latency, f"a number in [0, {plant.period}) s (one period)")

    def sleep_until(self, t: float) -> None:
        d = self.latency
        if d > 0.0 and self.amp.has_pending and t - self.plant.t > d:
            self.plant.advance(d)          # the previous command is still held
        self.amp.apply()
        super().sleep_until(t)


def simulate_latency(controller: str, trajectory: str, *, latency: float = 0.0, gains=None,
                     cycles: int = 2, T: float = 0.005, uncertainty: bool = True,
                     friction=(5.0, 8.0), payload: float = 10.0, options: dict | None = None,
                     keep_log: bool = False, sync_offset: float = 0.0,
                     executive_options: dict | None = None) -> dict:
    """:func:`lab.simulate.simulate` with the actuation latency ``latency`` (s, < T).

    ``sync_offset``: predict the measurement that far ahead
    (:class:`~firmware_py.controllers.sync_offset.SyncOffsetEncoder`; 0: off).
    ``executive_options`` are passed to :class:`~firmware_py.executive.Executive` (e.g. the
    safety configuration). The result has the ``nnctl simulate`` keys plus ``latency``,
    ``sync_offset`` and, after a safe stop, ``stopped_at_s`` (time of the last cycle run).
    """
    setup = RunSetup(controller, trajectory, gains=gains, cycles=cycles, T=T, options=options)
    table, n_steps = setup.table, setup.n_steps
    true_params = true_robot(payload, *friction) if uncertainty else nominal()
    plant = Plant(true_params, T, q0=table.q[0], qd0=table.qd[0])
    amp = LatencyAmplifier(plant)
    clock = LatencyClock(plant, amp, latency)
    enc = MemoryEncoder(plant)
    if sync_offset:
        enc = SyncOffsetEncoder(enc, sync_offset, T)
    hw = Hardware(enc, amp)
    rec = Recorder(n_steps + 1)
    ex = Executive(setup.controller, hw, table, clock, rec, **(executive_options or {}))
    ex.run(n_steps)
    n_run = rec.n
    rec.push(n_steps * T, _final_meas(plant), reference_at(table, n_steps), np.zeros(3))
    out = tracking_result(setup, rec, uncertainty=uncertainty, stopped_reason=ex.stopped_reason,
                          keep_log=keep_log)
    out["latency"] = clock.latency
    out["sync_offset"] = float(sync_offset)
    if ex.stopped_reason is not None:
        out["stopped_at_s"] = round(max(n_run - 1, 0) * T, 6)
    return out
