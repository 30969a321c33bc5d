"""Robot model properties (SPEC.md section 1): checked over random states with hypothesis."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, RobotParams, dyn, kin, nominal, true_robot
from hil.plant import Plant

NOM = RobotModel(nominal())
TRUE = RobotModel(true_robot())

angle = st.floats(-math.pi, math.pi)
speed = st.floats(-3.0, 3.0)
vec3 = st.tuples(angle, angle, angle).map(np.array)
vel3 = st.tuples(speed, speed, speed).map(np.array)


def away_from_axis(q, model=NOM, r_min=0.05):
    p = model.params
    return p.L2 * math.cos(q[1]) + p.L3 * math.cos(q[1] + q[2]) > r_min


@pytest.mark.parametrize("m", [NOM, TRUE], ids=["nominal", "true"])
@given(q=vec3)
def test_inertia_symmetric_positive_definite(m, q):
    if not away_from_axis(q):
        return
    D = m.inertia(q)
    assert np.allclose(D, D.T)
    assert np.linalg.eigvalsh(D).min() > 0


@given(q=vec3, qd=vel3)
def test_ddot_minus_2c_is_skew(q, qd):
    h = 1e-6
    Ddot = (TRUE.inertia(q + h * qd) - TRUE.inertia(q - h * qd)) / (2 * h)
    N = Ddot - 2 * TRUE.coriolis_matrix(q, qd)
    assert np.allclose(N, -N.T, atol=1e-6)


@given(q=vec3, qd=vel3)
def test_coriolis_matrix_matches_bias_vector(q, qd):
    c = TRUE.bias(q, qd) - TRUE.gravity(q)
    assert np.allclose(TRUE.coriolis_matrix(q, qd) @ qd, c, atol=1e-9)


@given(q=vec3, qd=vel3, qdd=vel3)
def test_inverse_and_forward_dynamics_consistent(q, qd, qdd):
    if not away_from_axis(q, TRUE):
        return
    tau = TRUE.inverse_dynamics(q, qd, qdd, with_friction=True)
    assert np.allclose(TRUE.forward_dynamics(q, qd, tau), qdd, atol=1e-8)


@given(q=vec3, qd=vel3, qdd=vel3)
def test_regressors_are_linear_in_their_parameters(q, qd, qdd):
    from firmware_py.controllers.kernels import craig_regressor

    Y = np.zeros((3, 6))
    dyn.regressor_lumped(q, qd, qdd, Y)
    assert np.allclose(Y @ TRUE.theta, TRUE.inverse_dynamics(q, qd, qdd), atol=1e-9)
    W = np.zeros((3, 9))
    craig_regressor(TRUE.p, q, qd, qdd, Y, W)
    par = TRUE.params
    theta = [par.M2, par.M3, par.payload, 5, 8, 5, 8, 5, 8]
    assert np.allclose(W @ theta, TRUE.inverse_dynamics(q, qd, qdd, with_friction=True),
                       atol=1e-9)


@given(q=vec3)
def test_jacobian_matches_finite_differences(q):
    h = 1e-6
    J = NOM.jacobian(q)
    Jfd = np.column_stack([(NOM.fk(q + h * e) - NOM.fk(q - h * e)) / (2 * h) for e in np.eye(3)])
    assert np.allclose(J, Jfd, atol=1e-8)


@given(q=vec3, qd=vel3)
def test_jacobian_dot_matches_finite_differences(q, qd):
    h = 1e-6
    Jd_fd = (NOM.jacobian(q + h * qd) - NOM.jacobian(q - h * qd)) / (2 * h)
    assert np.allclose(NOM.jacobian_dot(q, qd), Jd_fd, atol=1e-7)


def test_sign_convention_of_kinematics():
    # SPEC: z = L1 + L2 S2 + L3 S23 (the printed "- L3 S23" is a misprint): raising q3 raises z.
    q = np.array([0.0, 0.0, 0.5])
    assert NOM.fk(q)[2] == pytest.approx(0.673 + 0.432 * math.sin(0.5))
    assert NOM.fk([0, 0, 0]) == pytest.approx([0.864, 0, 0.673])


@pytest.mark.parametrize("elbow", [kin.ELBOW_UP, kin.ELBOW_DOWN])
@given(q=st.tuples(angle, st.floats(-1.2, 1.2), st.floats(0.1, 2.8)).map(np.array))
def test_fk_of_ik_is_identity_on_both_branches(elbow, q):
    q = q.copy()
    q[2] = -q[2] if elbow == kin.ELBOW_UP else q[2]
    if not away_from_axis(q, r_min=0.02):
        return
    x = NOM.fk(q)
    q_ik = NOM.ik(x, elbow)
    assert np.allclose(NOM.fk(q_ik), x, atol=1e-9)
    assert (q_ik[2] <= 0) if elbow == kin.ELBOW_UP else (q_ik[2] >= 0)


@pytest.mark.parametrize("x", [[2.0, 0, 0.673], [0.0, 0.0, 1.0], [0.0, 0.0, 0.673],
                               [np.nan, 0, 0]])
def test_unreachable_target_is_a_named_error(x):
    with pytest.raises(ConfigError) as err:
        NOM.ik(x)
    assert err.value.field == "target"


def test_bad_parameters_are_named_errors():
    with pytest.raises(ConfigError, match="robot.L2"):
        RobotParams(L2=-1.0)
    with pytest.raises(ConfigError, match="robot.coulomb"):
        RobotParams(coulomb=(1.0, -2.0, 0.0))


def test_jit_kernels_equal_python_reference():
    q, qd, u = np.array([0.3, 0.5, -0.7]), np.array([0.4, -0.2, 0.9]), np.array([1.0, 2.0, 3.0])
    a, b = np.zeros(3), np.zeros(3)
    dyn.computed_torque_lumped(TRUE.theta, q, qd, u, a)
    dyn.computed_torque_lumped.py_func(TRUE.theta, q, qd, u, b)
    assert np.allclose(a, b, rtol=1e-14)
    A, B = np.zeros((3, 3)), np.zeros((3, 3))
    kin.jacobian_dot(TRUE.p, q, qd, A)
    kin.jacobian_dot.py_func(TRUE.p, q, qd, B)
    assert np.allclose(A, B, rtol=1e-14)


def test_against_independent_sympy_lagrangian():
    """Derive D, c, g from the Lagrangian with sympy (rods + tip point mass) at one state."""
    sp = pytest.importorskip("sympy")
    t = sp.symbols("t")
    L1, L2, L3, M2, M3, mp, g, s = 0.673, 0.432, 0.432, 15.91, 11.36, 10.0, 9.81, sp.symbols("s")
    q = [sp.Function(f"q{i}")(t) for i in range(1, 4)]

    def point(link, dist):
        """A point ``dist`` along link 2 or 3, in the base frame."""
        base = 1 if link == 3 else 0
        ang = q[1] + q[2] if link == 3 else q[1]
        r = base * L2 * sp.cos(q[1]) + dist * sp.cos(ang)
        z = L1 + base * L2 * sp.sin(q[1]) + dist * sp.sin(ang)
        return sp.Matrix([r * sp.cos(q[0]), r * sp.sin(q[0]), z])

    def ke_density(pt):
        v = pt.diff(t)
        return (v.T * v)[0] / 2

    T = (sp.integrate(ke_density(point(2, s)) * M2 / L2, (s, 0, L2))
         + sp.integrate(ke_density(point(3, s)) * M3 / L3, (s, 0, L3))
         + mp * ke_density(point(3, L3)))
    V = g * (M2 * point(2, L2 / 2)[2] + M3 * point(3, L3 / 2)[2] + mp * point(3, L3)[2])
    Lag = T - V
    tau = [sp.diff(Lag.diff(qi.diff(t)), t) - Lag.diff(qi) for qi in q]
    q0, qd0, qdd0 = [0.3, 0.5, -0.7], [0.4, -0.2, 0.9], [1.0, 2.0, 3.0]
    subs = {}
    for i in range(3):
        subs[q[i].diff(t, 2)] = qdd0[i]
    for i in range(3):
        subs[q[i].diff(t)] = qd0[i]
    for i in range(3):
        subs[q[i]] = q0[i]
    ref = np.array([float(sp.N(ti.subs(subs))) for ti in tau])
    ours = TRUE.inverse_dynamics(q0, qd0, qdd0)
    assert np.allclose(ours, ref, rtol=1e-10)


@settings(max_examples=5)
@given(q=st.tuples(st.floats(-1, 1), st.floats(0.1, 0.9), st.floats(-1.5, -0.3)).map(np.array),
       qd=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(np.array))
def test_unforced_frictionless_plant_conserves_energy(q, qd):
    # link-1 inertia 0.35 kg m^2 (a real PUMA's) keeps joint 1 regular wherever the arm swings
    plant = Plant(RobotParams(link1_inertia=0.35, payload=10.0), period=0.005, substeps=50,
                  q0=q, qd0=qd)
    e0 = plant.energy()
    scale = abs(e0) + plant.model.kinetic_energy(q, qd) + 1.0
    for _ in range(2000):      # 10 s
        plant.advance()
    assert abs(plant.energy() - e0) / scale < 1e-6


@settings(max_examples=50, deadline=None)
@given(q=vec3, qd=vel3, mp=st.floats(0.0, 20.0), kc=st.floats(0.0, 10.0), kv=st.floats(0.0, 10.0))
def test_payload_and_friction_enter_as_in_the_true_robot(q, qd, mp, kc, kv):
    """with_payload_friction (a calibration into the nominal model) gives the same dynamics as
    true_robot with those values; None keeps a value, no change is the same object."""
    base = nominal()
    assert base.with_payload_friction() is base
    ident = RobotModel(base.with_payload_friction(payload=mp, coulomb=[kc] * 3, viscous=kv))
    ref = RobotModel(true_robot(mp, kc, kv))
    assert np.array_equal(ident.p, ref.p) and np.array_equal(ident.theta, ref.theta)
    assert np.allclose(ident.inverse_dynamics(q, qd, qd, with_friction=True),
                       ref.inverse_dynamics(q, qd, qd, with_friction=True))
    only = base.with_payload_friction(payload=mp)
    assert only.payload == mp and only.coulomb == base.coulomb and only.viscous == base.viscous
    with pytest.raises(ConfigError, match="robot.viscous"):
        base.with_payload_friction(viscous=[1.0, -kv - 1.0, 1.0])
    with pytest.raises(ConfigError, match="robot.payload"):
        base.with_payload_friction(payload=-mp - 1.0)
