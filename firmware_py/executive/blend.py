"""Rejoining the trajectory after a re-arm: the quintic blend of the reference."""
from __future__ import annotations

import numpy as np

from firmware_py._jit import jit
from firmware_py.rt import ptr


@jit
def blend_reference(tab, kf, bs, q, qd, qdd):
    """Rejoin after a re-arm: q_r = q0 + s(tau) (q_d(k) - q0), tau = (k - k0) / n_b, with the
    quintic s = 10 tau^3 - 15 tau^4 + 6 tau^5 (s' = s'' = 0 at both ends): the reference starts
    at rest at the arm's position q0 and ends on the trajectory with its velocity and
    acceleration, no step in q, qd or qdd. bs = [k0, n_b, T, q0(n)], n joints. Overwrites (q, qd,
    qdd) and returns 1 while blending; 0 (untouched) once tau >= 1."""
    nb = bs[1]
    tau = (kf - bs[0]) / nb
    if tau >= 1.0:
        return 0
    if tau < 0.0:
        tau = 0.0
    i = np.int64(kf) % tab.shape[0]
    tb = nb * bs[2]
    u = 1.0 - tau
    s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * u * u / tb
    dds = 60.0 * tau * u * (1.0 - 2.0 * tau) / (tb * tb)
    n = q.shape[0]
    for j in range(n):
        d = tab[i, j] - bs[3 + j]
        v = tab[i, n + j]
        q[j] = bs[3 + j] + s * d
        qd[j] = s * v + ds * d
        qdd[j] = s * tab[i, 2 * n + j] + 2.0 * ds * v + dds * d
    return 1


if ptr.AVAILABLE:
    from numba import carray as _carray

    @ptr.gil_jit
    def blend_ptr(addr, kf):
        """blend_reference over an address table [tab, rows, bs, ref q, qd, qdd, joints]
        (no MemInfo)."""
        P = _carray(ptr.i64p(addr), 7)
        n = P[6]
        tab = _carray(ptr.f64p(P[0]), (P[1], 3 * n))
        bs = _carray(ptr.f64p(P[2]), 3 + n)
        return blend_reference(tab, kf, bs, _carray(ptr.f64p(P[3]), n),
                               _carray(ptr.f64p(P[4]), n), _carray(ptr.f64p(P[5]), n))
else:
    blend_ptr = None
