"""Force/torque sensor: bias (tare) and noise level; tool mass and centre of gravity.

* :func:`robust_mean`: per channel, samples further than 4 robust sigmas (1.4826 MAD) from the
  median are rejected, then mean and standard deviation of the rest.
* :func:`bias_and_noise`: with no contact and no tool, the servo holds the home pose; the
  sensor's own tare is cleared and N frames are averaged robustly: bias = mean (uncertainty
  sigma / sqrt(N)), noise level = sigma.
* :func:`tool`: the servo holds P poses of different q2 + q3 (the sensor's orientation about
  the joint-2/3 axis; q1 does not change gravity in the sensor frame); per pose a robust mean.
  In the sensor frame (x along link 3, y along the joint-2/3 axis) gravity is
  g_s = -g (sin q23, 0, cos q23), and the sensed wrench is linear in
  [b_F (3), m, b_T (3), c = m r (3)]: F = b_F + m g_s, T = b_T - [g_s]x c. Least squares over
  the poses gives bias, tool mass m and centre of gravity r = c / m.
"""
from __future__ import annotations

import math

import numpy as np

G = 9.81
#: sensor range for the "% of range" figures (a typical small 6-axis sensor: 100 N / 10 N m)
RANGE = (100.0,) * 3 + (10.0,) * 3


def robust_mean(x, k: float = 4.0):
    """(mean, std, n kept) per column after rejecting |x - median| > k * 1.4826 * MAD."""
    x = np.asarray(x, float)
    med = np.median(x, axis=0)
    mad = 1.4826 * np.median(np.abs(x - med), axis=0)
    mad = np.where(mad > 0, mad, np.finfo(float).tiny)
    keep = np.abs(x - med) <= k * mad
    mean = np.array([x[keep[:, i], i].mean() for i in range(x.shape[1])])
    std = np.array([x[keep[:, i], i].std(ddof=1) for i in range(x.shape[1])])
    return mean, std, keep.sum(0)


def _collect(s, n: int):
    w = np.zeros((n, 6))
    for k in range(n):
        s.hold(s.T)
        w[k] = s.wrench
    return w


def bias_and_noise(s, n: int = 400) -> dict:
    s.hold(1.0)
    mean, std, kept = robust_mean(_collect(s, n))
    return {"bias": (mean, std / np.sqrt(kept)), "noise": (std, std / np.sqrt(2.0 * (kept - 1)))}


def gravity_in_sensor(q) -> np.ndarray:
    q23 = q[1] + q[2]
    return -G * np.array([math.sin(q23), 0.0, math.cos(q23)])


def _rows(gs):
    """(6 x 10) regressor of the wrench in [bF(3), m, bT(3), c(3)]."""
    A = np.zeros((6, 10))
    A[0:3, 0:3] = np.eye(3)
    A[0:3, 3] = gs
    A[3:6, 4:7] = np.eye(3)
    gx, gy, gz = gs
    skew = np.array([[0, -gz, gy], [gz, 0, -gx], [-gy, gx, 0]])
    A[3:6, 7:10] = -skew
    return A


def fit_tool(poses, wrenches, sigmas):
    A = np.vstack([_rows(gravity_in_sensor(q)) for q in poses])
    b = np.concatenate(wrenches)
    wgt = 1.0 / np.concatenate(sigmas)
    theta, *_ = np.linalg.lstsq(A * wgt[:, None], b * wgt, rcond=None)
    cov = np.linalg.inv((A * wgt[:, None]).T @ (A * wgt[:, None]))
    unc = np.sqrt(np.diag(cov))
    m, c = theta[3], theta[7:10]
    r = c / m
    r_unc = np.sqrt(unc[7:10] ** 2 / m**2 + (c * unc[3] / m**2) ** 2)
    bias = np.concatenate([theta[0:3], theta[4:7]])
    bias_unc = np.concatenate([unc[0:3], unc[4:7]])
    return {"bias": (bias, bias_unc), "mass": (m, unc[3]), "cog": (r, r_unc)}


POSES = [(0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.9, 0.4), (0.0, -0.4, -0.3),
         (0.0, -0.8, -0.5), (0.3, 0.3, -1.2), (0.0, 0.2, 0.9), (0.0, -0.6, 0.9)]


def tool(s, poses=POSES, n: int = 150) -> dict:
    qs, ws, sg = [], [], []
    for q in poses:
        s.move(q, 0.8, settle=0.8)
        mean, std, kept = robust_mean(_collect(s, n))
        qs.append(s.q.copy())
        ws.append(mean)
        sg.append(np.maximum(std, 1e-6) / np.sqrt(kept))
    s.move(np.zeros(3), 1.0)
    return fit_tool(qs, ws, sg)
