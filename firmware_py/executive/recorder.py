"""The offline per-cycle log (:class:`Recorder`): preallocated arrays the metrics and plots read."""
from __future__ import annotations

import numpy as np

from firmware_py.executive.cycle import recorder_push


class Recorder:
    """Preallocated per-cycle log of the quantities the metrics and plots need (offline runs;
    real-time runs use :class:`firmware_py.telemetry.Telemetry`)."""

    FIELDS = ("q", "qd", "q_d", "qd_d", "qdd_d", "tau")

    def __init__(self, n_steps: int, joints: int = 3):
        self._cnt = np.zeros(1, np.int64)
        self.t = np.zeros(n_steps)
        for f in self.FIELDS:
            setattr(self, f, np.zeros((n_steps, int(joints))))

    @property
    def n(self) -> int:
        return int(self._cnt[0])

    @n.setter
    def n(self, value: int) -> None:
        self._cnt[0] = value

    def push(self, t, meas, ref, tau):
        recorder_push(self._cnt, self.t, self.q, self.qd, self.q_d, self.qd_d, self.qdd_d,
                      self.tau, t, meas.q, meas.qd, ref.q, ref.qd, ref.qdd, tau)
