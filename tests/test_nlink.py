"""n-joint controllers (controllers/nlink.py), tip circle (trajectories_n.py), plant (plant_n.py).

* On puma3.urdf the n-joint laws are the 3-link laws: pd, rct1, rct2 and fel1 give the same
  torques bit for bit as the 3-link fused controllers on the same measurements; ct, tdc and
  nn-fb (model based) agree to 1e-9 (the URDF model equals the closed form to 1e-12).
* Every n-joint controller makes no allocator call per cycle on the 7-joint Panda.
* The tip circle reproduces the Cartesian path (position, velocity, acceleration) and closes.
* The plant conserves energy without torque or friction.
"""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from firmware_py import controllers as ctl  # noqa: E402
from firmware_py import trajectories  # noqa: E402
from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.controllers import Gains, Measurement, Reference, nlink  # noqa: E402
from firmware_py.model import RobotModel, nominal, robots, true_robot  # noqa: E402
from firmware_py.model.chain import ChainModel  # noqa: E402
from firmware_py.rt import alloccount, ptr  # noqa: E402
from firmware_py.trajectories_n import CIRCLES, HOME, TipCircle  # noqa: E402
from hil.plant import Plant  # noqa: E402
from hil.plant_n import PlantN, friction_table  # noqa: E402

pytestmark = pytest.mark.skipif(not ptr.AVAILABLE, reason="needs compiled kernels (numba)")

T = 0.005


def _three_link_inputs(steps=300):
    """(meas.q, meas.qd, ref rows) of a 3-link closed-loop rct1 run: realistic inputs."""
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("high"), T)
    m, r, tau = Measurement(), Reference(), np.zeros(3)
    rows = []
    for k in range(steps):
        m.q[:], m.qd[:] = plant.q, plant.qd
        r.q[:], r.qd[:], r.qdd[:] = tb.q[k], tb.qd[k], tb.qdd[k]
        rows.append((m.q.copy(), m.qd.copy(), r.q.copy(), r.qd.copy(), r.qdd.copy()))
        c.update(k * T, T, m, r, tau)
        plant.command(tau)
        plant.advance()
    return rows


@pytest.mark.parametrize("name, exact", [("pd", True), ("rct1", True), ("rct2", True),
                                         ("fel1", True), ("ct", False), ("tdc", False),
                                         ("nn-fb", False)])
def test_n_joint_laws_on_puma3_are_the_3_link_laws(name, exact):
    rows = _three_link_inputs()
    gains = ctl.gains_preset("high")
    opts = {"eta": 1e-3} if name in nlink.NEURAL else {}
    c3 = ctl.make(name, RobotModel(nominal()), gains, T, **opts)
    # the same registry: a chain model (here puma3.urdf) gets the general n-joint law
    cn = ctl.make(name, ChainModel(robots.arm("puma3").P), Gains.of(gains.kp, gains.kd, 3), T,
                  **opts)
    assert isinstance(cn, nlink.NJoint)
    m3, r3, t3 = Measurement(), Reference(), np.zeros(3)
    mn, rn, tn = Measurement(3), Reference(3), np.zeros(3)
    worst = 0.0
    for k, row in enumerate(rows):
        for (m, r) in ((m3, r3), (mn, rn)):
            m.q[:], m.qd[:], r.q[:], r.qd[:], r.qdd[:] = row
        if k == 0:
            c3.reset(m3, r3)
            cn.reset(mn, rn)
        c3.update(k * T, T, m3, r3, t3)
        cn.update(k * T, T, mn, rn, tn)
        if exact:
            assert np.array_equal(t3, tn), (k, t3, tn)
        worst = max(worst, float(np.abs(t3 - tn).max() / max(1.0, np.abs(t3).max())))
    assert worst <= (0.0 if exact else 1e-9), worst


def _panda_loop(name):
    arm = robots.arm("panda")
    model = ChainModel(arm.P, arm)
    q0 = np.array(HOME["panda"])
    gains, scale = nlink.scaled_setup(model, q0, name=name)
    opts = {"signal_scale": scale, "eta": 1e-4} if name in nlink.NEURAL else {}
    c = nlink.make(name, model, gains, 0.001, **opts)
    plant = PlantN(arm.P, friction_table(7), 0.001, q0=q0)
    m, r, tau = Measurement(7), Reference(7), np.zeros(7)
    r.q[:] = q0
    m.q[:] = plant.q
    c.reset(m, r)

    def step():
        np.copyto(m.q, plant.q)
        np.copyto(m.qd, plant.qd)
        c.update(0.0, 0.001, m, r, tau)
        np.copyto(plant.tau_cmd, tau)
    return step, c


@pytest.mark.skipif(not alloccount.available(), reason="needs the allocator hooks")
@pytest.mark.parametrize("name", nlink.NAMES)
def test_n_joint_controllers_make_no_allocator_call_per_cycle(name):
    step, c = _panda_loop(name)
    r = alloccount.measure(step, 5000)
    assert r["calls"] == 0, r


def test_n_joint_controller_survives_deepcopy_and_restart():
    step, c = _panda_loop("rct1")
    for _ in range(50):
        step()
    w = c.net.state.theta.copy()
    d = copy.deepcopy(c)
    assert np.array_equal(d.net.state.theta, w)
    m, r = Measurement(7), Reference(7)
    c.restart(m, r)
    assert np.array_equal(c.net.state.theta, w)


def test_network_size_follows_the_joint_count():
    for name, n in (("puma560", 6), ("panda", 7)):
        model = ChainModel(robots.arm(name).P)
        c = nlink.make("rct1", model, Gains.of(1.0, 1.0, n), T)
        assert (c.net.n_in, c.net.n_out) == (3 * n, n)


def test_wrong_gain_count_is_a_config_error():
    model = ChainModel(robots.arm("panda").P)
    with pytest.raises(ConfigError, match="gains"):
        ctl.make("pd", model, Gains.of(1.0, 1.0, 3), T)


def test_a_3_link_only_scheme_on_a_chain_model_is_a_config_error():
    model = ChainModel(robots.arm("panda").P)
    with pytest.raises(ConfigError, match="n-joint arm"):
        ctl.make("craig", model, Gains.of(1.0, 1.0, 7), T)


@pytest.mark.parametrize("robot", ["puma560", "panda"])
def test_tip_circle_follows_the_cartesian_path_and_closes(robot):
    arm = robots.arm(robot)
    model = ChainModel(arm.P, arm)
    spec = dict(CIRCLES[robot])
    Tr = 0.02
    spec.pop("T")
    tc = TipCircle(model, HOME[robot], **spec)
    tb = tc.table(Tr)
    t = np.arange(tb.n) * Tr
    x, xd, xdd = tc.cartesian(t)
    for k in range(0, tb.n, 7):
        R, p = model.pose(tb.q[k])
        J, Jd = model.jacobian(tb.q[k]), model.jacobian_dot(tb.q[k], tb.qd[k])
        assert np.abs(p - x[k]).max() < 1e-10
        assert np.abs(R - tc.R0).max() < 1e-10                      # orientation held
        assert np.abs(J @ tb.qd[k] - np.r_[xd[k], 0, 0, 0]).max() < 1e-8
        assert np.abs(J @ tb.qdd[k] + Jd @ tb.qd[k] - np.r_[xdd[k], 0, 0, 0]).max() < 1e-6
    assert np.all(tb.q >= arm.lower) and np.all(tb.q <= arm.upper)


def test_redundant_arm_sits_at_the_pose_nearest_rest():
    """7 joints: at every sample the posture gradient has no component in the task's null
    space (the redundancy resolution of trajectories_n)."""
    arm = robots.arm("panda")
    model = ChainModel(arm.P, arm)
    spec = dict(CIRCLES["panda"])
    spec.pop("T")
    tc = TipCircle(model, HOME["panda"], **spec)
    tb = tc.table(0.05)
    for q in tb.q[::5]:
        J = model.jacobian(q)
        N = np.eye(7) - np.linalg.pinv(J) @ J
        assert np.abs(N @ (q - tc.q_rest)).max() < 1e-9


@pytest.mark.parametrize("robot", ["puma560", "panda"])
def test_plant_conserves_energy_without_torque_or_friction(robot):
    arm = robots.arm(robot)
    n = arm.n
    p = PlantN(arm.P, friction_table(n), 0.005, substeps=10, q0=np.full(n, 0.3),
               qd0=np.full(n, 0.5))
    e0 = p.energy()
    for _ in range(200):
        p.advance()
    assert abs(p.energy() - e0) < 1e-6 * abs(e0)


def test_adaptive_plant_matches_a_fine_fixed_step_reference():
    arm = robots.arm("puma560")
    u = robots.uncertainty("puma560", arm)
    F = friction_table(6, u.coulomb, u.viscous, u.width, u.offset)
    q0 = np.array(HOME["puma560"])
    ad = PlantN(arm.P, F, 0.005, q0=q0)
    ref = PlantN(arm.P, F, 0.005, substeps=200, q0=q0)
    tau = np.array([30.0, -60.0, 20.0, 1.0, -0.5, 0.3]) * np.sin(np.arange(6) + 1.0)
    for k in range(200):
        for p in (ad, ref):
            p.command(tau * math.cos(0.02 * k))
            p.advance()
    assert np.abs(ad.q - ref.q).max() < 1e-4, (ad.q - ref.q)


def test_rct1_beats_pd_by_three_orders_on_the_puma560_tip_circle():
    """Issue 19's criterion on the 6-DoF arm: RCT I with the payload and friction uncertainty,
    second-cycle E_p at least 1000x below PD with the same gains (lab/simulate_n.py)."""
    from lab.simulate_n import ArmSetup, run

    pd = ArmSetup("puma560", "pd")
    rct = copy.copy(pd)
    rct.controller_name, rct.chapter = "rct1", 5
    rct.controller = ctl.make("rct1", pd.model, pd.gains, pd.T,
                              signal_scale=1.0 / np.diag(pd.model.inertia(pd.table.q[0])))
    e_pd = run(pd)["cycles"][1]["E_p"]
    e_rct = run(rct)["cycles"][1]["E_p"]
    assert e_rct * 1000 <= e_pd, (e_rct, e_pd)


def test_nnctl_simulate_robot_runs_the_n_joint_path(capsys):
    import json

    from nnctl.main import main

    assert main(["simulate", "--robot", "puma560", "--controller", "pd", "--cycles", "1",
                 "--T", "0.02", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["joints"] == 6 and r["robot"] == "puma560" and len(r["cycles"]) == 1
    assert len(r["gains"]["kp"]) == 6


@pytest.mark.parametrize("argv, field", [
    (["--robot", "panda", "--controller", "craig"], "controller"),
    (["--robot", "panda", "--controller", "pd", "--trajectory", "rectangular"], "trajectory"),
    (["--robot", "panda", "--controller", "pd", "--kp", "1,2,3"], "kp"),
    (["--robot", "panda", "--controller", "rct1", "--signal", "v"], "signal"),
    (["--robot", "panda", "--controller", "pd", "--home", "9,0,0,0,0,0,0"], "home[0]"),
    (["--robot", "panda", "--controller", "pd", "--home", "0,0,0"], "home"),
])
def test_nnctl_simulate_robot_refuses_what_an_n_joint_arm_cannot_take(argv, field, capsys):
    from nnctl.main import main

    assert main(["simulate"] + argv) == 2
    assert f"{field}:" in capsys.readouterr().err


def test_nnctl_simulate_arm_runs_with_the_urdf_limits_and_the_safe_start(capsys):
    """``nnctl simulate --robot puma560`` runs through the executive with the URDF's limits and,
    for RCT I, the safe start (init="quiet"): no start-up transient (the zero start asked for
    1e5 N m); ``--no-limits`` is the thesis's unlimited run with its zero start."""
    import json

    from nnctl.main import main

    assert main(["simulate", "--robot", "puma560", "--controller", "rct1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["limits"]["relaxed"] is False and r["diagnostics"]["init"] == "quiet"
    assert "safe_stop" not in r and max(r["peak_torque"]["value"]) < 200.0
    assert r["cycles"][1]["E_p"] < 1e-5
    assert main(["simulate", "--robot", "puma560", "--controller", "rct1", "--no-limits",
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["limits"]["relaxed"] is True and r["diagnostics"]["init"] == "zero"
    assert max(r["peak_torque"]["value"]) > 1000.0
