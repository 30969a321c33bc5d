"""Amplifier torque constant (gain) and offset per joint, from the drive's current loop.

While the servo holds a pose, a pseudo-random test torque (+-40 % of rated, a new value every
cycle) is added to the command; after each cycle's RxPDO the master reads the drive's torque
actual value (object 0x6077, per mille of rated torque, from the amplifier's current loop) by
an expedited SDO upload. Least squares per joint on actual = gain x commanded + offset, with
the commanded torque as the drive received it (rounded to 1 per mille, as RxPDO1 carries it).
Uncertainties: one standard error of the fit.

The static poses against gravity would measure gain x (gravity torque) only, i.e. the gain
times the unknown payload: the current-loop measurement separates them (docs/calibration.md).
"""
from __future__ import annotations

import numpy as np

from drivers.can_drives import DEFAULT_RATED_TORQUE


def fit_line(x, y):
    """(slope, intercept), (their standard errors) of y = a x + b."""
    A = np.column_stack([x, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ coef
    dof = max(1, len(y) - 2)
    cov = np.linalg.inv(A.T @ A) * (r @ r) / dof
    return coef, np.sqrt(np.diag(cov))


#: test pose: upper arm hanging down, forearm nearly so (little gravity torque: the test torques
#: stay well inside the amplifier's +-3 x rated limit)
POSE = (0.0, -1.45, 0.0)
PEAK_X_RATED = 3.0    # data sheet: samples at the amplifier's current limit are left out


def identify(s, *, n: int = 300, amplitude: float = 0.3, seed: int = 12345) -> dict:
    rated = np.array(s.ds.calibration.rated_torque)
    nominal_rated = np.array(DEFAULT_RATED_TORQUE)
    rng = np.random.default_rng(seed)
    s.move(POSE, 1.5, settle=1.0)
    cmd, act = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(n):
        test = amplitude * nominal_rated * rng.uniform(-1.0, 1.0, 3)
        tau = s.servo_torque(s._qr, extra=test)
        sent = tau - s.offset
        permille = np.array([round(v) for v in 1000.0 * sent / rated])
        s.cycle(tau)
        # the drive applied the set-point at the RPDO: what its current loop produced, 0x6077
        # (TPDO2 of the SYNC that closed this cycle sampled it, same set-point)
        for j in range(3):
            act[k, j] = s.torque_actual_permille(j) * nominal_rated[j] / 1000.0
        cmd[k] = permille * rated / 1000.0
    s.move((0.0, 0.0, 0.0), 1.5, settle=0.2)
    gain, gain_u, off, off_u = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    for j in range(3):
        ok = np.abs(act[:, j]) < 0.99 * PEAK_X_RATED * nominal_rated[j]
        (a, b), (ua, ub) = fit_line(cmd[ok, j], act[ok, j])
        # with a calibrated driver (rated x gain) cmd is already in N m of the calibrated model
        gain[j], off[j] = a * rated[j] / nominal_rated[j], b
        gain_u[j], off_u[j] = ua * rated[j] / nominal_rated[j], ub
    return {"gain": (gain, gain_u), "offset": (off, off_u)}
