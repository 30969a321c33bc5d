"""The plant's adaptive RK4 sub-steps against a fine reference integration (docs/model.md, Plant).

Reference: the fixed scheme with 1000 equal sub-steps per 5 ms period (5 us; its own error is
~1e-4 of the 50-sub-step scheme's, RK4 being 4th order). Tolerances: the adaptive plant may not
be worse than twice the old 50-sub-step scheme on the same run, nor worse than a small absolute
floor (1e-8 rad, 1e-6 rad/s, 1e-6 N) where the old scheme is even closer.
"""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal, true_robot
from hil import plant as hp
from hil.environment import Environment
from hil.plant import Plant

T = 0.005
REF = 1000          # reference sub-steps per period
OLD = 50            # the fixed scheme the published figures were made with


def _tracking_run(traj, steps, **kw):
    """PD (high gains) tracking ``traj`` on the true plant; returns the states after each period."""
    tb = trajectories.make(traj).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0], **kw)
    pd = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("high"), T)
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    xs = np.empty((steps, 6))
    for k in range(steps):
        i = k % tb.n
        m.q[:], m.qd[:] = plant.q, plant.qd
        r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        pd.update(k * T, T, m, r, tau)
        plant.command(tau)
        plant.advance()
        xs[k] = plant.x
    return xs, plant


def _errors(xs, ref):
    e = np.abs(xs - ref)
    return e[:, :3].max(), e[:, 3:].max()


@pytest.mark.parametrize("traj", ["circle", "rectangular"])
def test_adaptive_plant_matches_fine_reference_in_closed_loop(traj):
    """3 s of closed-loop tracking (the rectangle stops at its corners: joints stick and slip)."""
    ref, _ = _tracking_run(traj, 600, substeps=REF)
    old, _ = _tracking_run(traj, 600, substeps=OLD)
    new, plant = _tracking_run(traj, 600)
    eq_old, ev_old = _errors(old, ref)
    eq, ev = _errors(new, ref)
    assert eq <= max(2 * eq_old, 1e-8), (eq, eq_old)
    assert ev <= max(2 * ev_old, 1e-6), (ev, ev_old)
    # the work bound: never more sub-steps than the fixed scheme (plus the split of a remainder)
    assert plant.substeps_taken <= 600 * (plant.substeps + 1)
    assert plant.substeps_taken < 600 * plant.substeps / 2    # it does take long steps


def test_contact_impact_and_pressing_match_fine_reference():
    """The tool driven into a 5e4 N/m wall at ~0.1 m/s (impact peak ~48 N), then pressed with
    ~9 N: the force history."""
    m = RobotModel(true_robot())
    x0 = np.array([0.53, 0.0, 0.5])
    q0 = m.ik(x0)

    def run(**kw):
        p = Plant(true_robot(), T, q0=q0, contact=Environment("flat", 5e4), **kw)
        fe = np.empty(200)
        for k in range(200):
            x = m.fk(p.q)
            xd = m.jacobian(p.q) @ p.qd
            xr = x0 + [min(0.1 * k * T, 0.03), 0.0, 0.0]   # 0.1 m/s to 1 cm past the wall
            f = 2000.0 * (xr - x) - 100.0 * xd
            p.command(m.gravity(p.q) + m.jacobian(p.q).T @ f)
            p.advance()
            fe[k] = p.fe
        return fe, p

    ref, _ = run(substeps=REF)
    old, _ = run(substeps=OLD)
    new, p = run()
    assert ref.max() > 20.0 and ref[:50].max() == 0.0 and ref[-1] > 5.0   # hit, then pressed
    e_old, e_new = np.abs(old - ref).max(), np.abs(new - ref).max()
    assert e_new <= max(2 * e_old, 1e-6), (e_new, e_old)


def test_creep_under_the_coulomb_band_matches_fine_reference():
    """Net torque inside the band: the joints creep at ~v_eps (not stick, not swing); the creep
    velocity and the drift match the reference."""
    params = true_robot()
    g = RobotModel(params).gravity(np.array([0.2, 0.5, -0.8]))
    tau = g + np.array([3.0, -3.0, 2.0])

    def run(**kw):
        p = Plant(params, T, q0=[0.2, 0.5, -0.8], **kw)
        p.command(tau)
        for _ in range(400):
            p.advance()
        return p

    ref, new = run(substeps=REF), run()
    assert 1e-4 < np.abs(ref.qd).max() < 5e-3                # creeping
    assert np.allclose(new.qd, ref.qd, rtol=1e-3, atol=1e-7)
    assert np.allclose(new.q, ref.q, rtol=0, atol=1e-9)
    assert new.substeps_taken < 400 * new.substeps            # stable on longer steps


def test_breakaway_when_the_torque_ramps_past_coulomb_matches_reference():
    """Joint 1 (no gravity) under a torque ramp 0 -> 2 Kc over 1 s: it creeps, breaks away near
    Kc, then slides; the breakaway time and the path after it match the reference."""
    params = true_robot()
    q0 = np.array([0.0, 0.5, -0.8])
    g = RobotModel(params).gravity(q0)
    kc = params.coulomb[0]

    def run(**kw):
        p = Plant(params, T, q0=q0, **kw)
        tau = g.copy()
        q1 = np.empty(200)
        for k in range(200):
            tau[0] = 2.0 * kc * k / 200
            p.command(tau)
            p.advance()
            q1[k] = p.q[0]
        return q1, p

    ref, pr = run(substeps=REF)
    new, pn = run()
    slid = np.argmax(np.abs(np.diff(ref)) > 10 * hp.DEFAULT_V_EPS * T)
    assert 100 < slid < 160          # past tau = Kc (k = 100), once the joint has sped up
    assert np.argmax(np.abs(np.diff(new)) > 10 * hp.DEFAULT_V_EPS * T) == slid
    assert np.abs(new - ref).max() < 1e-7
    assert pn.qd[0] == pytest.approx(pr.qd[0], rel=1e-6)


def test_adaptive_plant_is_deterministic():
    a, _ = _tracking_run("composite", 300)
    b, _ = _tracking_run("composite", 300)
    assert np.array_equal(a, b)


def test_address_table_call_is_the_array_argument_kernel():
    """The hot path (one compiled call through an address table) gives the bits of the
    array-argument kernel, including after a reset and a partial period."""
    a, b = _tracking_run("composite", 100)[1], _tracking_run("composite", 100)[1]
    b._k = None                              # forces the array-argument call
    for p in (a, b):
        p.reset([0.2, 0.4, -0.6], [0.05, -0.02, 0.001])
        p.command([1.0, 40.0, 10.0])
        for _ in range(50):
            p.advance()
        p.advance(0.37 * T)
    assert np.array_equal(a.x, b.x) and a.substeps_taken == b.substeps_taken


def test_compiled_kernel_matches_its_python_reference():
    params = true_robot()
    tb = trajectories.make("rectangular").table(T)
    model = RobotModel(params)
    x0 = np.concatenate([tb.q[0], [0.003, -0.001, 0.0]])    # joints 1, 2 inside the band
    tau = model.gravity(tb.q[0]) + np.array([4.0, 6.0, -1.0])
    runs = []
    for kernel in (hp.rk4_adaptive, hp.rk4_adaptive.py_func):
        x = x0.copy()
        sp = hp.step_params(T / 50, 1e-3)
        w = np.zeros((7, 3))
        for _ in range(20):
            kernel(model.theta, model.p, x, tau, np.zeros(3), T, hp.DEFAULT_V_EPS,
                   hp.DEFAULT_D11_FLOOR, sp, w)
        runs.append((x, sp[hp.S_COUNT]))
    (xj, nj), (xp, npy) = runs
    assert nj == npy
    assert np.allclose(xj, xp, rtol=1e-12, atol=1e-15)


_P = true_robot().vec


@settings(max_examples=40)
@given(v=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
       a=st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3),
       q=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3))
def test_step_limit_is_bounded_stable_and_matches_python(v, a, q):
    th = RobotModel(true_robot()).theta
    q, v, a = np.array(q), np.array(v), np.array(a)
    sp = hp.step_params(1e-4, 1e-3)
    d = hp.accel(th, _P, q, v, np.zeros(3), hp.DEFAULT_V_EPS, hp.DEFAULT_D11_FLOOR, np.zeros(3))
    h = hp.step_limit(_P, v, a, 1e-3, hp.DEFAULT_V_EPS, *d, sp)
    assert h == hp.step_limit.py_func(_P, v, a, 1e-3, hp.DEFAULT_V_EPS, *d, sp)
    assert 1e-4 <= h <= 1e-3
    assert h == 1e-4 or math.log2(1e-3 / h) == int(math.log2(1e-3 / h))
    if h > 1e-4:
        # stiffness at the slowest reachable velocity stays inside RK4's stable interval
        eps = hp.DEFAULT_V_EPS
        m = np.maximum(np.abs(v) - hp.STEP_REACH * np.abs(a) * h, 0.0)
        phi = np.array(true_robot().coulomb) / eps / np.cosh(m / eps) ** 2 + 8.0
        D = RobotModel(true_robot()).inertia(q)
        D[0, 0] = max(D[0, 0], hp.DEFAULT_D11_FLOOR)
        lam = np.linalg.eigvals(np.linalg.solve(D, np.diag(phi))).real.max()
        assert lam * h <= hp.STEP_STABILITY * (1 + 1e-9)


def test_far_from_zero_velocity_takes_the_long_step():
    th = RobotModel(true_robot()).theta
    sp = hp.step_params(1e-4, 1e-3)
    v, a = np.array([0.5, -0.4, 0.3]), np.array([5.0, 5.0, -5.0])
    d = hp.accel(th, _P, np.array([0.1, 0.5, -0.8]), v, np.zeros(3), hp.DEFAULT_V_EPS,
                 hp.DEFAULT_D11_FLOOR, np.zeros(3))
    assert hp.step_limit(_P, v, a, 1e-3, hp.DEFAULT_V_EPS, *d, sp) == 1e-3
    v[1] = 0.0      # one joint at rest: RK4-stable step for its friction slope
    assert hp.step_limit(_P, v, a, 1e-3, hp.DEFAULT_V_EPS, *d, sp) < 1e-3


@settings(max_examples=40)
@given(q=st.lists(st.floats(-3.2, 3.2), min_size=3, max_size=3),
       qd=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       tau=st.lists(st.floats(-50.0, 50.0), min_size=3, max_size=3))
def test_plant_accel_equals_the_model_forward_dynamics(q, qd, tau):
    """The plant's cheaper dynamics (angle sums, tanh skipped past 20) are the model's."""
    m = RobotModel(true_robot())
    q, qd, tau = np.array(q), np.array(qd), np.array(tau)
    qd[0] *= 1e-3                        # joint 1 inside the Coulomb band
    out = np.zeros(3)
    d = hp.accel(m.theta, m.p, q, qd, tau, hp.DEFAULT_V_EPS, hp.DEFAULT_D11_FLOOR, out)
    ref = m.forward_dynamics(q, qd, tau, v_eps=hp.DEFAULT_V_EPS, d11_floor=hp.DEFAULT_D11_FLOOR)
    assert np.allclose(out, ref, rtol=1e-11, atol=1e-9)
    D = m.inertia(q)
    assert np.allclose(d, [max(D[0, 0], hp.DEFAULT_D11_FLOOR), D[1, 1], D[1, 2], D[2, 2]],
                       rtol=1e-12, atol=1e-14)


@settings(max_examples=5)
@given(q=st.tuples(st.floats(-1, 1), st.floats(0.1, 0.9), st.floats(-1.5, -0.3)).map(np.array),
       qd=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).map(np.array))
def test_unforced_frictionless_adaptive_plant_conserves_energy(q, qd):
    """test_model's energy property on the adaptive sub-steps (seen: <= 7e-10 over 10 s)."""
    from firmware_py.model import RobotParams
    plant = Plant(RobotParams(link1_inertia=0.35, payload=10.0), period=T, q0=q, qd0=qd)
    e0 = plant.energy()
    scale = abs(e0) + plant.model.kinetic_energy(q, qd) + 1.0
    for _ in range(2000):      # 10 s
        plant.advance()
    assert abs(plant.energy() - e0) / scale < 1e-6


def test_bad_substeps_is_a_config_error():
    with pytest.raises(ConfigError):
        Plant(true_robot(), T, substeps=0)
    with pytest.raises(ConfigError):
        Plant(true_robot(), T, substeps=2.5)
