"""Allocation-free in-memory drivers bound to a :class:`hil.plant.Plant`, for wall-clock runs.

The same interfaces as :mod:`drivers.memory`, with two differences that matter to the
real-time benchmarks and the allocation proof (tests/test_alloc_loop.py):

* no Python object per call: ``np.copyto`` instead of ``out[:] = ...`` (a slice assignment
  creates a view object), and an 8-bit wrapping sequence number (CPython caches the ints
  0..256; a counter that grows past 256 allocates a new int every cycle). 8 bits is plenty
  for the safety layer, which only asks "did it change since the last cycle";
* ``step_plant=True``: each ``write`` also integrates the plant over one period under the new
  torque, so a loop paced by :class:`~firmware_py.rt.realtime.RealtimeClock` runs the emulated
  arm in real time with no extra thread (the physics of one period happens "during" the
  sleep that follows).

drivers/memory.py could adopt the first point unchanged (see docs/executive.md).
"""
from __future__ import annotations

import numpy as np

from drivers.base import Amplifier, Encoder, Hardware


class LoopbackEncoder(Encoder):
    def __init__(self, plant):
        self.plant = plant
        self.seq = 0

    def read(self, q_out, qd_out):
        np.copyto(q_out, self.plant.q)
        np.copyto(qd_out, self.plant.qd)
        self.seq = (self.seq + 1) & 0xFF
        return self.seq


class LoopbackAmplifier(Amplifier):
    def __init__(self, plant, step_plant: bool = False):
        self.plant = plant
        self.step_plant = bool(step_plant)
        self.enabled = True
        self.braked = False
        self.writes = 0.0

    def write(self, tau):
        np.copyto(self.plant.tau_cmd, tau)
        self.writes += 1.0
        if self.step_plant:
            self.plant.advance()

    def enable(self):
        self.enabled, self.braked = True, False

    def disable(self):
        self.enabled = False
        self.plant.tau_cmd[:] = 0.0

    def brake(self):
        self.plant.tau_cmd[:] = 0.0
        self.braked = True


def loopback_hardware(plant, step_plant: bool = False) -> Hardware:
    return Hardware(LoopbackEncoder(plant), LoopbackAmplifier(plant, step_plant))
