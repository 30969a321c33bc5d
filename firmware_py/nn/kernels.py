"""Compiled kernels of the two-layer network (thesis 4.19-4.29) and its diagonal recurrent variant
(2.27-2.42). Plain scalar loops; every array comes in as an argument (numba freezes globals).

Layout follows the thesis indices: ``W1[i, j]`` = w_ij^1 (input i -> hidden j), ``b1[j]`` = b_j^1,
``W2[j, k]`` = w_jk^2 (hidden j -> output k), ``b2[k]`` = b_k^2, ``Wd[j]`` = w_j^D (self-recurrence
of hidden j). Weights, momentum, memories and workspace are float32; ``x``, ``v`` and ``out`` may
be any float dtype and are converted once per call.

Precision: all sums and products are float32 (n_I = 9, n_H = 6: at most 10-term sums, so float32
loses nothing that matters next to eta ~ 0.01 updates). The one exception is the sigmoid itself,
evaluated in float64 with ``math.exp`` and rounded once to float32: it is then exact to the last
float32 bit, and CPython and numba call the same libm ``exp``, so the compiled kernels reproduce
their ``.py_func`` reference bit for bit (float32 ``np.exp`` differs by an ulp between numpy's
SIMD code and LLVM's).

Update order inside one ``*_update`` call: the back-propagated error uses W2 *before* it is
changed (4.24/4.26 are written with w_jk^2(t)), then W2/b2 and W1/b1 (and w^D) are changed.
Momentum buffers hold dw(t) of (4.23): dw(t) = eta * dPhi^T/dw * v + alpha * dw(t-1); w += dw(t).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit


@jit
def ff_forward(x, W1, b1, W2, b2, xw, y, phi, out):
    """Forward pass (4.28, 4.29): y_j = f(sum_i x_i w_ij^1 + b_j^1), phi_k = sum_j y_j w_jk^2 + b_k^2.

    Copies ``x`` into the float32 workspace ``xw`` (the update needs x_i and the caller may reuse
    its buffer), writes hidden activations to ``y`` and outputs to ``phi`` (float32) and ``out``.
    """
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if x.shape[0] != n_in:
        raise ValueError("network forward: len(x) != n_in")
    if out.shape[0] != n_out:
        raise ValueError("network forward: len(out) != n_out")
    for i in range(n_in):
        xw[i] = x[i]
    for j in range(n_h):
        s = b1[j]
        for i in range(n_in):
            s += xw[i] * W1[i, j]
        # 4.19 in float64 (np.float64, not float(): numba's float() keeps float32 and math.exp
        # would then run in float32); split by sign so exp never overflows (CPython raises)
        sd = np.float64(s)
        if sd >= 0.0:
            y[j] = np.float32(1.0 / (1.0 + math.exp(-sd)))
        else:
            e = math.exp(sd)
            y[j] = np.float32(e / (1.0 + e))
    for k in range(n_out):
        a = b2[k]
        for j in range(n_h):
            a += y[j] * W2[j, k]
        phi[k] = a
        out[k] = a


@jit
def ff_update(v, eta, alpha, W1, b1, W2, b2, dW1, db1, dW2, db2, xw, y, vw, delta):
    """On-line back-propagation with momentum (4.23-4.27), using x and y of the last forward pass.

    ``vw`` (n_out) and ``delta`` (n_H) are float32 scratch; on return ``delta[j]`` holds
    y_j (1 - y_j) sum_k v_k w_jk^2 (with the pre-update W2).
    """
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if v.shape[0] != n_out:
        raise ValueError("network update: len(v) != n_out")
    one = np.float32(1.0)
    e = np.float32(eta)
    a = np.float32(alpha)
    for k in range(n_out):
        vw[k] = v[k]
    # hidden error with the weights the forward pass used (4.24, 4.26)
    for j in range(n_h):
        g = np.float32(0.0)
        for k in range(n_out):
            g += vw[k] * W2[j, k]
        delta[j] = y[j] * (one - y[j]) * g
    for j in range(n_h):  # 4.25
        for k in range(n_out):
            d = e * vw[k] * y[j] + a * dW2[j, k]
            dW2[j, k] = d
            W2[j, k] += d
    for k in range(n_out):  # 4.27
        d = e * vw[k] + a * db2[k]
        db2[k] = d
        b2[k] += d
    for i in range(n_in):  # 4.24
        for j in range(n_h):
            d = e * delta[j] * xw[i] + a * dW1[i, j]
            dW1[i, j] = d
            W1[i, j] += d
    for j in range(n_h):  # 4.26
        d = e * delta[j] + a * db1[j]
        db1[j] = d
        b1[j] += d


@jit
def ff_forward_update(x, v, eta, alpha, W1, b1, W2, b2, dW1, db1, dW2, db2,
                      xw, y, phi, vw, delta, out):
    """One compiled call = ``ff_forward`` then ``ff_update``: out = Phi(x) with the weights
    before the update; the update uses this step's activations and ``v``."""
    ff_forward(x, W1, b1, W2, b2, xw, y, phi, out)
    ff_update(v, eta, alpha, W1, b1, W2, b2, dW1, db1, dW2, db2, xw, y, vw, delta)


@jit
def ff_update_forward(v, eta, alpha, x, W1, b1, W2, b2, dW1, db1, dW2, db2,
                      xw, y, phi, vw, delta, out):
    """One compiled call = ``ff_update`` (activations of the previous step) then ``ff_forward``
    with the new weights: the causal order when v(t) measures the effect of Phi(t-1)."""
    ff_update(v, eta, alpha, W1, b1, W2, b2, dW1, db1, dW2, db2, xw, y, vw, delta)
    ff_forward(x, W1, b1, W2, b2, xw, y, phi, out)


@jit
def drnn_forward(x, W1, b1, Wd, W2, b2, h, P, Q, R, xw, y, phi, out):
    """Diagonal recurrent forward pass (2.28, 2.29 with the bias of 4.28, linear outputs 4.29):
    s_j(t) = w_j^D y_j(t-1) + sum_i w_ij x_i(t) + b_j, y_j = f(s_j).

    Also advances the dynamic back-propagation sensitivities (2.35-2.36, 2.41 corrected: a hidden
    unit's output depends only on its own weights, so the recursions are per unit):
    P_j = dy_j/dw_j^D = f'(s_j) [y_j(t-1) + w_j^D P_j(t-1)],
    Q_ij = dy_j/dw_ij = f'(s_j) [x_i(t) + w_j^D Q_ij(t-1)],
    R_j = dy_j/db_j  = f'(s_j) [1 + w_j^D R_j(t-1)],
    then stores y(t) in the memory ``h`` for the next step.
    """
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if x.shape[0] != n_in:
        raise ValueError("network forward: len(x) != n_in")
    if out.shape[0] != n_out:
        raise ValueError("network forward: len(out) != n_out")
    one = np.float32(1.0)
    for i in range(n_in):
        xw[i] = x[i]
    for j in range(n_h):
        wd = Wd[j]
        hj = h[j]
        s = b1[j] + wd * hj
        for i in range(n_in):
            s += xw[i] * W1[i, j]
        sd = np.float64(s)
        if sd >= 0.0:
            yj = np.float32(1.0 / (1.0 + math.exp(-sd)))
        else:
            ex = math.exp(sd)
            yj = np.float32(ex / (1.0 + ex))
        fp = yj * (one - yj)
        P[j] = fp * (hj + wd * P[j])
        R[j] = fp * (one + wd * R[j])
        for i in range(n_in):
            Q[i, j] = fp * (xw[i] + wd * Q[i, j])
        h[j] = yj
        y[j] = yj
    for k in range(n_out):
        a = b2[k]
        for j in range(n_h):
            a += y[j] * W2[j, k]
        phi[k] = a
        out[k] = a


@jit
def drnn_update(v, eta, alpha, W1, b1, Wd, W2, b2, dW1, db1, dWd, dW2, db2,
                y, P, Q, R, vw, delta):
    """Dynamic back-propagation with momentum (2.37, 2.42 with the linear outputs of 4.29 and the
    momentum of 4.23): dw = eta * (sum_k v_k w_jk^2) * dy_j/dw + alpha * dw(t-1), using the
    sensitivities P, Q, R left by the last ``drnn_forward``. On return ``delta[j]`` holds
    sum_k v_k w_jk^2 (pre-update W2)."""
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if v.shape[0] != n_out:
        raise ValueError("network update: len(v) != n_out")
    e = np.float32(eta)
    a = np.float32(alpha)
    for k in range(n_out):
        vw[k] = v[k]
    for j in range(n_h):
        g = np.float32(0.0)
        for k in range(n_out):
            g += vw[k] * W2[j, k]
        delta[j] = g
    for j in range(n_h):  # same as 4.25 (2.30)
        for k in range(n_out):
            d = e * vw[k] * y[j] + a * dW2[j, k]
            dW2[j, k] = d
            W2[j, k] += d
    for k in range(n_out):  # 4.27
        d = e * vw[k] + a * db2[k]
        db2[k] = d
        b2[k] += d
    for j in range(n_h):  # 2.37
        d = e * delta[j] * P[j] + a * dWd[j]
        dWd[j] = d
        Wd[j] += d
    for i in range(n_in):  # 2.42
        for j in range(n_h):
            d = e * delta[j] * Q[i, j] + a * dW1[i, j]
            dW1[i, j] = d
            W1[i, j] += d
    for j in range(n_h):  # bias: 2.42 with x_i = 1
        d = e * delta[j] * R[j] + a * db1[j]
        db1[j] = d
        b1[j] += d


@jit
def drnn_forward_update(x, v, eta, alpha, W1, b1, Wd, W2, b2, dW1, db1, dWd, dW2, db2,
                        h, P, Q, R, xw, y, phi, vw, delta, out):
    """``drnn_forward`` then ``drnn_update`` in one compiled call."""
    drnn_forward(x, W1, b1, Wd, W2, b2, h, P, Q, R, xw, y, phi, out)
    drnn_update(v, eta, alpha, W1, b1, Wd, W2, b2, dW1, db1, dWd, dW2, db2, y, P, Q, R, vw, delta)


@jit
def drnn_update_forward(v, eta, alpha, x, W1, b1, Wd, W2, b2, dW1, db1, dWd, dW2, db2,
                        h, P, Q, R, xw, y, phi, vw, delta, out):
    """``drnn_update`` (previous step's sensitivities) then ``drnn_forward`` in one call."""
    drnn_update(v, eta, alpha, W1, b1, Wd, W2, b2, dW1, db1, dWd, dW2, db2, y, P, Q, R, vw, delta)
    drnn_forward(x, W1, b1, Wd, W2, b2, h, P, Q, R, xw, y, phi, out)


@jit
def input_vjp(v, W1, W2, y, g, out):
    """out_i = (dPhi^T/dx v)_i = sum_j w_ij^1 y_j (1 - y_j) sum_k w_jk^2 v_k at the last forward
    pass (for the recurrent net: the instantaneous dPhi(t)/dx(t)). ``g`` (n_H) is scratch."""
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if v.shape[0] != n_out:
        raise ValueError("network input_vjp: len(v) != n_out")
    if out.shape[0] != n_in:
        raise ValueError("network input_vjp: len(out) != n_in")
    one = np.float32(1.0)
    for j in range(n_h):
        acc = np.float32(0.0)
        for k in range(n_out):
            acc += W2[j, k] * np.float32(v[k])
        g[j] = y[j] * (one - y[j]) * acc
    for i in range(n_in):
        acc = np.float32(0.0)
        for j in range(n_h):
            acc += W1[i, j] * g[j]
        out[i] = acc


@jit
def input_jacobian(W1, W2, y, out):
    """out[k, i] = dphi_k/dx_i = sum_j w_jk^2 y_j (1 - y_j) w_ij^1 at the last forward pass."""
    n_in = W1.shape[0]
    n_h = W1.shape[1]
    n_out = W2.shape[1]
    if out.shape[0] != n_out or out.shape[1] != n_in:
        raise ValueError("network input_jacobian: out.shape != (n_out, n_in)")
    one = np.float32(1.0)
    for k in range(n_out):
        for i in range(n_in):
            acc = np.float32(0.0)
            for j in range(n_h):
                acc += W2[j, k] * (y[j] * (one - y[j])) * W1[i, j]
            out[k, i] = acc


@jit
def sum_squares64(a):
    """sum a_i^2 accumulated in float64 (for the weight norm; monitoring wants no rounding drift)."""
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
