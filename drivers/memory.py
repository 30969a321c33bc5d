"""In-memory drivers bound to a :class:`hil.plant.Plant`: the offline simulation's hardware.

They implement the same interfaces as the CAN and serial drivers, so the executive and the
controllers cannot tell a simulation from the emulator or the robot. Ideal sensors.

Allocation-free per call (the loop's allocation proof, tests/test_alloc_loop.py, runs on them):
``np.copyto`` instead of ``out[:] = ...`` (a slice assignment creates a view object) and an
8-bit wrapping sequence number (CPython caches the ints 0..256; a counter growing past 256
allocates a new int every cycle). 8 bits is plenty for the safety layer, which only asks "did
it change since the last cycle". ``step_plant=True``: each ``write`` also integrates the plant
over one period under the new torque, so a loop paced by a wall clock runs the emulated arm in
real time with no extra thread.
"""
from __future__ import annotations

import numpy as np

from drivers.base import Amplifier, Encoder, ForceSensor, Hardware, register


@register("encoder", "memory")
class MemoryEncoder(Encoder):
    def __init__(self, plant):
        self.plant = plant
        self.seq = 0

    def read(self, q_out, qd_out):
        np.copyto(q_out, self.plant.q)
        np.copyto(qd_out, self.plant.qd)
        self.seq = (self.seq + 1) & 0xFF
        return self.seq


@register("amplifier", "memory")
class MemoryAmplifier(Amplifier):
    def __init__(self, plant, step_plant: bool = False):
        self.plant = plant
        self.step_plant = bool(step_plant)
        self.enabled = True
        self.braked = False

    def write(self, tau):
        np.copyto(self.plant.tau_cmd, tau)
        if self.step_plant:
            self.plant.advance()

    def enable(self):
        self.enabled, self.braked = True, False

    def disable(self):
        self.enabled = False
        self.plant.tau_cmd.fill(0.0)

    def brake(self):
        self.plant.tau_cmd.fill(0.0)
        self.braked = True


@register("force_sensor", "memory")
class MemoryForceSensor(ForceSensor):
    """Reads the wrench an environment model writes into ``source`` (a length-6 array)."""

    def __init__(self, source: np.ndarray | None = None):
        self.source = np.zeros(6) if source is None else source
        self.seq = 0

    def read(self, wrench_out):
        np.copyto(wrench_out, self.source)
        self.seq = (self.seq + 1) & 0xFF
        return self.seq


def memory_hardware(plant, step_plant: bool = False) -> Hardware:
    return Hardware(MemoryEncoder(plant), MemoryAmplifier(plant, step_plant))
