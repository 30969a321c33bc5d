"""Compiled per-cycle kernels of the model-based and PD controllers (allocation-free)."""
from __future__ import annotations


from firmware_py._jit import jit
from firmware_py.model import dynamics as _dyn
from firmware_py.model.dynamics import computed_torque_lumped, inertia_lumped, regressor_lumped
from firmware_py.rt.ptr import gil_jit


@jit
def pd_torque(kp, kd, q, qd, qr, qdr, tau):
    """tau = K_P E + K_D E' (5.1)."""
    for i in range(3):
        tau[i] = kp[i] * (qr[i] - q[i]) + kd[i] * (qdr[i] - qd[i])


@jit
def servo_input(kp, kd, q, qd, qr, qdr, qddr, u):
    """U = qdd_d + K_D (qd_d - qd) + K_P (q_d - q) (4.4)."""
    for i in range(3):
        u[i] = qddr[i] + kd[i] * (qdr[i] - qd[i]) + kp[i] * (qr[i] - q[i])


@jit
def hold_midpoint(q, qd, u, half_t, qm, vm):
    """State predicted at the middle of the coming hold interval under acceleration u.

    The drive holds tau for a whole period while the arm moves; evaluating D^ and h^ there
    instead of at the sample removes the first-order-in-T error of a zero-order-hold
    computed-torque law (gravity alone changes by ~30 N m/s on the circle). half_t = 0 gives the
    literal law evaluated at the sample.
    """
    for i in range(3):
        qm[i] = q[i] + half_t * qd[i] + 0.5 * half_t * half_t * u[i]
        vm[i] = qd[i] + half_t * u[i]


@jit
def ct_torque(th, kp, kd, q, qd, qr, qdr, qddr, half_t, qm, vm, u, tau):
    """Computed torque tau = D^(q) U + h^(q, qd) (4.3-4.4), model at the hold midpoint."""
    servo_input(kp, kd, q, qd, qr, qdr, qddr, u)
    hold_midpoint(q, qd, u, half_t, qm, vm)
    computed_torque_lumped(th, qm, vm, u, tau)


@jit
def tdc_torque(th, kp, kd, q, qd, qr, qdr, qddr, lam, half_t, hist, have_hist, qm, vm, u, w,
               tau):
    """Time-delay robust control (8.8): tau = D^ U + h^ + tau(t - lam) - tau_M(t - lam).

    ``hist`` rows: tau(t - lam), q(t - lam), qd(t - lam). tau_M(t - lam) = D^ qdd + h^ at the
    delayed state, with qdd the mean acceleration over the last interval, (qd(t) - qd(t-lam))/lam:
    exactly the acceleration the held torque tau(t - lam) produced; with half_t > 0 the model
    is evaluated at the interval's midpoint, as the computed-torque part is (hold_midpoint).
    """
    ct_torque(th, kp, kd, q, qd, qr, qdr, qddr, half_t, qm, vm, u, tau)
    if have_hist:
        for i in range(3):
            u[i] = (qd[i] - hist[2, i]) / lam
            if half_t > 0.0:
                qm[i] = 0.5 * (q[i] + hist[1, i])
                vm[i] = 0.5 * (qd[i] + hist[2, i])
            else:
                qm[i] = hist[1, i]
                vm[i] = hist[2, i]
        computed_torque_lumped(th, qm, vm, u, w)   # w = tau_M(t - lam)
        for i in range(3):
            tau[i] += hist[0, i] - w[i]


@jit
def craig_regressor(p, q, qd, qdd, Y, W):
    """W (3 x 9) with tau = W @ [M2, M3, m_p, Kc1, Kv1, Kc2, Kv2, Kc3, Kv3] (Appendix A, derived).

    The thesis's (A.6) column for M1 is identically zero (link 1 adds no inertia about its own
    axis), so it is replaced by the tip payload m_p, which puts the true plant in the model class.
    """
    L2, L3, g = p[1], p[2], p[8]
    regressor_lumped(q, qd, qdd, Y)   # columns A, B, C, G2, G3, I1
    for r in range(3):
        ya, yb, yc, y2, y3 = Y[r, 0], Y[r, 1], Y[r, 2], Y[r, 3], Y[r, 4]
        W[r, 0] = ya * L2 * L2 / 3.0 + y2 * g * L2 / 2.0
        W[r, 1] = ya * L2 * L2 + yb * L2 * L3 / 2.0 + yc * L3 * L3 / 3.0 + y2 * g * L2 + y3 * g * L3 / 2.0
        W[r, 2] = ya * L2 * L2 + yb * L2 * L3 + yc * L3 * L3 + y2 * g * L2 + y3 * g * L3
        for c in range(3, 9):
            W[r, c] = 0.0
        w = qd[r]
        W[r, 3 + 2 * r] = 1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)
        W[r, 4 + 2 * r] = w


@jit
def lumped_from_masses(p, theta_hat, th):
    """Lumped [A, B, C, G2, G3, I1] from estimated [M2, M3, m_p, ...] and the known lengths."""
    L2, L3, g = p[1], p[2], p[8]
    M2, M3, mp = theta_hat[0], theta_hat[1], theta_hat[2]
    th[0] = L2 * L2 * (M2 / 3.0 + M3 + mp)
    th[1] = L2 * L3 * (M3 / 2.0 + mp)
    th[2] = L3 * L3 * (M3 / 3.0 + mp)
    th[3] = g * L2 * (M2 / 2.0 + M3 + mp)
    th[4] = g * L3 * (M3 / 2.0 + mp)
    th[5] = p[7]


@jit
def craig_step(p, kp, kd, q, qd, qr, qdr, qddr, qdd_meas, cfg, theta_hat, theta_min, ws, Y, W, D,
               tau):
    """One cycle of Craig's adaptive computed torque (Appendix A).

    Control: tau = D(theta^) U + h(theta^) + f(theta^). Adaptation (A.5), Euler at dt:
    theta^ += dt gamma W(q, qd, qdd)^T D(theta^)^-1 S, S = E' + beta E, then projected onto
    theta^ >= theta_min (keeps D(theta^) positive definite and the friction non-negative).
    cfg = [have_meas, gamma, beta, dt, half_t]; ws rows: lumped theta (6), qm, vm, u, s (3 each):
    few arguments, because a compiled call with many arguments allocates an argument tuple.
    """
    have_meas, gamma, beta, dt, half_t = cfg[0] > 0.5, cfg[1], cfg[2], cfg[3], cfg[4]
    th, qm, vm, u, s = ws[0], ws[1, 0:3], ws[2, 0:3], ws[3, 0:3], ws[4, 0:3]
    if have_meas:
        lumped_from_masses(p, theta_hat, th)
        inertia_lumped(th, q, D)
        for i in range(3):
            u[i] = (qdr[i] - qd[i]) + beta * (qr[i] - q[i])        # S
        # s = D^-1 S (block structure: D12 = D13 = 0)
        s[0] = u[0] / D[0, 0]
        det = D[1, 1] * D[2, 2] - D[1, 2] * D[1, 2]
        s[1] = (D[2, 2] * u[1] - D[1, 2] * u[2]) / det
        s[2] = (D[1, 1] * u[2] - D[1, 2] * u[1]) / det
        craig_regressor(p, q, qd, qdd_meas, Y, W)
        for c in range(9):
            acc = 0.0
            for r in range(3):
                acc += W[r, c] * s[r]
            v = theta_hat[c] + dt * gamma * acc
            theta_hat[c] = v if v > theta_min[c] else theta_min[c]
    lumped_from_masses(p, theta_hat, th)
    ct_torque(th, kp, kd, q, qd, qr, qdr, qddr, half_t, qm, vm, u, tau)
    for i in range(3):
        w = qd[i]
        sg = 1.0 if w > 0.0 else (-1.0 if w < 0.0 else 0.0)
        tau[i] += theta_hat[3 + 2 * i] * sg + theta_hat[4 + 2 * i] * w


@jit
def ct_torque_at(th, kp, kd, q, qd, qr, qdr, qddr, qe, qde, half_t, qm, vm, u, tau):
    """tau = D^(qe) U + h^(qe, qde), U from the actual errors: computed torque evaluated at a
    chosen state (qe = q for feedback schemes, qe = q_d for the feedforward scheme (4.12))."""
    servo_input(kp, kd, q, qd, qr, qdr, qddr, u)
    hold_midpoint(qe, qde, u, half_t, qm, vm)
    computed_torque_lumped(th, qm, vm, u, tau)


@jit
def delayed_model_torque(th, q, qd, q_prev, qd_prev, lam, half_t, qm, vm, a, out):
    """tau_M(t - lam) = D^ qdd + h^ at the delayed state (8.5), qdd the mean acceleration
    (qd - qd_prev) / lam over the last period (the one the held torque acted in)."""
    for i in range(3):
        a[i] = (qd[i] - qd_prev[i]) / lam
        if half_t > 0.0:
            qm[i] = 0.5 * (q[i] + q_prev[i])
            vm[i] = 0.5 * (qd[i] + qd_prev[i])
        else:
            qm[i] = q_prev[i]
            vm[i] = qd_prev[i]
    computed_torque_lumped(th, qm, vm, a, out)


# gil_jit(deps=...): this kernel inlines kernels of dynamics.py; its source is part of the
# cache key (numba's own key is this file only: a stale cache was seen when dynamics.py
# changed under a cached controllers/kernels.py)
@gil_jit(deps=(_dyn,))
def tdc_delayed(th, kp, kd, q, qd, qr, qdr, qddr, T, half_t, lag, nxt, have, use_now, ws, row,
                tau):
    """tau = D^ U + h^ + tau(t - lam) - tau_M(t - lam) (8.8) with lam = d T.

    ``lag`` = [tau, q, qd] at t - lam; the torque tau(t - lam) was held over the interval
    [t - lam, t - lam + T], so tau_M(t - lam) = D^ qdd + h^ with qdd the mean acceleration over
    that interval, (qd(t - lam + T) - qd(t - lam)) / T, exactly the acceleration that torque
    produced; the state at t - lam + T is ``nxt`` (d >= 2) or this cycle's q, qd (d = 1,
    ``use_now``). With half_t > 0 the model is evaluated at the interval's midpoint, as the
    computed-torque part is (kernels.hold_midpoint). ``ws`` (4, 3) scratch: qm, vm, u, w.
    Writes this cycle's [tau, q, qd] into ``row`` (for the delay line).
    """
    qm, vm, u, w = ws[0], ws[1], ws[2], ws[3]
    ct_torque(th, kp, kd, q, qd, qr, qdr, qddr, half_t, qm, vm, u, tau)
    if have:
        for i in range(3):
            qn = q[i] if use_now else nxt[3 + i]
            vn = qd[i] if use_now else nxt[6 + i]
            u[i] = (vn - lag[6 + i]) / T
            if half_t > 0.0:
                qm[i] = 0.5 * (qn + lag[3 + i])
                vm[i] = 0.5 * (vn + lag[6 + i])
            else:
                qm[i] = lag[3 + i]
                vm[i] = lag[6 + i]
        computed_torque_lumped(th, qm, vm, u, w)   # w = tau_M(t - lam)
        for i in range(3):
            tau[i] += lag[i] - w[i]
    for i in range(3):
        row[i] = tau[i]
        row[3 + i] = q[i]
        row[6 + i] = qd[i]


# -- Chapter 3's background schemes (controllers/background.py) ------------------------------

JACOBIAN_CLIP = 1.0     # rad / (N m): bound of the finite-difference ratio dq / dtau
TORQUE_SCALE = 0.01     # identifier inputs: torque / 100 N m, about the size of q in rad
# (module constants: passed to the kernels as arguments, never read by them as globals)

@jit
def fd_jacobian(dq, dtau, clip, out):
    """out_i = clip(dq_i / dtau_i) (3.10), 0 where the torque did not change."""
    for i in range(dq.shape[0]):
        d = dtau[i]
        if abs(d) < 1e-9:
            out[i] = 0.0
        else:
            r = dq[i] / d
            out[i] = clip if r > clip else (-clip if r < -clip else r)


@jit
def add_squares(w, acc):
    """acc[0] += sum(w^2), acc[1] += 1 (allocation-free running mean)."""
    s = 0.0
    for i in range(w.shape[0]):
        s += w[i] * w[i]
    acc[0] += s
    acc[1] += 1.0


@jit
def jacobian_t_error(jac, e, scale, out):
    """out_i = scale * sum_k jac[k, i] e_k: (dq^/dtau)^T e over the torque columns (3.12)."""
    for i in range(out.shape[0]):
        acc = 0.0
        for k in range(e.shape[0]):
            acc += jac[k, i] * e[k]
        out[i] = scale * acc
