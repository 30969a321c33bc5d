"""Hardware wrappers the wiring puts between the drivers and the executive."""
from __future__ import annotations

import numpy as np


class OffsetAmplifier:
    """An amplifier whose measured offset (N m, calibration file) is subtracted from every
    command before it goes to the drives; everything else is the wrapped driver's."""

    def __init__(self, amp, offset):
        self._amp = amp
        self._offset = np.array(offset, float)
        self._buf = np.zeros(3)

    def write(self, tau) -> None:
        np.subtract(tau, self._offset, out=self._buf)
        self._amp.write(self._buf)

    def __getattr__(self, name):
        return getattr(self._amp, name)
