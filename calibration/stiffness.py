"""Environment stiffness k_e from a slow press against the surface, through the real drivers.

The emulator (process or thread) holds a contact surface the procedure knows only roughly: a
wall ahead of the tool along ``normal`` (the flat wall of :mod:`hil.environment`: x = 0.55 m,
pushed along +x, tool path at z = 0.50 m), somewhere within ``travel`` of the start point.

1. Hold the start point (``standoff`` before the nominal wall, out of contact) and take the
   F/T bias there (robust mean of ``n_bias`` frames, the sensor's own tare cleared): its
   spread is the noise level sigma of the normal force.
2. Drive the tip set-point along the normal at ``speed`` (Cartesian line, joint set-points by
   inverse kinematics on the nominal model, the session's stiff servo) until the measured
   normal force exceeds ``f_max`` or the set-point has travelled ``travel``; then back off.
   Every cycle records the tip position along the normal, x = n . fk(q_measured), and the
   normal force f = n . R(q) (w - bias) (the sensor streams in its own frame:
   :func:`firmware_py.model.kinematics.sensor_rotation`).
3. In contact (f above max(5 sigma, ``f_min``)) least squares on (7.25) f = k_e x + c: x_e is
   not needed (x_e = -c / k_e comes out as well) because the penetration sweeps from 0 to
   f_max / k_e. Uncertainty: the slope's standard error from the residuals.
"""
from __future__ import annotations

import numpy as np

from calibration.force_sensor import robust_mean
from firmware_py.model.kinematics import sensor_rotation

NORMAL = (1.0, 0.0, 0.0)
START = (0.52, 0.0, 0.50)       # m: 3 cm before the nominal wall at x = 0.55 m


def press(s, *, start=START, normal=NORMAL, travel: float = 0.06, speed: float = 0.008,
          f_max: float = 25.0, n_bias: int = 100):
    """Steps 1-2: (x along n, normal force f, sigma of f) per cycle of the press."""
    n = np.array(normal, float)
    n /= np.linalg.norm(n)
    x0 = np.array(start, float)
    model = s.model
    q_start = model.ik(x0)
    s.move(q_start, 1.0, settle=0.5)
    R = np.empty((3, 3))
    w = np.zeros((n_bias, 6))
    for k in range(n_bias):
        s.hold(s.T)
        w[k] = s.wrench
    bias, std, _ = robust_mean(w)
    sigma = float(np.sqrt(np.sum((n * std[:3]) ** 2)))
    steps = int(round(travel / (speed * s.T)))
    X, F = [], []
    q_r, J, qd_r = q_start.copy(), np.empty((3, 3)), np.empty(3)
    v = speed * n
    for k in range(1, steps + 1):
        xr = x0 + v * (k * s.T)
        model.ik(xr, out=q_r)
        model.jacobian(q_r, out=J)
        qd_r[:] = np.linalg.solve(J, v)
        s._qr = q_r.copy()
        s.servo(q_r, qd_r)
        sensor_rotation(s.q, R)
        f = float(n @ (R @ (s.wrench[:3] - bias[:3])))
        X.append(float(n @ model.fk(s.q)))
        F.append(f)
        if f > f_max:
            break
    s.move(q_start, 1.0)
    return np.array(X), np.array(F), sigma


def fit(X, F, sigma: float, f_min: float = 1.0) -> dict:
    """Step 3: least squares f = k_e x + c over the samples in contact."""
    thr = max(5.0 * sigma, f_min)
    keep = F > thr
    if keep.sum() < 10:
        from firmware_py.errors import ConfigError

        raise ConfigError("environment", int(keep.sum()), "at least 10 samples in contact (no "
                          "surface within the travel, or f_max too low)")
    A = np.column_stack([X[keep], np.ones(int(keep.sum()))])
    theta, *_ = np.linalg.lstsq(A, F[keep], rcond=None)
    r = F[keep] - A @ theta
    cov = np.linalg.inv(A.T @ A) * (r @ r) / max(1, len(r) - 2)
    k, c = float(theta[0]), float(theta[1])
    return {"ke": k, "uncertainty": float(np.sqrt(cov[0, 0])), "x_e": -c / k,
            "samples": int(keep.sum()), "threshold": thr}


def identify(s, **kw) -> dict:
    X, F, sigma = press(s, **kw)
    return fit(X, F, sigma)
