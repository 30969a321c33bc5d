"""End-to-end behaviour of the baseline controllers through the executive (issue: Foundation)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from firmware_py import trajectories
from firmware_py.controllers import Measurement, Reference, gains_preset, make
from firmware_py.model import RobotModel, nominal, true_robot
from hil.plant import Plant
from lab.simulate import simulate


def e_p(result, cycle):
    return result["cycles"][cycle]["E_p"]


def test_computed_torque_cancels_exactly_without_uncertainty():
    for traj in ("circle", "composite"):
        assert e_p(simulate("ct", traj, uncertainty=False), 1) < 1e-6


def test_computed_torque_with_payload_and_friction_has_large_errors():
    assert e_p(simulate("ct", "circle"), 1) > 1.0


def test_literal_sample_evaluation_leaves_a_first_order_sampling_error():
    lit = e_p(simulate("ct", "circle", uncertainty=False, options={"ct_eval": "sample"}), 1)
    assert lit > 1e-5


def test_time_delay_control_cuts_error_tenfold():
    ct = e_p(simulate("ct", "circle"), 1)
    tdc = e_p(simulate("tdc", "circle"), 1)
    assert tdc * 10 < ct


def test_craig_adaptive_converges():
    r = simulate("craig", "circle", cycles=3)
    assert e_p(r, 1) < 0.5 * e_p(r, 0)
    assert e_p(r, 2) < e_p(r, 1)
    # the payload estimate moves from 0 toward the true 10 kg
    assert r["diagnostics"]["theta_hat"]["m_p"] > 3.0


def test_pd_tracks_worse_than_tdc():
    assert e_p(simulate("pd", "circle"), 1) > 100 * e_p(simulate("tdc", "circle"), 1)


def test_nonfinite_torque_is_a_safe_stop():
    from firmware_py.controllers import register
    from firmware_py.controllers.base import Controller

    class Broken(Controller):
        name = "broken"

        def update(self, t, period, meas, ref, tau_out):
            tau_out[:] = np.nan if t > 0.1 else 0.0

    register("broken-test", Broken, 4)
    r = simulate("broken-test", "circle", cycles=1)
    assert r["safe_stop"].startswith("NONFINITE_TORQUE")


@pytest.mark.parametrize("name", ["rectangular", "circle", "composite"])
def test_trajectories_are_periodic_smooth_and_regular(name):
    model = RobotModel(nominal())
    tb = trajectories.make(name).table(0.005)
    p = model.params
    r = p.L2 * np.cos(tb.q[:, 1]) + p.L3 * np.cos(tb.q[:, 1] + tb.q[:, 2])
    assert r.min() > 0.2                        # far from axis 1 (D11 -> 0)
    if name != "rectangular":
        assert np.abs(np.sin(tb.q[:, 2])).min() > 0.1   # far from the elbow singularity
        # velocity is the derivative of position, also across the cycle boundary
        q = np.vstack([tb.q, tb.q[:1]])
        fd = (q[2:] - q[:-2]) / (2 * tb.T)
        assert np.allclose(fd, tb.qd[1:], atol=5e-3)


def test_circle_is_the_documented_circle():
    model = RobotModel(nominal())
    tb = trajectories.make("circle").table(0.005)
    x = np.array([model.fk(q) for q in tb.q])
    c = trajectories.Circle.centre
    assert np.allclose(np.linalg.norm(x - c, axis=1), 0.30, atol=1e-9)
    normal = np.cross(trajectories.Circle.u, trajectories.Circle.v)
    assert np.allclose((x - c) @ normal, 0, atol=1e-9)
    assert abs(normal[2]) == pytest.approx(np.sqrt(0.5))   # tilted 45 degrees


def test_plant_at_rest_under_friction_does_not_chatter():
    """Gravity held by a torque within the Coulomb band: the arm stays still, no oscillation."""
    params = true_robot()
    plant = Plant(params, 0.005, q0=[0.2, 0.5, -0.8])
    g = RobotModel(params).gravity(plant.q)
    plant.command(g + np.array([3.0, -3.0, 2.0]))    # net torque under Kc = 5 N m
    qd_max = 0.0
    for _ in range(400):
        plant.advance()
        qd_max = max(qd_max, float(np.abs(plant.qd).max()))
    assert qd_max < 5e-3           # creeps at most at ~v_eps, never swings
    assert np.isfinite(plant.x).all()


def test_controller_update_makes_no_allocation():
    import tracemalloc

    model = RobotModel(nominal())
    tb = trajectories.make("circle").table(0.005)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    for name in ("pd", "ct", "tdc", "craig"):
        c = make(name, model, gains_preset("ch4"), 0.005)
        meas.q[:], meas.qd[:] = tb.q[0], tb.qd[0]
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[0], tb.qd[0], tb.qdd[0]
        c.reset(meas, ref)
        for _ in range(100):
            c.update(0.0, 0.005, meas, ref, tau)
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        for _ in range(2000):
            c.update(0.0, 0.005, meas, ref, tau)
        after = tracemalloc.take_snapshot()
        tracemalloc.stop()
        grown = sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0)
        assert grown < 1024, (name, grown)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "nnctl", *args],
                          capture_output=True, text=True, timeout=300)


def test_cli_json_output():
    p = run_cli("simulate", "--controller", "ct", "--trajectory", "circle", "--json",
                "--no-uncertainty")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["controller"] == "ct" and out["trajectory"] == "circle" and out["T"] == 0.005
    assert len(out["cycles"]) == 2
    assert set(out["cycles"][0]) == {"E_p", "E_v", "E_c"}
    assert out["cycles"][1]["E_p"] < 1e-6


@pytest.mark.parametrize("args,field", [
    (["--controller", "nope", "--trajectory", "circle"], "controller"),
    (["--controller", "ct", "--trajectory", "square"], "trajectory"),
    (["--controller", "ct", "--trajectory", "circle", "--kp", "-5", "--kd", "20"], "kp"),
    (["--controller", "ct", "--trajectory", "circle", "--kp", "inf", "--kd", "20"], "kp"),
    (["--controller", "ct", "--trajectory", "circle", "--T", "0"], "T"),
    (["--controller", "ct", "--trajectory", "circle", "--T", "-0.005"], "T"),
    (["--controller", "ct", "--trajectory", "circle", "--cycles", "0"], "cycles"),
    (["--controller", "ct", "--trajectory", "circle", "--gamma", "2"], "option"),
])
def test_cli_bad_input_names_the_field_and_exits_2(args, field):
    p = run_cli("simulate", *args)
    assert p.returncode == 2
    assert f"error: {field}:" in p.stderr
    assert "Traceback" not in p.stderr


def test_cli_force_controller_runs_and_rejects_bad_stiffness():
    p = run_cli("simulate", "--controller", "raic", "--environment", "flat", "--ke", "10000",
                "--fd", "10", "--T", "0.001", "--duration", "3", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert abs(out["metrics"]["f_ss"] - 10.0) < 1.0
    bad = run_cli("simulate", "--controller", "srnn", "--ke", "-1")
    assert bad.returncode == 2 and "error: ke:" in bad.stderr


def test_thesis_condition_composite_jumps_in_velocity_and_scales_to_12_s():
    """Issue 17 (e): the sine oscillation is concatenated with the moves (q continuous, qd jumps
    by a w at both ends); the Ch. 5 path is the Ch. 4 one time-scaled to 12 s."""
    c4 = trajectories.make("composite", 4, osc="sine")
    c5 = trajectories.make("composite", 5, osc="sine", ch5="scaled")
    assert (c4.cycle, c4.segment, c5.cycle, c5.segment) == (16.0, 4.0, 12.0, 3.0)
    for c in (c4, c5):
        t = np.array([c.segment - 1e-9, c.segment + 1e-9, 2 * c.segment - 1e-9,
                      2 * c.segment + 1e-9])
        q, qd, _ = c.sample(t)
        assert np.allclose(q[0], q[1], atol=1e-6) and np.allclose(q[2], q[3], atol=1e-6)
        w = 2 * np.pi / (c.segment / 2)
        assert np.allclose(qd[1] - qd[0], c.osc * w, atol=1e-6)
        assert np.allclose(qd[2] - qd[3], c.osc * w, atol=1e-6)
    s4 = c4.sample(np.linspace(0, 16, 9)[:-1])[0]
    s5 = c5.sample(np.linspace(0, 12, 9)[:-1])[0]
    assert np.allclose(s4, s5)                  # the same path, 3/4 of the time
