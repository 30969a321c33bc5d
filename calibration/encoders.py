"""Encoder homing: zero offset, direction and counts per radian of each joint.

The drives report the motor encoder's index signal in statusword bit 14 (high on
[2 pi k / N, 2 pi k / N + pi / N) of the joint angle, N the gear ratio: the index repeats once
per motor revolution; the rising edge at joint angle 0 is home). Procedure, all joints at once,
with the servo of :class:`calibration.session.Session` (nominal computed torque + PID):

1. direction: hold, then +-delta torque pulses on top of the servo; the sign of the difference
   of the displacements is the counting direction;
2. move to -300 counts (below home: |zero offset| < ~1200 counts, half an index period),
   coarse sweep up at 2 counts per cycle until each joint's index bit rises;
3. back off 40 counts, settle, creep up at 0.1 count per cycle: the first sample with the bit
   high has a true angle in [0, 0.1 count), so its count *is* the zero offset (uncertainty:
   +-0.5 count, the quantisation);
4. counts per radian: the same creep across the next rising edge, 2 pi / N further:
   counts_per_rad = (c2 - c1) N / (2 pi) (uncertainty from +-1 count on each edge).
"""
from __future__ import annotations

import math

import numpy as np

from drivers.can_drives import DEFAULT_COUNTS_PER_RAD

#: PUMA 560 gear ratios (joint 1..3): a data-sheet value the master knows
GEAR_RATIO = (62.61, 107.36, 53.69)


class HomingError(RuntimeError):
    pass


def _creep(s, start_counts, rate_counts, max_cycles, cpr):
    """Ramp each joint's set-point from ``start_counts`` at ``rate_counts`` per cycle until its
    index bit rises; returns the count at the first high sample per joint."""
    found = np.full(3, np.nan)
    qr = start_counts / cpr
    prev = s.index_bits()
    for _ in range(max_cycles):
        active = np.isnan(found)
        if not active.any():
            break
        qr = qr + np.where(active, rate_counts / cpr, 0.0)
        s._qr = qr.copy()
        s.servo(qr, np.where(active, rate_counts / cpr / s.T, 0.0))
        bits = s.index_bits()
        c = s.counts()
        rise = active & bits & ~prev
        found[rise] = np.rint(c[rise])
        prev = bits
    if np.isnan(found).any():
        raise HomingError(f"no index edge on joint(s) {list(np.nonzero(np.isnan(found))[0] + 1)}")
    return found


def home(s, *, gear_ratio=GEAR_RATIO, creep: float = 0.1, coarse: float = 2.0) -> dict:
    """Run the homing procedure on session ``s`` (uncalibrated drives); estimates + uncertainties."""
    cpr = np.full(3, DEFAULT_COUNTS_PER_RAD)
    N = np.array(gear_ratio, float)
    # 1. direction
    s.hold(2.0)             # the integrator learns the unmodelled gravity (payload)
    q0 = s.counts()
    delta = np.array([30.0, 30.0, 10.0])
    disp = []
    for sign in (1.0, -1.0):
        for _ in range(6):
            s.servo(s._qr, extra=sign * delta)
        disp.append(s.counts() - q0)
        s.hold(0.4)
        q0 = s.counts()
    direction = np.sign(disp[0] - disp[1])
    # 2. coarse
    s.move(np.full(3, -300.0) / cpr, 1.0, settle=0.5)
    c_coarse = _creep(s, np.full(3, -300.0), coarse, 1000, cpr)
    # 3. fine
    s.move((c_coarse - 40.0) / cpr, 0.3, settle=0.6)
    c1 = _creep(s, c_coarse - 40.0, creep, 2000, cpr)
    # 4. next index edge
    period = DEFAULT_COUNTS_PER_RAD * 2.0 * math.pi / N
    start2 = c1 + np.rint(period) - 40.0
    s.move(start2 / cpr, 0.8, settle=0.6)
    c2 = _creep(s, start2, creep, 2000, cpr)
    cpr_est = (c2 - c1) * N / (2.0 * math.pi)
    s.move(np.zeros(3), 0.8)
    return {"zero_offset_counts": (c1, np.full(3, 0.5)),
            "counts_per_rad": (cpr_est, math.sqrt(2.0) * N / (2.0 * math.pi)),
            "direction": (direction, np.zeros(3))}
