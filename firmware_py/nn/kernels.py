"""Compiled kernels of the two-layer network (thesis 4.19-4.29) and of its diagonal recurrent
variant (2.27-2.42). Plain scalar loops; every input is an argument (numba freezes globals).

Memory: one float32 buffer ``m`` per network holds everything a step touches, at the offsets of
:func:`layout` (the Network builds its named numpy views from the same function):

    theta  = [W1, b1, W2, b2, Wd]   parameters, n_w values
    dtheta = same order at +n_w     momentum dw(t-1) of (4.23)
    memory = [h, P, R, Q]           recurrent net only: y(t-1) and dy/dw^D, dy/db^1, dy/dw^1
    work   = [x, y, phi, vw, delta] last input, hidden outputs, outputs, v in float32, scratch

Index convention is the thesis's, row-major: W1[i*n_H + j] = w_ij^1 (input i -> hidden j),
W2[j*n + k] = w_jk^2 (hidden j -> output k), Wd[j] = w_j^D, Q[i*n_H + j] = dy_j/dw_ij.
``n_r`` is n_H for the recurrent net and 0 for the feed-forward one (its Wd and memory are empty).

Why one buffer and offsets rather than one array argument per matrix: a numba call costs ~1 us
plus ~0.2 us per array argument, and slicing views out of a buffer inside compiled code costs an
atomic reference-count pair per view (~0.45 us for the 19 views); integer offsets cost nothing.
A 9-6-3 forward pass is ~0.15 us of arithmetic.

Precision: float32 sums and products (n_I = 9, n_H = 6: sums of at most 10 terms; nothing that
matters next to eta ~ 0.01 updates). The sigmoid is evaluated in float64 with ``math.exp`` and
rounded once to float32: exact to the last float32 bit, and CPython and numba call the same libm
``exp``, so the compiled kernels reproduce their ``.py_func`` bit for bit (float32 ``np.exp``
differs by an ulp between numpy's SIMD code and LLVM's).

Reference: each kernel's ``.py_func`` is the same code run by CPython on the same buffer (its
integer offsets come from the compiled ``layout``; the fused kernels call compiled pieces, so the
Network composes the reference ``forward``/``update`` itself).

Update order inside one ``update`` call: the back-propagated error uses W2 *before* it changes
(4.24/4.26 are written with w_jk^2(t)); then W2, b2, then W1, b1 (and w^D) change.
Momentum: dw(t) = eta * dPhi^T/dw * v + alpha * dw(t-1); w += dw(t).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit

# Indices into ``m`` go through an unsigned cast: numba then skips the negative-index wraparound
# (three instructions per access, doubling the inner loops of forward/update); the offsets are
# never negative. Plain Python (the .py_func reference) indexes with numpy.uint64 just as well.
_u = np.uint64


@jit
def layout(n_in, n_h, n_out, n_r):
    """Offsets into ``m``: (W1, b1, W2, b2, Wd, n_w, h, P, R, Q, x, y, phi, vw, delta, size).
    The momentum of the parameter at offset o is at o + n_w."""
    o_W1 = 0
    o_b1 = o_W1 + n_in * n_h
    o_W2 = o_b1 + n_h
    o_b2 = o_W2 + n_h * n_out
    o_Wd = o_b2 + n_out
    n_w = o_Wd + n_r  # (n_I+1) n_H + (n_H+1) n (+ n_H): w_T of 4.5.2
    o_h = 2 * n_w
    o_P = o_h + n_r
    o_R = o_P + n_r
    o_Q = o_R + n_r
    o_x = o_Q + n_in * n_r
    o_y = o_x + n_in
    o_phi = o_y + n_h
    o_v = o_phi + n_out
    o_dl = o_v + n_out
    size = o_dl + n_h
    return (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl, size)


@jit
def forward(x, out, m, n_in, n_h, n_out, n_r):
    """Forward pass (4.28, 4.29; recurrent: 2.28, 2.29): s_j = sum_i x_i w_ij^1 + b_j^1
    [+ w_j^D y_j(t-1)], y_j = f(s_j) (4.19), phi_k = sum_j y_j w_jk^2 + b_k^2.

    Keeps x (float32) and y in ``m`` for the update; writes phi to ``m`` and to ``out``. The
    recurrent net also advances the dynamic back-propagation sensitivities (2.35-2.36 and 2.41,
    corrected: a hidden unit's output depends only on its own weights, so they are per unit)
        P_j  = dy_j/dw_j^D = f'(s_j) [y_j(t-1) + w_j^D P_j(t-1)]
        Q_ij = dy_j/dw_ij  = f'(s_j) [x_i(t)   + w_j^D Q_ij(t-1)]
        R_j  = dy_j/db_j   = f'(s_j) [1        + w_j^D R_j(t-1)]
    and stores y(t) as the memory h for the next sample.
    """
    (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl,
     size) = layout(n_in, n_h, n_out, n_r)
    if m.shape[0] != size:
        raise ValueError("network forward: buffer size does not match (n_in, n_h, n_out, n_r)")
    if x.shape[0] != n_in:
        raise ValueError("network forward: len(x) != n_in")
    if out.shape[0] != n_out:
        raise ValueError("network forward: len(out) != n_out")
    one = np.float32(1.0)
    for i in range(n_in):
        m[_u(o_x + i)] = x[i]
    # all pre-activations first, then all sigmoids: with the exp call interleaved between the
    # sums, numba's code ran ~10x slower on an AVX-512 host (same arithmetic). The n_h sums run
    # side by side (input i outer, unit j inner): each s_j still adds b_j [+ w_j^D h_j], then
    # x_0 w_0j, x_1 w_1j, ... in that order (the same float32 roundings), but the n_h chains of
    # dependent additions overlap instead of running one after the other.
    for j in range(n_h):
        s = m[_u(o_b1 + j)]
        if n_r > 0:
            s += m[_u(o_Wd + j)] * m[_u(o_h + j)]
        m[_u(o_y + j)] = s
    for i in range(n_in):
        xi = m[_u(o_x + i)]
        row = o_W1 + i * n_h
        for j in range(n_h):
            m[_u(o_y + j)] += xi * m[_u(row + j)]
    for j in range(n_h):
        # 4.19 in float64 (np.float64, not float(): numba's float() keeps float32, and math.exp
        # would then run in float32); split by sign so exp never overflows (CPython raises)
        sd = np.float64(m[_u(o_y + j)])
        if sd >= 0.0:
            m[_u(o_y + j)] = np.float32(1.0 / (1.0 + math.exp(-sd)))
        else:
            e = math.exp(sd)
            m[_u(o_y + j)] = np.float32(e / (1.0 + e))
    if n_r > 0:
        for j in range(n_h):
            yj = m[_u(o_y + j)]
            wd = m[_u(o_Wd + j)]
            fp = yj * (one - yj)
            m[_u(o_P + j)] = fp * (m[_u(o_h + j)] + wd * m[_u(o_P + j)])  # h is still y(t-1) here
            m[_u(o_R + j)] = fp * (one + wd * m[_u(o_R + j)])
            for i in range(n_in):
                q = o_Q + i * n_h + j
                m[_u(q)] = fp * (m[_u(o_x + i)] + wd * m[_u(q)])
            m[_u(o_h + j)] = yj
    for k in range(n_out):                      # phi_k = b_k + y_0 w_0k + y_1 w_1k + ...
        m[_u(o_phi + k)] = m[_u(o_b2 + k)]
    for j in range(n_h):
        yj = m[_u(o_y + j)]
        row = o_W2 + j * n_out
        for k in range(n_out):
            m[_u(o_phi + k)] += yj * m[_u(row + k)]
    for k in range(n_out):
        out[k] = m[_u(o_phi + k)]


@jit
def update(v, eta, alpha, m, n_in, n_h, n_out, n_r):
    """On-line back-propagation with momentum at the x, y (and P, Q, R) of the last forward pass.

    Feed-forward (4.24-4.27), with delta_j = y_j (1 - y_j) sum_k v_k w_jk^2:
        dw_jk^2 = eta v_k y_j + alpha dw_jk^2      db_k^2 = eta v_k + alpha db_k^2
        dw_ij^1 = eta delta_j x_i + alpha dw_ij^1  db_j^1 = eta delta_j + alpha db_j^1
    Recurrent (2.37, 2.42 with linear outputs, bias, momentum), g_j = sum_k v_k w_jk^2:
        dw_j^D = eta g_j P_j + ..., dw_ij^1 = eta g_j Q_ij + ..., db_j^1 = eta g_j R_j + ...
    Leaves delta_j (feed-forward) or g_j (recurrent) in the scratch ``delta``.
    """
    (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl,
     size) = layout(n_in, n_h, n_out, n_r)
    if m.shape[0] != size:
        raise ValueError("network update: buffer size does not match (n_in, n_h, n_out, n_r)")
    if v.shape[0] != n_out:
        raise ValueError("network update: len(v) != n_out")
    one = np.float32(1.0)
    e = np.float32(eta)
    a = np.float32(alpha)
    for k in range(n_out):
        m[_u(o_v + k)] = v[k]
    # error at the hidden units with the W2 the forward pass used (4.24, 4.26)
    for j in range(n_h):
        g = np.float32(0.0)
        for k in range(n_out):
            g += m[_u(o_v + k)] * m[_u(o_W2 + j * n_out + k)]
        if n_r > 0:
            m[_u(o_dl + j)] = g
        else:
            yj = m[_u(o_y + j)]
            m[_u(o_dl + j)] = yj * (one - yj) * g
    for j in range(n_h):  # 4.25
        for k in range(n_out):
            p = o_W2 + j * n_out + k
            d = e * m[_u(o_v + k)] * m[_u(o_y + j)] + a * m[_u(n_w + p)]
            m[_u(n_w + p)] = d
            m[_u(p)] += d
    for k in range(n_out):  # 4.27
        p = o_b2 + k
        d = e * m[_u(o_v + k)] + a * m[_u(n_w + p)]
        m[_u(n_w + p)] = d
        m[_u(p)] += d
    if n_r == 0:
        for j in range(n_h):  # 4.24 (e delta_j once per unit: the same product as inline)
            ed = e * m[_u(o_dl + j)]
            for i in range(n_in):
                p = o_W1 + i * n_h + j
                d = ed * m[_u(o_x + i)] + a * m[_u(n_w + p)]
                m[_u(n_w + p)] = d
                m[_u(p)] += d
        for j in range(n_h):  # 4.26
            p = o_b1 + j
            d = e * m[_u(o_dl + j)] + a * m[_u(n_w + p)]
            m[_u(n_w + p)] = d
            m[_u(p)] += d
    else:
        for j in range(n_h):  # 2.37
            p = o_Wd + j
            d = e * m[_u(o_dl + j)] * m[_u(o_P + j)] + a * m[_u(n_w + p)]
            m[_u(n_w + p)] = d
            m[_u(p)] += d
        for i in range(n_in):  # 2.42
            for j in range(n_h):
                p = o_W1 + i * n_h + j
                d = e * m[_u(o_dl + j)] * m[_u(o_Q + i * n_h + j)] + a * m[_u(n_w + p)]
                m[_u(n_w + p)] = d
                m[_u(p)] += d
        for j in range(n_h):  # bias: 2.42 with x_i = 1
            p = o_b1 + j
            d = e * m[_u(o_dl + j)] * m[_u(o_R + j)] + a * m[_u(n_w + p)]
            m[_u(n_w + p)] = d
            m[_u(p)] += d


@jit
def forward_update(x, v, eta, alpha, out, m, n_in, n_h, n_out, n_r):
    """``forward`` then ``update`` in one compiled call: out = Phi(x) before the update, and the
    update differentiates this step's activations."""
    forward(x, out, m, n_in, n_h, n_out, n_r)
    update(v, eta, alpha, m, n_in, n_h, n_out, n_r)


@jit
def update_forward(v, eta, alpha, x, out, m, n_in, n_h, n_out, n_r):
    """``update`` (previous step's activations) then ``forward`` with the new weights, in one
    compiled call: the causal order when v(t) measures the effect of Phi(t-1)."""
    update(v, eta, alpha, m, n_in, n_h, n_out, n_r)
    forward(x, out, m, n_in, n_h, n_out, n_r)


@jit
def input_vjp(v, out, m, n_in, n_h, n_out, n_r):
    """out_i = (dPhi^T/dx v)_i = sum_j w_ij^1 y_j (1 - y_j) sum_k w_jk^2 v_k at the last forward
    pass (recurrent net: the instantaneous dPhi(t)/dx(t); x(t) enters only through s(t)).
    Uses the ``delta`` scratch."""
    (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl,
     size) = layout(n_in, n_h, n_out, n_r)
    if m.shape[0] != size:
        raise ValueError("network input_vjp: buffer size does not match")
    if v.shape[0] != n_out:
        raise ValueError("network input_vjp: len(v) != n_out")
    if out.shape[0] != n_in:
        raise ValueError("network input_vjp: len(out) != n_in")
    one = np.float32(1.0)
    for j in range(n_h):
        acc = np.float32(0.0)
        for k in range(n_out):
            acc += m[o_W2 + j * n_out + k] * np.float32(v[k])
        yj = m[o_y + j]
        m[o_dl + j] = yj * (one - yj) * acc
    for i in range(n_in):
        acc = np.float32(0.0)
        for j in range(n_h):
            acc += m[o_W1 + i * n_h + j] * m[o_dl + j]
        out[i] = acc


@jit
def input_jacobian(out, m, n_in, n_h, n_out, n_r):
    """out[k, i] = dphi_k/dx_i = sum_j w_jk^2 y_j (1 - y_j) w_ij^1 at the last forward pass."""
    (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl,
     size) = layout(n_in, n_h, n_out, n_r)
    if m.shape[0] != size:
        raise ValueError("network input_jacobian: buffer size does not match")
    if out.shape[0] != n_out or out.shape[1] != n_in:
        raise ValueError("network input_jacobian: out.shape != (n_out, n_in)")
    one = np.float32(1.0)
    for k in range(n_out):
        for i in range(n_in):
            acc = np.float32(0.0)
            for j in range(n_h):
                yj = m[o_y + j]
                acc += m[o_W2 + j * n_out + k] * (yj * (one - yj)) * m[o_W1 + i * n_h + j]
            out[k, i] = acc


@jit
def sum_squares64(a):
    """sum a_i^2 accumulated in float64 (the weight norm is for monitoring: no rounding drift)."""
    acc = 0.0
    for i in range(a.shape[0]):
        ai = np.float64(a[i])
        acc += ai * ai
    return acc


@jit
def all_finite(a):
    """True if no element of the 1-D array is NaN or +-inf."""
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


@jit
def widen_range(phi, pmin, pmax, n_out):
    """The output range seen so far (the diagnostics' phi_min / phi_max): widen ``pmin`` /
    ``pmax`` (float64) by this step's ``phi``; a NaN output is stored, so it is never hidden."""
    for k in range(n_out):
        p = np.float64(phi[k])
        if p < pmin[k] or p != p:
            pmin[k] = p
        if p > pmax[k] or p != p:
            pmax[k] = p
