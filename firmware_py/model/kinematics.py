"""Kinematics of the 3-link arm (Appendix B with the SPEC.md sign convention).

    x = C1 (L2 C2 + L3 C23),  y = S1 (L2 C2 + L3 C23),  z = L1 + L2 S2 + L3 S23

(the printed z has "- L3 S23" and j21 has "L3 cos q2": both misprints). Kernels write into the
given ``out`` array and allocate nothing; ``p`` is ``RobotParams.vec``.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError

ELBOW_UP = 0     # q3 <= 0: the elbow sits above the shoulder-tip line
ELBOW_DOWN = 1   # q3 >= 0


@jit
def forward_kinematics(p, q, out):
    L1, L2, L3 = p[0], p[1], p[2]
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    q23 = q[1] + q[2]
    r = L2 * math.cos(q[1]) + L3 * math.cos(q23)
    out[0] = c1 * r
    out[1] = s1 * r
    out[2] = L1 + L2 * math.sin(q[1]) + L3 * math.sin(q23)


@jit
def jacobian(p, q, out):
    """J = dX/dq (B.5-B.6, corrected)."""
    L2, L3 = p[1], p[2]
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    q23 = q[1] + q[2]
    c23, s23 = math.cos(q23), math.sin(q23)
    r = L2 * c2 + L3 * c23          # distance of the tip from axis 1
    rz = L2 * s2 + L3 * s23         # height of the tip above the shoulder
    out[0, 0] = -s1 * r
    out[0, 1] = -c1 * rz
    out[0, 2] = -c1 * L3 * s23
    out[1, 0] = c1 * r
    out[1, 1] = -s1 * rz
    out[1, 2] = -s1 * L3 * s23
    out[2, 0] = 0.0
    out[2, 1] = r
    out[2, 2] = L3 * c23


@jit
def jacobian_dot(p, q, qd, out):
    """dJ/dt (B.7-B.19, corrected), by differentiating :func:`jacobian` along qd."""
    L2, L3 = p[1], p[2]
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    q23 = q[1] + q[2]
    c23, s23 = math.cos(q23), math.sin(q23)
    w1, w2, w23 = qd[0], qd[1], qd[1] + qd[2]
    r = L2 * c2 + L3 * c23
    rz = L2 * s2 + L3 * s23
    rd = -L2 * s2 * w2 - L3 * s23 * w23      # d r / dt
    rzd = L2 * c2 * w2 + L3 * c23 * w23      # d rz / dt
    out[0, 0] = -c1 * w1 * r - s1 * rd
    out[0, 1] = s1 * w1 * rz - c1 * rzd
    out[0, 2] = L3 * (s1 * w1 * s23 - c1 * c23 * w23)
    out[1, 0] = -s1 * w1 * r + c1 * rd
    out[1, 1] = -c1 * w1 * rz - s1 * rzd
    out[1, 2] = -L3 * (c1 * w1 * s23 + s1 * c23 * w23)
    out[2, 0] = 0.0
    out[2, 1] = rd
    out[2, 2] = -L3 * s23 * w23


@jit
def _ik_kernel(p, x, elbow, out):
    """Returns 0 on success, 1 when x is out of reach (out untouched)."""
    L1, L2, L3 = p[0], p[1], p[2]
    r = math.sqrt(x[0] * x[0] + x[1] * x[1])
    h = x[2] - L1
    c3 = (r * r + h * h - L2 * L2 - L3 * L3) / (2.0 * L2 * L3)
    if c3 > 1.0 or c3 < -1.0:
        return 1
    s3 = math.sqrt(max(0.0, 1.0 - c3 * c3))
    if elbow == 0:
        s3 = -s3
    q3 = math.atan2(s3, c3)
    out[0] = math.atan2(x[1], x[0])
    out[1] = math.atan2(h, r) - math.atan2(L3 * s3, L2 + L3 * c3)
    out[2] = q3
    return 0


def inverse_kinematics(p, x, out, elbow: int = ELBOW_UP, margin: float = 0.0):
    """Joint angles for tip position ``x`` (B.3-B.4), ``elbow`` ELBOW_UP (q3 <= 0) or ELBOW_DOWN.

    q1 = atan2(y, x) is the branch with the arm reaching forward (L2 C2 + L3 C23 >= 0). A target
    further than ``(L2 + L3) * (1 - margin)`` from the shoulder, or nearer than ``|L2 - L3|``, raises
    :class:`ConfigError`. A target on axis 1 (r = 0) is refused as well: there q1 is undefined and
    the joint-1 inertia of the thesis model vanishes.
    """
    L1, L2, L3 = p[0], p[1], p[2]
    r = math.hypot(x[0], x[1])
    dist = math.hypot(r, x[2] - L1)
    far, near = (L2 + L3) * (1.0 - margin), abs(L2 - L3)
    if not (math.isfinite(dist) and near <= dist <= far) or r < 1e-9:
        raise ConfigError("target", tuple(round(float(v), 4) for v in x),
                          f"a point {near:.3f} m to {far:.3f} m from the shoulder "
                          f"(0, 0, {L1}) and off joint axis 1")
    if _ik_kernel(p, np.asarray(x, dtype=np.float64), int(elbow), out) != 0:
        raise ConfigError("target", tuple(x), "a reachable point")
    return out


def sensor_rotation(q, out=None):
    """R (3 x 3, columns = sensor axes in the base frame) of the F/T sensor on link 3: x along
    link 3, y along the joint-2/3 axis, z = x cross y."""
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    R = np.empty((3, 3)) if out is None else out
    R[:, 0] = (c1 * c23, s1 * c23, s23)
    R[:, 1] = (-s1, c1, 0.0)
    R[:, 2] = (-c1 * s23, -s1 * s23, c23)
    return R
