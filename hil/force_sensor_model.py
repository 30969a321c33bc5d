"""A wrist force sensor: the true contact force plus bias and zero-mean noise (7.7, Fig. 7.20).

reading = F_e (1 + n_rel) + n_abs + bias, per component, where n_rel is uniform in
[-noise_pct, +noise_pct] (the thesis's "+-5 % force sensor noise" is relative to the force
measurement) and n_abs is uniform in [-noise_abs, +noise_abs] N. Both are zero mean and drawn
from a seeded numpy Generator, once per sample: the same seed gives the same readings.
``sample`` writes the reading into a 6-wrench (torques 0: the tool force acts at the sensor
origin) - typically the ``source`` array of a :class:`drivers.memory.MemoryForceSensor`.
"""
from __future__ import annotations

import numpy as np

from firmware_py.errors import ConfigError, check_range


class ForceSensorModel:
    def __init__(self, noise_pct: float = 0.0, noise_abs: float = 0.0, bias=(0.0, 0.0, 0.0),
                 seed: int = 0):
        self.noise_pct = check_range("noise_pct", noise_pct, 0.0, 1.0)
        self.noise_abs = check_range("noise_abs", noise_abs, 0.0, 1e4)
        b = np.broadcast_to(np.asarray(bias, float), (3,)).copy()
        if not np.all(np.isfinite(b)):
            raise ConfigError("bias", bias, "three finite numbers (N)")
        self.bias = b
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._n = np.zeros(3)

    def reset(self):
        self.rng = np.random.default_rng(self.seed)

    def sample(self, force_true, wrench_out):
        """wrench_out[0:3] <- the reading of ``force_true`` (3,); wrench_out[3:6] <- 0."""
        f = wrench_out[0:3]
        f[:] = force_true
        if self.noise_pct > 0.0:
            self._n[:] = self.rng.uniform(-self.noise_pct, self.noise_pct, 3)
            f *= 1.0 + self._n
        if self.noise_abs > 0.0:
            f += self.rng.uniform(-self.noise_abs, self.noise_abs, 3)
        f += self.bias
        wrench_out[3:6] = 0.0
        return wrench_out
