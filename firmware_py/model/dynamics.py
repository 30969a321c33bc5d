"""Rigid-body dynamics of the 3-link arm, derived from its Lagrangian (docs/model.md).

    D(q) qdd + c(q, qd) + g(q) + tau_f(qd) = tau                               (4.1)

All of D, c and g are linear in the lumped parameters
    A = L2^2 (M2/3 + M3 + mp),  B = L2 L3 (M3/2 + mp),  C = L3^2 (M3/3 + mp),
    G2 = g L2 (M2/2 + M3 + mp), G3 = g L3 (M3/2 + mp),  I1 (link-1 / rotor inertia),
with D11 = I1 + A c2^2 + 2 B c2 c23 + C c23^2, D22 = A + 2 B c3 + C, D23 = B c3 + C, D33 = C,
D12 = D13 = 0, g2 = G2 c2 + G3 c23, g3 = G3 c23. Kernels take ``p = RobotParams.vec`` and write
into ``out``.
"""
from __future__ import annotations

import math

from firmware_py._jit import jit


@jit
def lumped(p, out):
    """[A, B, C, G2, G3, I1] from the packed parameter vector."""
    L2, L3, M2, M3, mp, g = p[1], p[2], p[4], p[5], p[6], p[8]
    out[0] = L2 * L2 * (M2 / 3.0 + M3 + mp)
    out[1] = L2 * L3 * (M3 / 2.0 + mp)
    out[2] = L3 * L3 * (M3 / 3.0 + mp)
    out[3] = g * L2 * (M2 / 2.0 + M3 + mp)
    out[4] = g * L3 * (M3 / 2.0 + mp)
    out[5] = p[7]


@jit
def _terms(th, q, qd):
    """(D11, D22, D23, D33, h1, h2, h3): the inertia entries and h = c + g, shared by every
    dynamics kernel so the formulas exist once."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    s3, c3 = math.sin(q[2]), math.cos(q[2])
    q23 = q[1] + q[2]
    s23, c23 = math.sin(q23), math.cos(q23)
    s223 = math.sin(q[1] + q23)   # s2 c23 + c2 s23
    return terms_at(th, s2, c2, s3, c3, s23, c23, s223, qd)


@jit
def terms_at(th, s2, c2, s3, c3, s23, c23, s223, qd):
    """:func:`_terms` from the sines and cosines of q2, q3, q2 + q3 and 2 q2 + q3 (the plant
    gets them by angle sums, hil/plant.py)."""
    A, B, C, G2, G3, I1 = th[0], th[1], th[2], th[3], th[4], th[5]
    w1, w2, w3 = qd[0], qd[1], qd[2]
    d11 = I1 + A * c2 * c2 + 2.0 * B * c2 * c23 + C * c23 * c23
    d22 = A + 2.0 * B * c3 + C
    d23 = B * c3 + C
    d11_2 = -2.0 * (A * c2 * s2 + B * s223 + C * c23 * s23)   # dD11/dq2
    d11_3 = -2.0 * (B * c2 * s23 + C * c23 * s23)             # dD11/dq3
    h1 = w1 * (d11_2 * w2 + d11_3 * w3)
    h2 = -B * s3 * (2.0 * w2 * w3 + w3 * w3) - 0.5 * d11_2 * w1 * w1 + G2 * c2 + G3 * c23
    h3 = -0.5 * d11_3 * w1 * w1 + B * s3 * w2 * w2 + G3 * c23
    return d11, d22, d23, C, h1, h2, h3


@jit
def inertia_lumped(th, q, out):
    A, B, C, I1 = th[0], th[1], th[2], th[5]
    c2 = math.cos(q[1])
    c3 = math.cos(q[2])
    c23 = math.cos(q[1] + q[2])
    out[0, 0] = I1 + A * c2 * c2 + 2.0 * B * c2 * c23 + C * c23 * c23
    out[0, 1] = 0.0
    out[0, 2] = 0.0
    out[1, 0] = 0.0
    out[2, 0] = 0.0
    out[1, 1] = A + 2.0 * B * c3 + C
    out[1, 2] = B * c3 + C
    out[2, 1] = B * c3 + C
    out[2, 2] = C


@jit
def bias_lumped(th, q, qd, out):
    """h = c(q, qd) + g(q): Coriolis/centrifugal plus gravity torques."""
    _, _, _, _, out[0], out[1], out[2] = _terms(th, q, qd)


@jit
def coriolis_matrix_lumped(th, q, qd, out):
    """C(q, qd) with Christoffel symbols, so that c = C qd and D-dot - 2C is skew-symmetric."""
    A, B, C = th[0], th[1], th[2]
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    s3 = math.sin(q[2])
    q23 = q[1] + q[2]
    s23, c23 = math.sin(q23), math.cos(q23)
    s223 = math.sin(q[1] + q23)
    w1, w2, w3 = qd[0], qd[1], qd[2]
    a = 0.5 * -2.0 * (A * c2 * s2 + B * s223 + C * c23 * s23)   # (1/2) dD11/dq2
    b = 0.5 * -2.0 * (B * c2 * s23 + C * c23 * s23)             # (1/2) dD11/dq3
    e = -B * s3                                                 # dD23/dq3 = (1/2) dD22/dq3
    out[0, 0] = a * w2 + b * w3
    out[0, 1] = a * w1
    out[0, 2] = b * w1
    out[1, 0] = -a * w1
    out[1, 1] = e * w3
    out[1, 2] = e * (w2 + w3)
    out[2, 0] = -b * w1
    out[2, 1] = -e * w2
    out[2, 2] = 0.0


@jit
def regressor_lumped(q, qd, qdd, out):
    """Y(q, qd, qdd) (3 x 6) with D qdd + c + g = Y @ [A, B, C, G2, G3, I1]."""
    s2, c2 = math.sin(q[1]), math.cos(q[1])
    s3, c3 = math.sin(q[2]), math.cos(q[2])
    q23 = q[1] + q[2]
    s23, c23 = math.sin(q23), math.cos(q23)
    s223 = math.sin(q[1] + q23)
    w1, w2, w3 = qd[0], qd[1], qd[2]
    a1, a2, a3 = qdd[0], qdd[1], qdd[2]
    out[0, 0] = c2 * c2 * a1 - 2.0 * c2 * s2 * w1 * w2
    out[0, 1] = 2.0 * c2 * c23 * a1 - 2.0 * s223 * w1 * w2 - 2.0 * c2 * s23 * w1 * w3
    out[0, 2] = c23 * c23 * a1 - 2.0 * c23 * s23 * w1 * (w2 + w3)
    out[0, 3] = 0.0
    out[0, 4] = 0.0
    out[0, 5] = a1
    out[1, 0] = a2 + c2 * s2 * w1 * w1
    out[1, 1] = 2.0 * c3 * a2 + c3 * a3 - s3 * (2.0 * w2 * w3 + w3 * w3) + s223 * w1 * w1
    out[1, 2] = a2 + a3 + c23 * s23 * w1 * w1
    out[1, 3] = c2
    out[1, 4] = c23
    out[1, 5] = 0.0
    out[2, 0] = 0.0
    out[2, 1] = c3 * a2 + c2 * s23 * w1 * w1 + s3 * w2 * w2
    out[2, 2] = a2 + a3 + c23 * s23 * w1 * w1
    out[2, 3] = 0.0
    out[2, 4] = c23
    out[2, 5] = 0.0


@jit
def _friction1(p, i, w, v_eps):
    if v_eps > 0.0:
        sg = math.tanh(w / v_eps)
    else:
        sg = 1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)
    return p[9 + i] * sg + p[12 + i] * w


@jit
def friction(p, qd, v_eps, out):
    """tau_f = Kc sgn(qd) + Kv qd. ``v_eps`` > 0 replaces sgn by tanh(qd / v_eps) (plant only)."""
    for i in range(3):
        out[i] = _friction1(p, i, qd[i], v_eps)


@jit
def computed_torque_lumped(th, q, qd, u, out):
    """tau = D(q) u + h(q, qd) (4.3): also the inverse dynamics when u = qdd."""
    d11, d22, d23, d33, h1, h2, h3 = _terms(th, q, qd)
    out[0] = d11 * u[0] + h1
    out[1] = d22 * u[1] + d23 * u[2] + h2
    out[2] = d23 * u[1] + d33 * u[2] + h3


@jit
def forward_dynamics_lumped(th, p, q, qd, tau, v_eps, d11_floor, out):
    """qdd = D^-1 (tau - h - tau_f) for the plant (friction from ``p``, smoothed by ``v_eps``)."""
    d11, d22, d23, d33, h1, h2, h3 = _terms(th, q, qd)
    if d11 < d11_floor:
        d11 = d11_floor
    r1 = tau[0] - h1 - _friction1(p, 0, qd[0], v_eps)
    r2 = tau[1] - h2 - _friction1(p, 1, qd[1], v_eps)
    r3 = tau[2] - h3 - _friction1(p, 2, qd[2], v_eps)
    out[0] = r1 / d11
    det = d22 * d33 - d23 * d23
    out[1] = (d33 * r2 - d23 * r3) / det
    out[2] = (d22 * r3 - d23 * r2) / det
