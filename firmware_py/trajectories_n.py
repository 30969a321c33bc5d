"""Test trajectories for an n-joint arm: the thesis's tip circle through inverse kinematics.

:class:`TipCircle`: the tip follows a circle of radius ``radius`` at constant speed, one turn per
``cycle`` seconds, in the plane spanned by ``u`` and ``v`` (default the thesis's circle plane,
tilted 45 degrees, firmware_py/trajectories.Circle), while the tool keeps the orientation it has
at the home pose: a 6-D task. Joint values by damped least squares (DLS) from the home pose and
then from each sample's solution (continuation):

    dq = J^T (J J^T + lambda^2 I)^-1 e  +  (I - J^+ J) k (q_rest - q),

e the pose error (position; orientation 1/2 sum_i r_i x r_d,i), iterated to |e| < 1e-12 and
a vanishing null-space step. Redundancy (7 joints for the 6-D task): the second term is a
posture task in the task's null space. At its fixed point the posture gradient
q - q_rest has no component the task leaves free, i.e. q(t) is the pose nearest the rest posture
(in the joint-space norm) among those that put the tool on X_d(t): a function of the point on
the circle alone, so the joint path closes after every turn (plain pseudo-inverse rate control
of a redundant arm drifts from turn to turn). For 6 joints the null space is empty and the same
iteration is plain DLS inverse kinematics.

Velocities and accelerations: the joint path is periodic and smooth, so qd_d and qdd_d are its
exact spectral (FFT) derivatives on the table grid; J qd_d reproduces the tip velocity to
~1e-10 m/s (tests/test_nlink.py). Refused with a ConfigError: a circle that leaves the joint
limits or passes a singularity (the DLS does not converge).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.errors import ConfigError, check_positive
from firmware_py.trajectories import Trajectory, TrajectoryTable, circle_path

# home / rest poses, circle planes and the control period of the shipped arms
HOME = {
    # Corke's nominal non-singular pose qn = (0, pi/4, pi, 0, pi/4, 0), with q3 = -pi (the
    # same pose, inside the toolbox's joint-3 limits [-225, 45] degrees)
    "puma560": (0.0, math.pi / 4, -math.pi, 0.0, math.pi / 4, 0.0),
    # Franka Emika's "ready" pose (flange pointing down)
    "panda": (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4),
}
CIRCLES = {
    # the thesis's plane (tilted 45 degrees outward), radius 0.2 m, T = 5 ms (the thesis's)
    "puma560": {"radius": 0.2, "T": 0.005},
    # a vertical circle in the y-z plane at the ready pose, T = 1 ms (libfranka's 1 kHz): the
    # tilted plane straightens the arm (q2 -> 0), where joints 1 and 3 line up and the
    # coupled inertia of that pair is ~25x stiffer for diagonal gains than at the ready pose
    # (largest eigenvalue of diag(M(q0)) M(q)^-1 along the path: 24 tilted, 6.1 vertical)
    "panda": {"radius": 0.2, "T": 0.001, "u": (0.0, 0.0, 1.0), "v": (0.0, 1.0, 0.0)},
}
# default learning rate of the neural schemes as a fraction of the thesis's (SchemeSpec.eta,
# chosen at T = 5 ms): at the Panda's 1 ms the finite-difference velocity (phi - phi') / T of
# RCT I has 5x the thesis's gain, and the thesis's eta 8e-4 diverges within 8 cycles;
# 1/8 (1e-4) converges (nnctl simulate --robot panda --controller rct1 --eta 8e-4 / 1e-4)
ETA_FACTOR = {"puma560": 1.0, "panda": 0.125}


def _pose_error(R, p, Rd, pd, e):
    e[0:3] = pd - p
    e[3:6] = 0.5 * (np.cross(R[:, 0], Rd[:, 0]) + np.cross(R[:, 1], Rd[:, 1])
                    + np.cross(R[:, 2], Rd[:, 2]))


def ik_posture(model, Rd, pd, q0, q_rest, *, k_null=0.5, tol=1e-12, max_iter=200):
    """The pose nearest ``q_rest`` that puts the tip at (Rd, pd), from ``q0`` (module doc).
    Returns (q, iterations); raises ConfigError if it does not converge."""
    q = np.array(q0, float)
    e = np.zeros(6)
    n = model.n
    for it in range(max_iter):
        R, p = model.pose(q)
        _pose_error(R, p, Rd, pd, e)
        J = model.jacobian(q)
        err = float(np.linalg.norm(e))
        lam2 = min(1e-2, err) ** 2          # damping fades as the error does
        JJt = J @ J.T
        dq = J.T @ np.linalg.solve(JJt + lam2 * np.eye(6), e)
        if n > 6:
            Jpinv = J.T @ np.linalg.inv(JJt)
            null = (np.eye(n) - Jpinv @ J) @ (k_null * (np.asarray(q_rest) - q))
            dq += null
        else:
            null = np.zeros(n)
        q += dq
        if err < tol and np.linalg.norm(null) < tol:
            return q, it + 1
    raise ConfigError("trajectory", f"tip pose {np.round(pd, 4).tolist()}",
                      "a pose the arm reaches without a singularity (inverse kinematics did "
                      f"not converge: error {err:.2e} after {max_iter} iterations)")


def spectral_derivatives(q, cycle):
    """(qd, qdd) of a periodic sampled path q (N x n) by FFT."""
    N = q.shape[0]
    w = 2.0 * math.pi * np.fft.fftfreq(N, d=cycle / N)
    Q = np.fft.fft(q, axis=0)
    if N % 2 == 0:
        w[N // 2] = 0.0                     # the Nyquist term has no defined derivative
    qd = np.real(np.fft.ifft(1j * w[:, None] * Q, axis=0))
    qdd = np.real(np.fft.ifft(-(w ** 2)[:, None] * Q, axis=0))
    return qd, qdd


class TipCircle(Trajectory):
    """Tip circle for an n-joint :class:`~firmware_py.model.chain.ChainModel` (module doc)."""

    name = "circle"
    cycle = 4.0
    hold = "foh"
    u = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    v = np.array([0.0, 1.0, 0.0])

    def __init__(self, model, home, *, radius: float = 0.2, centre=None, q_rest=None,
                 cycle: float = 4.0, u=None, v=None):
        self.model = model
        self.home = np.array(home, float)
        if self.home.shape != (model.n,) or not np.all(np.isfinite(self.home)):
            raise ConfigError("home", self.home.tolist(), f"{model.n} finite joint values (rad)")
        arm = getattr(model, "arm", None)
        if arm is not None and (np.any(self.home < arm.lower) or np.any(self.home > arm.upper)):
            i = int(np.argmax((self.home < arm.lower) | (self.home > arm.upper)))
            raise ConfigError(f"home[{i}]", float(self.home[i]),
                              f"within joint {arm.joints[i]}'s limits "
                              f"[{arm.lower[i]:.3f}, {arm.upper[i]:.3f}]")
        self.radius = check_positive("radius", radius)
        self.cycle = check_positive("cycle", cycle)
        R0, p0 = model.pose(self.home)
        self.R0 = R0
        self.centre = p0.copy() if centre is None else np.array(centre, float)
        self.q_rest = self.home if q_rest is None else np.array(q_rest, float)
        if u is not None or v is not None:
            u = np.array(self.u if u is None else u, float)
            v = np.array(self.v if v is None else v, float)
            if abs(np.linalg.norm(u) - 1) > 1e-9 or abs(np.linalg.norm(v) - 1) > 1e-9 \
                    or abs(u @ v) > 1e-9:
                raise ConfigError("circle plane", (u.tolist(), v.tolist()),
                                  "two orthogonal unit vectors")
            self.u, self.v = u, v

    def cartesian(self, t):
        return circle_path(t, self.centre, self.radius, self.u, self.v, self.cycle)

    def sample(self, t):
        t = np.asarray(t, float)
        x, _, _ = self.cartesian(t)
        q = np.empty((len(t), self.model.n))
        # approach the first point from home, then continue sample by sample
        qk = self.home.copy()
        for s in np.linspace(0.0, 1.0, 11)[1:]:
            target = self.model.pose(self.home)[1] * (1 - s) + x[0] * s
            qk, _ = ik_posture(self.model, self.R0, target, qk, self.q_rest)
        for k in range(len(t)):
            qk, _ = ik_posture(self.model, self.R0, x[k], qk, self.q_rest)
            q[k] = qk
        # one more turn from the end to check that the path closes on itself
        q_again, _ = ik_posture(self.model, self.R0, x[0], q[-1], self.q_rest)
        if np.abs(q_again - q[0]).max() > 1e-8:
            raise ConfigError("trajectory", "tip circle", "a circle whose joint path closes "
                              "(the inverse kinematics switched branch)")
        qd, qdd = spectral_derivatives(q, self.cycle)
        self._check_limits(q, qd)
        return q, qd, qdd

    def _check_limits(self, q, qd):
        arm = getattr(self.model, "arm", None)
        if arm is None:
            return
        lo, hi = np.min(q, axis=0), np.max(q, axis=0)
        bad = np.where((lo < arm.lower) | (hi > arm.upper))[0]
        if bad.size:
            i = int(bad[0])
            raise ConfigError("trajectory", f"joint {arm.joints[i]} range "
                              f"[{lo[i]:.3f}, {hi[i]:.3f}]",
                              f"within its limits [{arm.lower[i]:.3f}, {arm.upper[i]:.3f}]")
        vmax = np.max(np.abs(qd), axis=0)
        bad = np.where(vmax > arm.velocity)[0]
        if bad.size:
            i = int(bad[0])
            raise ConfigError("trajectory", f"joint {arm.joints[i]} speed {vmax[i]:.3f}",
                              f"at most its limit {arm.velocity[i]:.3f}")

    def table(self, T: float) -> TrajectoryTable:
        return super().table(T)
