"""The n-joint kernels (firmware_py/model/chain.py) against Pinocchio (<= 1e-10 relative on random
states, all three shipped arms), puma3.urdf against the thesis's closed form (<= 1e-12), and the
shipped URDFs against their sources' own conventions (standard DH for the PUMA 560, modified DH
for the Panda), written here independently of the URDF."""
from __future__ import annotations

import math

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

from firmware_py.model import RobotModel, chain, nominal, robots, urdf  # noqa: E402

RNG_STATES = 200


def rel(x, y):
    return float(np.abs(np.asarray(x) - np.asarray(y)).max() / max(np.abs(y).max(), 1e-300))


class K:
    """Kernel calls with their scratch."""

    def __init__(self, arm):
        self.P, n = arm.P, arm.n
        self.n = n
        self.W = np.zeros((n, chain.WCOLS))
        self.M, self.h = np.zeros((n, n)), np.zeros(n)

    def tau(self, q, qd, qdd):
        out = np.zeros(self.n)
        chain.rnea(self.P, q, qd, qdd, self.W, out)
        return out

    def mass(self, q):
        M = np.zeros((self.n, self.n))
        chain.mass_matrix(self.P, q, self.W, M)
        return M

    def accel(self, q, qd, tau):
        out = np.zeros(self.n)
        assert chain.forward_dynamics(self.P, q, qd, tau, self.W, self.M, self.h, out) > 0
        return out

    def pose(self, q):
        R, p = np.zeros((3, 3)), np.zeros(3)
        chain.forward_kinematics(self.P, q, self.W, R, p)
        return R, p

    def jac(self, q):
        J = np.zeros((6, self.n))
        chain.jacobian(self.P, q, self.W, J)
        return J

    def jdot(self, q, qd):
        J = np.zeros((6, self.n))
        chain.jacobian_dot(self.P, q, qd, self.W, J)
        return J


@pytest.fixture(scope="module", params=robots.ROBOTS)
def arm(request):
    return robots.arm(request.param)


def test_kernels_match_pinocchio(arm):
    model = urdf.pinocchio_model(arm)
    data = model.createData()
    fid = model.getFrameId(arm.tip)
    k = K(arm)
    rng = np.random.default_rng(19)
    worst = {}
    for _ in range(RNG_STATES):
        q, qd = rng.uniform(-math.pi, math.pi, arm.n), rng.uniform(-3, 3, arm.n)
        qdd, tau = rng.uniform(-10, 10, arm.n), rng.uniform(-50, 50, arm.n)
        Mp = pin.crba(model, data, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        pin.computeJointJacobiansTimeVariation(model, data, q, qd)
        pin.updateFramePlacements(model, data)
        checks = {
            "rnea": (k.tau(q, qd, qdd), pin.rnea(model, data, q, qd, qdd)),
            "crba": (k.mass(q), Mp),
            "aba": (k.accel(q, qd, tau), pin.aba(model, data, q, qd, tau)),
            "fk_p": (k.pose(q)[1], data.oMf[fid].translation),
            "fk_R": (k.pose(q)[0], data.oMf[fid].rotation),
            "J": (k.jac(q), pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)),
            "Jdot": (k.jdot(q, qd), pin.getFrameJacobianTimeVariation(
                model, data, fid, pin.LOCAL_WORLD_ALIGNED)),
        }
        for key, (a, b) in checks.items():
            worst[key] = max(worst.get(key, 0.0), rel(a, b))
    assert max(worst.values()) <= 1e-10, worst


def test_jacobian_dot_is_the_time_derivative(arm):
    k, rng = K(arm), np.random.default_rng(3)
    for _ in range(20):
        q, qd = rng.uniform(-2, 2, arm.n), rng.uniform(-2, 2, arm.n)
        e = 1e-6
        fd = (k.jac(q + e * qd) - k.jac(q - e * qd)) / (2 * e)
        assert rel(k.jdot(q, qd), fd) < 1e-7


def test_puma3_urdf_is_the_closed_form():
    k, m = K(robots.arm("puma3")), RobotModel(nominal())
    rng = np.random.default_rng(7)
    worst = [0.0] * 5
    for _ in range(1000):
        q, qd, qdd = rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3), rng.uniform(-10, 10, 3)
        pairs = ((k.mass(q), m.inertia(q)), (k.tau(q, qd, qdd), m.inverse_dynamics(q, qd, qdd)),
                 (k.pose(q)[1], m.fk(q)), (k.jac(q)[:3], m.jacobian(q)),
                 (k.jdot(q, qd)[:3], m.jacobian_dot(q, qd)))
        worst = [max(w, rel(a, b)) for w, (a, b) in zip(worst, pairs)]
    assert max(worst) <= 1e-12, worst


# -- the shipped files against their sources, in the sources' own conventions ------------------
def _rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rx(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _tr(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _mass_gravity(frames, axes, links, armature, q):
    """M(q) and g(q) from link Jacobians: sum m Jv^T Jv + Jw^T R I R^T Jw (+ armature), and
    g = -sum m Jv^T g0. ``frames``: the 4x4 frame of each link's inertia data; ``axes``: (z, o)
    of each joint in the world; ``links``: (m, r, I) in those frames."""
    n = len(q)
    M, g = np.diag(np.asarray(armature, float)), np.zeros(n)
    for i, (m, r, inertia) in enumerate(links):
        T = frames[i]
        c = T[:3, :3] @ r + T[:3, 3]
        Jv, Jw = np.zeros((3, n)), np.zeros((3, n))
        for j in range(i + 1):
            z, o = axes[j]
            Jv[:, j], Jw[:, j] = np.cross(z, c - o), z
        Iw = T[:3, :3] @ np.diag(inertia) @ T[:3, :3].T if np.ndim(inertia) == 1 else \
            T[:3, :3] @ inertia @ T[:3, :3].T
        M += m * Jv.T @ Jv + Jw.T @ Iw @ Jw
        g -= m * Jv.T @ np.array([0, 0, -9.81])
    return M, g


PUMA_DH = [  # d, a, alpha, m, r, I (Corke's Puma560, standard DH; link-1 mass 0 there)
    (0.672, 0, math.pi / 2, 0.0, (0, 0, 0), (0, 0.35, 0)),
    (0, 0.4318, 0, 17.4, (-0.3638, 0.006, 0.2275), (0.13, 0.524, 0.539)),
    (0.15005, 0.0203, -math.pi / 2, 4.8, (-0.0203, -0.0141, 0.070), (0.066, 0.086, 0.0125)),
    (0.4318, 0, math.pi / 2, 0.82, (0, 0.019, 0), (1.8e-3, 1.3e-3, 1.8e-3)),
    (0, 0, -math.pi / 2, 0.34, (0, 0, 0), (0.3e-3, 0.4e-3, 0.3e-3)),
    (0, 0, 0, 0.09, (0, 0, 0.032), (0.15e-3, 0.15e-3, 0.04e-3))]
PUMA_JM_G = [(200e-6, -62.6111), (200e-6, 107.815), (200e-6, -53.7063), (33e-6, 76.0364),
             (33e-6, 71.923), (33e-6, 76.686)]


def test_puma560_urdf_is_corkes_standard_dh_model():
    k = K(robots.arm("puma560"))
    arm_ = [jm * g * g for jm, g in PUMA_JM_G]
    rng = np.random.default_rng(5)
    for _ in range(50):
        q = rng.uniform(-3, 3, 6)
        T, frames, axes = np.eye(4), [], []
        for i, (d, a, al, *_x) in enumerate(PUMA_DH):
            axes.append((T[:3, 2].copy(), T[:3, 3].copy()))
            T = T @ _rz(q[i]) @ _tr(0, 0, d) @ _tr(a, 0, 0) @ _rx(al)
            frames.append(T.copy())
        links = [(m, np.array(r, float), np.array(I, float)) for *_x, m, r, I in PUMA_DH]
        M, g = _mass_gravity(frames, axes, links, arm_, q)
        assert rel(k.mass(q), M) < 1e-12
        assert rel(k.tau(q, np.zeros(6), np.zeros(6)), g) < 1e-12
        assert rel(k.pose(q)[1], T[:3, 3]) < 1e-12 and rel(k.pose(q)[0], T[:3, :3]) < 1e-12


PANDA = {  # modified DH (a_{i-1}, d_i, alpha_{i-1}); Gaz et al. 2019 masses, CoM, inertia
    "a": (0, 0, 0, 0.0825, -0.0825, 0, 0.088), "d": (0.333, 0, 0.316, 0, 0.384, 0, 0),
    "alpha": (0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2),
    "m": (4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 7.35522e-01),
    "c": ((3.875e-03, 2.081e-03, 0), (-3.141e-03, -2.872e-02, 3.495e-03),
          (2.7518e-02, 3.9252e-02, -6.6502e-02), (-5.317e-02, 1.04419e-01, 2.7454e-02),
          (-1.1953e-02, 4.1065e-02, -3.8437e-02), (6.0149e-02, -1.4117e-02, -1.0517e-02),
          (1.0517e-02, -4.252e-03, 6.1597e-02)),
    "I": ((7.0337e-01, -1.3900e-04, 6.7720e-03, 7.0661e-01, 1.9169e-02, 9.1170e-03),
          (7.9620e-03, -3.9250e-03, 1.0254e-02, 2.8110e-02, 7.0400e-04, 2.5995e-02),
          (3.7242e-02, -4.7610e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.0830e-02),
          (2.5853e-02, 7.7960e-03, -1.3320e-03, 1.9552e-02, 8.6410e-03, 2.8323e-02),
          (3.5549e-02, -2.1170e-03, -4.0370e-03, 2.9474e-02, 2.2900e-04, 8.6270e-03),
          (1.9640e-03, 1.0900e-04, -1.1580e-03, 4.3540e-03, 3.4100e-04, 5.4330e-03),
          (1.2516e-02, -4.2800e-04, -1.1960e-03, 1.0027e-02, -7.4100e-04, 4.8150e-03))}


def test_panda_urdf_is_the_modified_dh_model_of_gaz_et_al():
    k = K(robots.arm("panda"))
    rng = np.random.default_rng(6)
    for _ in range(50):
        q = rng.uniform(-2.5, 2.5, 7)
        T, frames, axes = np.eye(4), [], []
        for i in range(7):
            T = T @ _rx(PANDA["alpha"][i]) @ _tr(PANDA["a"][i], 0, 0) @ _rz(q[i]) @ \
                _tr(0, 0, PANDA["d"][i])
            frames.append(T.copy())
            axes.append((T[:3, 2].copy(), T[:3, 3].copy()))
        links = []
        for m, c, v in zip(PANDA["m"], PANDA["c"], PANDA["I"]):
            inertia = np.array([[v[0], v[1], v[2]], [v[1], v[3], v[4]], [v[2], v[4], v[5]]])
            links.append((m, np.array(c), inertia))
        M, g = _mass_gravity(frames, axes, links, np.zeros(7), q)
        flange = T @ _tr(0, 0, 0.107)
        assert rel(k.mass(q), M) < 1e-12
        assert rel(k.tau(q, np.zeros(7), np.zeros(7)), g) < 1e-12
        assert rel(k.pose(q)[1], flange[:3, 3]) < 1e-12


def test_puma560_link1_placeholders_change_nothing():
    text = robots.urdf_text("puma560")
    other = text.replace('<mass value="1.0"/>', '<mass value="7.5"/>').replace(
        'ixx="0.001" ixy="0" ixz="0" iyy="0.35" iyz="0" izz="0.001"',
        'ixx="0.2" ixy="0" ixz="0" iyy="0.35" iyz="0" izz="0.3"')
    assert other != text
    k1, k2 = K(robots.arm("puma560")), K(urdf.from_xml(other))
    rng = np.random.default_rng(8)
    for _ in range(20):
        q, qd, qdd = rng.uniform(-3, 3, 6), rng.uniform(-3, 3, 6), rng.uniform(-5, 5, 6)
        assert rel(k1.tau(q, qd, qdd), k2.tau(q, qd, qdd)) < 1e-13


def test_mass_matrix_is_positive_definite_and_energy_rate_is_power(arm):
    """dE/dt = qd . tau with no friction (checks c(q, qd) against M and g together)."""
    k, rng = K(arm), np.random.default_rng(11)
    for _ in range(20):
        q, qd, tau = rng.uniform(-2, 2, arm.n), rng.uniform(-2, 2, arm.n), rng.uniform(-5, 5, arm.n)
        assert np.linalg.eigvalsh(k.mass(q)).min() > 0
        a = k.accel(q, qd, tau)
        e = 1e-6

        def energy(qq, vv):
            g = k.tau(qq, np.zeros(arm.n), np.zeros(arm.n))
            # potential by the virtual work of g along a straight path from qq to 0 (not needed):
            return 0.5 * vv @ k.mass(qq) @ vv, g
        ke1, _ = energy(q + e * qd, qd + e * a)
        ke0, _ = energy(q - e * qd, qd - e * a)
        g = k.tau(q, np.zeros(arm.n), np.zeros(arm.n))
        # d(KE)/dt = qd . (tau - g) (the Coriolis work vanishes)
        assert abs((ke1 - ke0) / (2 * e) - qd @ (tau - g)) < 1e-6 * max(1.0, abs(qd @ tau))
