"""Compiled pieces of the Cartesian cycle (base.py's sense / joint_accel / torque / finish).

Scalar loops over given buffers (``firmware_py._jit``): nothing allocates, so the fused force
and Cartesian steps (:mod:`firmware_py.force.fused`, :mod:`firmware_py.cartesian.fused`) call
them on arrays rebuilt from an address table. The numpy code of :mod:`.base` stays the
reference; these follow it operation by operation except where numpy calls LAPACK:

* sigma_min(J): sqrt of the smallest eigenvalue of J^T J (closed form for a symmetric 3x3)
  instead of an SVD; agrees to ~1e-15 relative, so the guard's ``s >= sigma0`` decision only
  differs within that distance of sigma0;
* J^-1 r and (J J^T + mu^2 I)^-1 r: Gaussian elimination with partial pivoting, the algorithm
  LAPACK's dgesv runs, in its own rounding order (last-bit differences).

``sc`` (float64 scalars of one controller, slots ``C_*``) holds what the cycle changes that is
not an array: have_prev, singular_events, sigma_seen.
"""
from __future__ import annotations

import math


from firmware_py._jit import jit
from firmware_py.nn import kernels as _nk
from firmware_py.model.dynamics import computed_torque_lumped, inertia_lumped
from firmware_py.model.kinematics import forward_kinematics, jacobian, jacobian_dot
from firmware_py.rt.ring import ring_delayed, ring_push

# sc[] slots shared by every Cartesian controller (force.controllers adds its own after these)
C_HAVE, C_SING, C_SIGMA = 0, 1, 2
C_SIZE = 3


@jit
def load_row(tx, txd, txdd, tf, t, T, periodic, rx, rxd, rxdd, rf):
    """CartesianTable.load: row round(t / T) (periodic: mod n, else clamped) into the reference."""
    n = tx.shape[0]
    k = int(math.floor(t / T + 0.5))
    if periodic:
        k = k % n
    elif k < 0:
        k = 0
    elif k > n - 1:
        k = n - 1
    for i in range(3):
        rx[i] = tx[k, i]
        rxd[i] = txd[k, i]
        rxdd[i] = txdd[k, i]
    rf[0] = tf[k]
    rf[1] = 0.0
    rf[2] = 0.0


@jit
def sense(p, q, qd, rxdd, T, sc, X, Xd, Xdd_m, J, Jd, Xd_prev):
    """X = FK(q), J, Jdot, Xdot = J qdot, Xdd_m = (Xdot - Xdot(t-T)) / T (ref xdd on cycle 1)."""
    forward_kinematics(p, q, X)
    jacobian(p, q, J)
    jacobian_dot(p, q, qd, Jd)
    for i in range(3):
        Xd[i] = J[i, 0] * qd[0] + J[i, 1] * qd[1] + J[i, 2] * qd[2]
    if sc[C_HAVE] > 0.5:
        for i in range(3):
            Xdd_m[i] = Xd[i] - Xd_prev[i]
            Xdd_m[i] = Xdd_m[i] / T
    else:
        for i in range(3):
            Xdd_m[i] = rxdd[i]


@jit
def sigma_min3(J):
    """Smallest singular value of a 3x3 matrix: sqrt(lambda_min(J^T J)), trigonometric roots of
    the symmetric 3x3 eigenproblem (no workspace, no iteration)."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for r in range(3):
        a00 += J[r, 0] * J[r, 0]
        a01 += J[r, 0] * J[r, 1]
        a02 += J[r, 0] * J[r, 2]
        a11 += J[r, 1] * J[r, 1]
        a12 += J[r, 1] * J[r, 2]
        a22 += J[r, 2] * J[r, 2]
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    qm = (a00 + a11 + a22) / 3.0
    if p1 == 0.0:
        lam = min(a00, min(a11, a22))
    else:
        b00, b11, b22 = a00 - qm, a11 - qm, a22 - qm
        p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
        pp = math.sqrt(p2 / 6.0)
        det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02)
               + a02 * (a01 * a12 - b11 * a02))
        r = det / (2.0 * pp * pp * pp)
        if r <= -1.0:
            phi = math.pi / 3.0
        elif r >= 1.0:
            phi = 0.0
        else:
            phi = math.acos(r) / 3.0
        lam = qm + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)   # the smallest root
    return math.sqrt(lam) if lam > 0.0 else 0.0


@jit
def solve3(A, b, out, LU):
    """out <- A^-1 b, Gaussian elimination with partial pivoting (LU: 3x3 scratch)."""
    for i in range(3):
        out[i] = b[i]
        for j in range(3):
            LU[i, j] = A[i, j]
    for c in range(3):
        piv = c
        for r in range(c + 1, 3):
            if abs(LU[r, c]) > abs(LU[piv, c]):
                piv = r
        if piv != c:
            for j in range(3):
                tmp = LU[c, j]
                LU[c, j] = LU[piv, j]
                LU[piv, j] = tmp
            tmp = out[c]
            out[c] = out[piv]
            out[piv] = tmp
        for r in range(c + 1, 3):
            f = LU[r, c] / LU[c, c]
            for j in range(c + 1, 3):
                LU[r, j] -= f * LU[c, j]
            out[r] -= f * out[c]
    for c in range(2, -1, -1):
        s = out[c]
        for j in range(c + 1, 3):
            s -= LU[c, j] * out[j]
        out[c] = s / LU[c, c]


@jit
def joint_accel(J, Jd, qd, V, sigma0, damp, sc, r, out, A, LU):
    """out <- J^-1 (V - Jdot qdot) with the singularity guard (base.joint_accel); False: hold."""
    for i in range(3):
        r[i] = Jd[i, 0] * qd[0] + Jd[i, 1] * qd[1] + Jd[i, 2] * qd[2]
        r[i] = V[i] - r[i]
    s = sigma_min3(J)
    if s < sc[C_SIGMA]:
        sc[C_SIGMA] = s
    if s >= sigma0:
        solve3(J, r, out, LU)
        return True
    sc[C_SING] += 1.0
    if damp:
        mu2 = sigma0 * sigma0 - s * s
        for i in range(3):
            for j in range(3):
                A[i, j] = (J[i, 0] * J[j, 0] + J[i, 1] * J[j, 1] + J[i, 2] * J[j, 2]
                           + (mu2 if i == j else 0.0))
        solve3(A, r, out, LU)       # y = (J J^T + mu^2 I)^-1 r, then out = J^T y
        for i in range(3):
            r[i] = out[i]
        for j in range(3):
            out[j] = J[0, j] * r[0] + J[1, j] * r[1] + J[2, j] * r[2]
        return True
    return False


@jit
def torque(th, q, qd, V, cfg, sc, J, Jd, tau, W, A, LU, tbuf, tidx, qbuf, qidx, D):
    """base.torque without the force feedforward (the caller adds J^T F): tau from the task
    acceleration V. cfg = [sigma0, damp, k_hold, half_t, inner_tdc, delay, lam].
    W rows: r, qdd, qm, vm, w, tau_d, qd_d. Returns 0 (task law), 1 (hold), 2 (non-finite)."""
    finite = True
    for i in range(3):
        if not (math.isfinite(V[i]) and math.isfinite(qd[i])):
            finite = False
        for j in range(3):
            if not math.isfinite(J[i, j]):
                finite = False
    if not finite:
        for i in range(3):
            tau[i] = math.nan     # the executive's safe stop (NONFINITE_TORQUE) takes over
        return 2
    r, qdd, qm, vm, w, tau_d, qd_d = W[0], W[1], W[2], W[3], W[4], W[5], W[6]
    ok = joint_accel(J, Jd, qd, V, cfg[0], cfg[1] > 0.5, sc, r, qdd, A, LU)
    if not ok:                    # hold: brake the joints, no task law
        for i in range(3):
            qdd[i] = qd[i] * -cfg[2]
        computed_torque_lumped(th, q, qd, qdd, tau)
        return 1
    if cfg[4] < 0.5 or sc[C_HAVE] < 0.5:
        h = cfg[3]
        for i in range(3):
            qm[i] = q[i] + h * qd[i] + 0.5 * h * h * qdd[i]
            vm[i] = qd[i] + h * qdd[i]
        computed_torque_lumped(th, qm, vm, qdd, tau)
    else:                         # tau = D^ qdd_cmd + tau(t - lam) - D^ qdd(t - lam)   (8.42)
        k = int(cfg[5]) - 1
        ring_delayed(tbuf, tidx, k, tau_d)
        ring_delayed(qbuf, qidx, k, qd_d)
        if k > 0:                 # qdd(t - lam): the period that tau(t - lam) drove
            ring_delayed(qbuf, qidx, k - 1, qm)
            for i in range(3):
                w[i] = qm[i] - qd_d[i]
                w[i] = w[i] / (cfg[6] / cfg[5])
                w[i] = qdd[i] - w[i]
        else:
            for i in range(3):
                w[i] = qd[i] - qd_d[i]
                w[i] = w[i] / cfg[6]
                w[i] = qdd[i] - w[i]
        inertia_lumped(th, q, D)
        for i in range(3):
            tau[i] = D[i, 0] * w[0] + D[i, 1] * w[1] + D[i, 2] * w[2]
            tau[i] += tau_d[i]
    return 0


@jit
def add_jt(J, F, tau):
    """tau += J^T F (force feedforward or a force-level term)."""
    for j in range(3):
        tau[j] += J[0, j] * F[0] + J[1, j] * F[1] + J[2, j] * F[2]


@jit
def finish(qd, tau, sc, Xd, Xd_prev, qd_prev, tbuf, tidx, qbuf, qidx):
    """End of cycle: remember Xdot, qdot and tau for the next one."""
    for i in range(3):
        Xd_prev[i] = Xd[i]
        qd_prev[i] = qd[i]
    ring_push(tbuf, tidx, tau)
    ring_push(qbuf, qidx, qd)
    sc[C_HAVE] = 1.0


@jit
def nn_step(xr, v, started, eta, alpha, primed, hbuf, hidx, with_force, Ff, fscale, nx, nv,
            nphi, phi, pmin, pmax, mem, n_in, n_h, n_out, n_r):
    """cartesian.nn.NNMixin._nn_step: inputs X_r(t..t-taps+1) [and the scaled force],
    train on v (eta = 0 on the first step) at the previous activations, forward, Phi range."""
    taps = hbuf.shape[0]
    if not started:                       # RingBuffer.fill(xr)
        for r in range(taps):
            for c in range(3):
                hbuf[r, c] = xr[c]
        hidx[1] = taps
    ring_push(hbuf, hidx, xr)
    h = hidx[0] - 1                       # RingBuffer.history into nx[:3 taps]
    if h < 0:
        h += taps
    o = 0
    for m in range(taps):
        for c in range(3):
            nx[o] = hbuf[h, c]
            o += 1
        h -= 1
        if h < 0:
            h += taps
    if with_force:
        for c in range(3):
            nx[3 * taps + c] = Ff[c] * fscale
    for k in range(n_out):
        nv[k] = v[k]
    if primed:
        _nk.update(nv, eta if started else 0.0, alpha, mem, n_in, n_h, n_out, n_r)
    _nk.forward(nx, nphi, mem, n_in, n_h, n_out, n_r)
    for k in range(n_out):
        phi[k] = nphi[k]
    _nk.widen_range(phi, pmin, pmax, n_out)
