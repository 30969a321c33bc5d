"""Rigid-body kinematics and dynamics of any serial arm of n revolute or prismatic joints.

The arm is one flat float64 vector ``P`` (built from a URDF by :mod:`firmware_py.model.urdf`,
which reads it with Pinocchio and checks these kernels against Pinocchio's own algorithms).
The kernels are scalar numba code over ``P`` and a preallocated workspace ``W``: they allocate
nothing and need no Pinocchio at run time.

Layout of ``P`` (kernels use these positions literally; ``HEAD`` and ``BLOCK`` below):

    P[0]            n, the number of joints
    P[1:4]          gravity vector in the base frame (0, 0, -9.81)
    P[4:13]         tip frame in the last body: rotation (row-major 3 x 3)
    P[13:16]        tip frame in the last body: position
    joint i at b = 16 + 27 i:
    P[b]            joint type: 0 revolute, 1 prismatic
    P[b+1:b+10]     placement of joint i's frame in body i-1 (rotation, row-major)
    P[b+10:b+13]    placement position
    P[b+13:b+16]    joint axis (unit vector, joint frame)
    P[b+16]         mass m of body i
    P[b+17:b+20]    first moment h = m c (c: centre of mass, body frame)
    P[b+20:b+26]    rotational inertia about the body origin, body frame: xx, xy, xz, yy, yz, zz
    P[b+26]         armature (reflected rotor inertia) of joint i

Conventions are Pinocchio's: body i's frame is joint i's frame after the joint's motion (a
rotation about the axis through the frame origin, or a translation along it), so the pose of
body i in body i-1 is ``placement * joint(q_i)``. Spatial vectors are [angular; linear] in
these kernels (Featherstone); the Jacobian is [linear; angular] in the base frame at the tip
point (Pinocchio's LOCAL_WORLD_ALIGNED).

Workspace ``W`` (n x WCOLS) per joint i, columns:

    0:9   R, rotation of body i in body i-1        9:12  p, position of body i in body i-1
    12:21 world rotation of body i                 21:24 world position of body i
    24:27 angular velocity (body frame)            27:30 linear velocity of the origin (body)
    30:36 spatial acceleration (body)              36:42 spatial force (body)
    42:52 composite inertia [m, h, I_o]            52:55 world angular velocity
    55:58 world velocity of the body origin        58:61 joint axis in the world frame

Algorithms: recursive Newton-Euler (inverse dynamics, h = c + g), composite rigid body (mass
matrix), Cholesky solve (forward dynamics), forward kinematics, geometric Jacobian and its time
derivative (d/dt of the same matrix: x_ddot = J qdd + Jdot qd).
"""
from __future__ import annotations

import math

from firmware_py._jit import jit

HEAD = 16      # header length of P
BLOCK = 27     # values per joint in P
WCOLS = 61     # workspace columns per joint


def p_size(n: int) -> int:
    return HEAD + BLOCK * n


# -- small 3-vector / 3 x 3 helpers over flat slices (inlined by numba) -----------------------
@jit
def _rt_mul(W, i, x0, x1, x2, o):
    """W[i, o:o+3] <- R_i^T x (R_i = W[i, 0:9], row-major)."""
    W[i, o] = W[i, 0] * x0 + W[i, 3] * x1 + W[i, 6] * x2
    W[i, o + 1] = W[i, 1] * x0 + W[i, 4] * x1 + W[i, 7] * x2
    W[i, o + 2] = W[i, 2] * x0 + W[i, 5] * x1 + W[i, 8] * x2


@jit
def joint_transforms(P, q, W):
    """W[i, 0:12] <- pose (R, p) of body i in body i-1 for every joint."""
    n = int(P[0])
    for i in range(n):
        b = 16 + 27 * i
        ax, ay, az = P[b + 13], P[b + 14], P[b + 15]
        if P[b] == 0.0:                       # revolute: R = Rp Rodrigues(a, q)
            c, s = math.cos(q[i]), math.sin(q[i])
            t = 1.0 - c
            j00, j01, j02 = c + t * ax * ax, t * ax * ay - s * az, t * ax * az + s * ay
            j10, j11, j12 = t * ax * ay + s * az, c + t * ay * ay, t * ay * az - s * ax
            j20, j21, j22 = t * ax * az - s * ay, t * ay * az + s * ax, c + t * az * az
            for r in range(3):
                p0, p1, p2 = P[b + 1 + 3 * r], P[b + 2 + 3 * r], P[b + 3 + 3 * r]
                W[i, 3 * r] = p0 * j00 + p1 * j10 + p2 * j20
                W[i, 3 * r + 1] = p0 * j01 + p1 * j11 + p2 * j21
                W[i, 3 * r + 2] = p0 * j02 + p1 * j12 + p2 * j22
                W[i, 9 + r] = P[b + 10 + r]
        else:                                 # prismatic: R = Rp, p = pp + Rp a q
            d = q[i]
            for r in range(3):
                p0, p1, p2 = P[b + 1 + 3 * r], P[b + 2 + 3 * r], P[b + 3 + 3 * r]
                W[i, 3 * r] = p0
                W[i, 3 * r + 1] = p1
                W[i, 3 * r + 2] = p2
                W[i, 9 + r] = P[b + 10 + r] + (p0 * ax + p1 * ay + p2 * az) * d


@jit
def world_poses(P, W):
    """W[i, 12:24] <- world pose of body i, W[i, 58:61] <- world joint axis (needs
    :func:`joint_transforms`)."""
    n = int(P[0])
    for i in range(n):
        b = 16 + 27 * i
        if i == 0:
            for k in range(12):
                W[0, 12 + k] = W[0, k]
        else:
            for r in range(3):
                for c in range(3):
                    W[i, 12 + 3 * r + c] = (W[i - 1, 12 + 3 * r] * W[i, c]
                                            + W[i - 1, 13 + 3 * r] * W[i, 3 + c]
                                            + W[i - 1, 14 + 3 * r] * W[i, 6 + c])
                W[i, 21 + r] = (W[i - 1, 21 + r] + W[i - 1, 12 + 3 * r] * W[i, 9]
                                + W[i - 1, 13 + 3 * r] * W[i, 10]
                                + W[i - 1, 14 + 3 * r] * W[i, 11])
        ax, ay, az = P[b + 13], P[b + 14], P[b + 15]
        for r in range(3):
            W[i, 58 + r] = (W[i, 12 + 3 * r] * ax + W[i, 13 + 3 * r] * ay
                            + W[i, 14 + 3 * r] * az)


@jit
def tip_pose(P, W, out_R, out_p):
    """World pose of the tip frame (needs :func:`world_poses`)."""
    k = int(P[0]) - 1
    for r in range(3):
        for c in range(3):
            out_R[r, c] = (W[k, 12 + 3 * r] * P[4 + c] + W[k, 13 + 3 * r] * P[7 + c]
                           + W[k, 14 + 3 * r] * P[10 + c])
        out_p[r] = (W[k, 21 + r] + W[k, 12 + 3 * r] * P[13] + W[k, 13 + 3 * r] * P[14]
                    + W[k, 14 + 3 * r] * P[15])


@jit
def forward_kinematics(P, q, W, out_R, out_p):
    """Tip pose (rotation out_R 3 x 3, position out_p) at q."""
    joint_transforms(P, q, W)
    world_poses(P, W)
    tip_pose(P, W, out_R, out_p)


@jit
def _body_inertia_times(P, b, wx, wy, wz, vx, vy, vz, out, i, o):
    """out[i, o:o+6] <- I [w; v] = [I_o w + h x v; m v - h x w] for the body whose block is b."""
    m, hx, hy, hz = P[b + 16], P[b + 17], P[b + 18], P[b + 19]
    ixx, ixy, ixz = P[b + 20], P[b + 21], P[b + 22]
    iyy, iyz, izz = P[b + 23], P[b + 24], P[b + 25]
    out[i, o] = ixx * wx + ixy * wy + ixz * wz + (hy * vz - hz * vy)
    out[i, o + 1] = ixy * wx + iyy * wy + iyz * wz + (hz * vx - hx * vz)
    out[i, o + 2] = ixz * wx + iyz * wy + izz * wz + (hx * vy - hy * vx)
    out[i, o + 3] = m * vx - (hy * wz - hz * wy)
    out[i, o + 4] = m * vy - (hz * wx - hx * wz)
    out[i, o + 5] = m * vz - (hx * wy - hy * wx)


@jit
def rnea_transformed(P, qd, qdd, gscale, W, tau):
    """tau <- M qdd + c(q, qd) + gscale g(q) (+ armature qdd), with W[:, 0:12] already set for
    q (:func:`joint_transforms`). Recursive Newton-Euler, body frames."""
    n = int(P[0])
    for i in range(n):
        b = 16 + 27 * i
        ax, ay, az = P[b + 13], P[b + 14], P[b + 15]
        rev = P[b] == 0.0
        if i == 0:
            pw0 = pw1 = pw2 = pv0 = pv1 = pv2 = pa0 = pa1 = pa2 = 0.0
            pl0, pl1, pl2 = -gscale * P[1], -gscale * P[2], -gscale * P[3]
        else:
            pw0, pw1, pw2 = W[i - 1, 24], W[i - 1, 25], W[i - 1, 26]
            pv0, pv1, pv2 = W[i - 1, 27], W[i - 1, 28], W[i - 1, 29]
            pa0, pa1, pa2 = W[i - 1, 30], W[i - 1, 31], W[i - 1, 32]
            pl0, pl1, pl2 = W[i - 1, 33], W[i - 1, 34], W[i - 1, 35]
        px, py, pz = W[i, 9], W[i, 10], W[i, 11]
        # velocity: w = R^T w_p + S_w qd, v = R^T (v_p + w_p x p) + S_v qd
        _rt_mul(W, i, pw0, pw1, pw2, 24)
        _rt_mul(W, i, pv0 + pw1 * pz - pw2 * py, pv1 + pw2 * px - pw0 * pz,
                pv2 + pw0 * py - pw1 * px, 27)
        _rt_mul(W, i, pa0, pa1, pa2, 30)
        _rt_mul(W, i, pl0 + pa1 * pz - pa2 * py, pl1 + pa2 * px - pa0 * pz,
                pl2 + pa0 * py - pa1 * px, 33)
        sd, sa = qd[i], qdd[i]
        wx, wy, wz = W[i, 24], W[i, 25], W[i, 26]
        if rev:
            # w += a qd; acceleration += S qdd + v x (S qd), with S qd = [a qd; 0]
            W[i, 30] += ax * sa + (wy * az - wz * ay) * sd
            W[i, 31] += ay * sa + (wz * ax - wx * az) * sd
            W[i, 32] += az * sa + (wx * ay - wy * ax) * sd
            vx, vy, vz = W[i, 27], W[i, 28], W[i, 29]
            W[i, 33] += (vy * az - vz * ay) * sd
            W[i, 34] += (vz * ax - vx * az) * sd
            W[i, 35] += (vx * ay - vy * ax) * sd
            W[i, 24] += ax * sd
            W[i, 25] += ay * sd
            W[i, 26] += az * sd
        else:
            W[i, 33] += ax * sa + (wy * az - wz * ay) * sd
            W[i, 34] += ay * sa + (wz * ax - wx * az) * sd
            W[i, 35] += az * sa + (wx * ay - wy * ax) * sd
            W[i, 27] += ax * sd
            W[i, 28] += ay * sd
            W[i, 29] += az * sd
        wx, wy, wz = W[i, 24], W[i, 25], W[i, 26]
        vx, vy, vz = W[i, 27], W[i, 28], W[i, 29]
        # f = I a + v x* (I v); the momentum I v is kept in W[i, 42:48] for a moment
        _body_inertia_times(P, b, W[i, 30], W[i, 31], W[i, 32], W[i, 33], W[i, 34], W[i, 35],
                            W, i, 36)
        _body_inertia_times(P, b, wx, wy, wz, vx, vy, vz, W, i, 42)
        ha0, ha1, ha2, hl0, hl1, hl2 = W[i, 42], W[i, 43], W[i, 44], W[i, 45], W[i, 46], W[i, 47]
        W[i, 36] += wy * ha2 - wz * ha1 + vy * hl2 - vz * hl1
        W[i, 37] += wz * ha0 - wx * ha2 + vz * hl0 - vx * hl2
        W[i, 38] += wx * ha1 - wy * ha0 + vx * hl1 - vy * hl0
        W[i, 39] += wy * hl2 - wz * hl1
        W[i, 40] += wz * hl0 - wx * hl2
        W[i, 41] += wx * hl1 - wy * hl0
    for i in range(n - 1, -1, -1):
        b = 16 + 27 * i
        ax, ay, az = P[b + 13], P[b + 14], P[b + 15]
        if P[b] == 0.0:
            tau[i] = ax * W[i, 36] + ay * W[i, 37] + az * W[i, 38] + P[b + 26] * qdd[i]
        else:
            tau[i] = ax * W[i, 39] + ay * W[i, 40] + az * W[i, 41] + P[b + 26] * qdd[i]
        if i > 0:
            # parent force += X^T f: f_L' = R f_L, f_A' = R f_A + p x (R f_L)
            fa0, fa1, fa2 = W[i, 36], W[i, 37], W[i, 38]
            fl0, fl1, fl2 = W[i, 39], W[i, 40], W[i, 41]
            r0 = W[i, 0] * fl0 + W[i, 1] * fl1 + W[i, 2] * fl2
            r1 = W[i, 3] * fl0 + W[i, 4] * fl1 + W[i, 5] * fl2
            r2 = W[i, 6] * fl0 + W[i, 7] * fl1 + W[i, 8] * fl2
            px, py, pz = W[i, 9], W[i, 10], W[i, 11]
            W[i - 1, 36] += (W[i, 0] * fa0 + W[i, 1] * fa1 + W[i, 2] * fa2) + py * r2 - pz * r1
            W[i - 1, 37] += (W[i, 3] * fa0 + W[i, 4] * fa1 + W[i, 5] * fa2) + pz * r0 - px * r2
            W[i - 1, 38] += (W[i, 6] * fa0 + W[i, 7] * fa1 + W[i, 8] * fa2) + px * r1 - py * r0
            W[i - 1, 39] += r0
            W[i - 1, 40] += r1
            W[i - 1, 41] += r2


@jit
def rnea(P, q, qd, qdd, W, tau):
    """Inverse dynamics tau = M(q) qdd + c(q, qd) + g(q) (armature included, no friction)."""
    joint_transforms(P, q, W)
    rnea_transformed(P, qd, qdd, 1.0, W, tau)


@jit
def _inertia_to_parent(W, i):
    """W[i-1, 42:52] += composite inertia of body i (W[i, 42:52]) expressed in body i-1."""
    m = W[i, 42]
    h0, h1, h2 = W[i, 43], W[i, 44], W[i, 45]
    px, py, pz = W[i, 9], W[i, 10], W[i, 11]
    # R h
    rh0 = W[i, 0] * h0 + W[i, 1] * h1 + W[i, 2] * h2
    rh1 = W[i, 3] * h0 + W[i, 4] * h1 + W[i, 5] * h2
    rh2 = W[i, 6] * h0 + W[i, 7] * h1 + W[i, 8] * h2
    # R I R^T, I symmetric from (xx, xy, xz, yy, yz, zz)
    i00, i01, i02 = W[i, 46], W[i, 47], W[i, 48]
    i11, i12, i22 = W[i, 49], W[i, 50], W[i, 51]
    pp = px * px + py * py + pz * pz
    ph = px * rh0 + py * rh1 + pz * rh2
    sh = m * pp + 2.0 * ph
    pv = (px, py, pz)
    rv = (rh0, rh1, rh2)
    col = 0
    for r in range(3):
        # row r of R I
        a0 = W[i, 3 * r] * i00 + W[i, 3 * r + 1] * i01 + W[i, 3 * r + 2] * i02
        a1 = W[i, 3 * r] * i01 + W[i, 3 * r + 1] * i11 + W[i, 3 * r + 2] * i12
        a2 = W[i, 3 * r] * i02 + W[i, 3 * r + 1] * i12 + W[i, 3 * r + 2] * i22
        for c in range(r, 3):
            v = a0 * W[i, 3 * c] + a1 * W[i, 3 * c + 1] + a2 * W[i, 3 * c + 2]
            v += -m * pv[r] * pv[c] - (pv[r] * rv[c] + rv[r] * pv[c])
            if r == c:
                v += sh
            W[i - 1, 46 + col] += v
            col += 1
    W[i - 1, 42] += m
    W[i - 1, 43] += rh0 + m * px
    W[i - 1, 44] += rh1 + m * py
    W[i - 1, 45] += rh2 + m * pz


@jit
def crba_transformed(P, W, M):
    """M <- joint-space inertia matrix (armature on the diagonal), W[:, 0:12] already set."""
    n = int(P[0])
    for i in range(n):
        b = 16 + 27 * i
        for k in range(10):
            W[i, 42 + k] = P[b + 16 + k]
    for i in range(n - 1, -1, -1):
        b = 16 + 27 * i
        ax, ay, az = P[b + 13], P[b + 14], P[b + 15]
        m, h0, h1, h2 = W[i, 42], W[i, 43], W[i, 44], W[i, 45]
        i00, i01, i02 = W[i, 46], W[i, 47], W[i, 48]
        i11, i12, i22 = W[i, 49], W[i, 50], W[i, 51]
        if P[b] == 0.0:     # F = Ic [a; 0] = [I a; -h x a]
            fa0 = i00 * ax + i01 * ay + i02 * az
            fa1 = i01 * ax + i11 * ay + i12 * az
            fa2 = i02 * ax + i12 * ay + i22 * az
            fl0, fl1, fl2 = -(h1 * az - h2 * ay), -(h2 * ax - h0 * az), -(h0 * ay - h1 * ax)
            M[i, i] = ax * fa0 + ay * fa1 + az * fa2 + P[b + 26]
        else:               # F = Ic [0; a] = [h x a; m a]
            fa0, fa1, fa2 = h1 * az - h2 * ay, h2 * ax - h0 * az, h0 * ay - h1 * ax
            fl0, fl1, fl2 = m * ax, m * ay, m * az
            M[i, i] = ax * fl0 + ay * fl1 + az * fl2 + P[b + 26]
        j = i
        while j > 0:
            # F <- X_j^T F (into body j-1)
            r0 = W[j, 0] * fl0 + W[j, 1] * fl1 + W[j, 2] * fl2
            r1 = W[j, 3] * fl0 + W[j, 4] * fl1 + W[j, 5] * fl2
            r2 = W[j, 6] * fl0 + W[j, 7] * fl1 + W[j, 8] * fl2
            px, py, pz = W[j, 9], W[j, 10], W[j, 11]
            g0 = W[j, 0] * fa0 + W[j, 1] * fa1 + W[j, 2] * fa2 + py * r2 - pz * r1
            g1 = W[j, 3] * fa0 + W[j, 4] * fa1 + W[j, 5] * fa2 + pz * r0 - px * r2
            g2 = W[j, 6] * fa0 + W[j, 7] * fa1 + W[j, 8] * fa2 + px * r1 - py * r0
            fa0, fa1, fa2, fl0, fl1, fl2 = g0, g1, g2, r0, r1, r2
            j -= 1
            bj = 16 + 27 * j
            bx, by, bz = P[bj + 13], P[bj + 14], P[bj + 15]
            if P[bj] == 0.0:
                v = bx * fa0 + by * fa1 + bz * fa2
            else:
                v = bx * fl0 + by * fl1 + bz * fl2
            M[i, j] = v
            M[j, i] = v
        if i > 0:
            _inertia_to_parent(W, i)


@jit
def mass_matrix(P, q, W, M):
    """M(q) (n x n), armature included."""
    joint_transforms(P, q, W)
    crba_transformed(P, W, M)


@jit
def cholesky_solve(M, rhs, out):
    """out <- M^-1 rhs for symmetric positive definite M, factored in place (M's lower
    triangle becomes L, its upper triangle is left as it was). Returns the smallest pivot."""
    n = M.shape[0]
    piv = math.inf
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        if s < piv:
            piv = s
        d = math.sqrt(s) if s > 0.0 else 1e-300
        M[j, j] = d
        for r in range(j + 1, n):
            t = M[j, r]            # upper triangle still holds the original entry
            for k in range(j):
                t -= M[r, k] * M[j, k]
            M[r, j] = t / d
    for r in range(n):
        t = rhs[r]
        for k in range(r):
            t -= M[r, k] * out[k]
        out[r] = t / M[r, r]
    for r in range(n - 1, -1, -1):
        t = out[r]
        for k in range(r + 1, n):
            t -= M[k, r] * out[k]
        out[r] = t / M[r, r]
    return piv


@jit
def forward_dynamics(P, q, qd, tau, W, M, h, out):
    """out <- qdd = M(q)^-1 (tau - c(q, qd) - g(q)); M and h are scratch (n x n, n).
    Returns the smallest Cholesky pivot (> 0 for a positive definite M)."""
    n = int(P[0])
    joint_transforms(P, q, W)
    for i in range(n):
        out[i] = 0.0
    rnea_transformed(P, qd, out, 1.0, W, h)
    for i in range(n):
        h[i] = tau[i] - h[i]
    crba_transformed(P, W, M)
    return cholesky_solve(M, h, out)


@jit
def jacobian(P, q, W, J):
    """J (6 x n) <- [linear; angular] Jacobian of the tip in the base frame."""
    n = int(P[0])
    joint_transforms(P, q, W)
    world_poses(P, W)
    k = n - 1
    t0 = W[k, 21] + W[k, 12] * P[13] + W[k, 13] * P[14] + W[k, 14] * P[15]
    t1 = W[k, 22] + W[k, 15] * P[13] + W[k, 16] * P[14] + W[k, 17] * P[15]
    t2 = W[k, 23] + W[k, 18] * P[13] + W[k, 19] * P[14] + W[k, 20] * P[15]
    for i in range(n):
        z0, z1, z2 = W[i, 58], W[i, 59], W[i, 60]
        if P[16 + 27 * i] == 0.0:
            d0, d1, d2 = t0 - W[i, 21], t1 - W[i, 22], t2 - W[i, 23]
            J[0, i] = z1 * d2 - z2 * d1
            J[1, i] = z2 * d0 - z0 * d2
            J[2, i] = z0 * d1 - z1 * d0
            J[3, i], J[4, i], J[5, i] = z0, z1, z2
        else:
            J[0, i], J[1, i], J[2, i] = z0, z1, z2
            J[3, i] = J[4, i] = J[5, i] = 0.0


@jit
def jacobian_dot(P, q, qd, W, Jd):
    """Jd (6 x n) <- dJ/dt of :func:`jacobian` along qd (so that the tip's classical
    acceleration is J qdd + Jd qd)."""
    n = int(P[0])
    joint_transforms(P, q, W)
    world_poses(P, W)
    # world angular velocity and origin velocity of every body
    w0 = w1 = w2 = v0 = v1 = v2 = 0.0
    o0 = o1 = o2 = 0.0
    for i in range(n):
        z0, z1, z2 = W[i, 58], W[i, 59], W[i, 60]
        d0, d1, d2 = W[i, 21] - o0, W[i, 22] - o1, W[i, 23] - o2
        v0 += w1 * d2 - w2 * d1
        v1 += w2 * d0 - w0 * d2
        v2 += w0 * d1 - w1 * d0
        if P[16 + 27 * i] == 0.0:
            w0 += z0 * qd[i]
            w1 += z1 * qd[i]
            w2 += z2 * qd[i]
        else:
            v0 += z0 * qd[i]
            v1 += z1 * qd[i]
            v2 += z2 * qd[i]
        W[i, 52], W[i, 53], W[i, 54] = w0, w1, w2
        W[i, 55], W[i, 56], W[i, 57] = v0, v1, v2
        o0, o1, o2 = W[i, 21], W[i, 22], W[i, 23]
    k = n - 1
    t0 = W[k, 21] + W[k, 12] * P[13] + W[k, 13] * P[14] + W[k, 14] * P[15]
    t1 = W[k, 22] + W[k, 15] * P[13] + W[k, 16] * P[14] + W[k, 17] * P[15]
    t2 = W[k, 23] + W[k, 18] * P[13] + W[k, 19] * P[14] + W[k, 20] * P[15]
    d0, d1, d2 = t0 - W[k, 21], t1 - W[k, 22], t2 - W[k, 23]
    vt0 = W[k, 55] + (w1 * d2 - w2 * d1)
    vt1 = W[k, 56] + (w2 * d0 - w0 * d2)
    vt2 = W[k, 57] + (w0 * d1 - w1 * d0)
    for i in range(n):
        z0, z1, z2 = W[i, 58], W[i, 59], W[i, 60]
        wa0, wa1, wa2 = W[i, 52], W[i, 53], W[i, 54]
        dz0, dz1, dz2 = wa1 * z2 - wa2 * z1, wa2 * z0 - wa0 * z2, wa0 * z1 - wa1 * z0
        if P[16 + 27 * i] == 0.0:
            d0, d1, d2 = t0 - W[i, 21], t1 - W[i, 22], t2 - W[i, 23]
            e0, e1, e2 = vt0 - W[i, 55], vt1 - W[i, 56], vt2 - W[i, 57]
            Jd[0, i] = (dz1 * d2 - dz2 * d1) + (z1 * e2 - z2 * e1)
            Jd[1, i] = (dz2 * d0 - dz0 * d2) + (z2 * e0 - z0 * e2)
            Jd[2, i] = (dz0 * d1 - dz1 * d0) + (z0 * e1 - z1 * e0)
            Jd[3, i], Jd[4, i], Jd[5, i] = dz0, dz1, dz2
        else:
            Jd[0, i], Jd[1, i], Jd[2, i] = dz0, dz1, dz2
            Jd[3, i] = Jd[4, i] = Jd[5, i] = 0.0


class ChainModel:
    """One packed arm ``P`` (from :class:`firmware_py.model.urdf.Arm`, or with a payload added)
    plus allocating convenience methods for offline code and tests; the n-joint controllers and
    the plant call the kernels directly. ``arm``: the :class:`Arm` it came from (names, limits),
    or None."""

    def __init__(self, P, arm=None, name: str | None = None):
        import numpy as np
        P = np.array(P, float)
        P.flags.writeable = False
        self.P = P
        self.n = int(P[0])
        self.arm = arm
        self.name = name or (arm.name if arm is not None else f"{self.n}-joint arm")
        self._W = np.zeros((self.n, WCOLS))

    def _z(self, *shape):
        import numpy as np
        return np.zeros(shape if shape else (self.n,))

    def inertia(self, q):
        M = self._z(self.n, self.n)
        mass_matrix(self.P, _f(q), self._W, M)
        return M

    def inverse_dynamics(self, q, qd, qdd):
        out = self._z()
        rnea(self.P, _f(q), _f(qd), _f(qdd), self._W, out)
        return out

    def gravity(self, q):
        z = self._z()
        return self.inverse_dynamics(q, z, z)

    def forward_dynamics(self, q, qd, tau):
        out, M, h = self._z(), self._z(self.n, self.n), self._z()
        forward_dynamics(self.P, _f(q), _f(qd), _f(tau), self._W, M, h, out)
        return out

    def pose(self, q):
        """(R, p) of the tip frame."""
        R, p = self._z(3, 3), self._z(3)
        forward_kinematics(self.P, _f(q), self._W, R, p)
        return R, p

    def fk(self, q):
        return self.pose(q)[1]

    def jacobian(self, q):
        J = self._z(6, self.n)
        jacobian(self.P, _f(q), self._W, J)
        return J

    def jacobian_dot(self, q, qd):
        J = self._z(6, self.n)
        jacobian_dot(self.P, _f(q), _f(qd), self._W, J)
        return J


def _f(a):
    import numpy as np
    return np.ascontiguousarray(a, dtype=np.float64)
