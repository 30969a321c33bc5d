"""In-memory drivers bound to a :class:`hil.plant.Plant`: the offline simulation's hardware.

They implement the same interfaces as the CAN and serial drivers, so the executive and the
controllers cannot tell a simulation from the emulator or the robot. Ideal sensors.
"""
from __future__ import annotations

import numpy as np

from drivers.base import Amplifier, Encoder, ForceSensor, register


@register("encoder", "memory")
class MemoryEncoder(Encoder):
    def __init__(self, plant):
        self.plant = plant
        self.seq = 0

    def read(self, q_out, qd_out):
        q_out[:] = self.plant.q
        qd_out[:] = self.plant.qd
        self.seq += 1
        return self.seq


@register("amplifier", "memory")
class MemoryAmplifier(Amplifier):
    def __init__(self, plant):
        self.plant = plant
        self.enabled = True
        self.braked = False

    def write(self, tau):
        self.plant.command(tau)

    def enable(self):
        self.enabled, self.braked = True, False

    def disable(self):
        self.enabled = False
        self.plant.tau_cmd[:] = 0.0

    def brake(self):
        self.plant.tau_cmd[:] = 0.0
        self.braked = True


@register("force_sensor", "memory")
class MemoryForceSensor(ForceSensor):
    """Reads the wrench an environment model writes into ``source`` (a length-6 array)."""

    def __init__(self, source: np.ndarray | None = None):
        self.source = np.zeros(6) if source is None else source
        self.seq = 0

    def read(self, wrench_out):
        wrench_out[:] = self.source
        self.seq += 1
        return self.seq
