"""Every joint-space NN scheme through the executive (issue: Neural compensators)."""
import dataclasses
import sys
import tracemalloc

import numpy as np
import pytest

from firmware_py import trajectories
from firmware_py.controllers import CONTROLLERS, Measurement, Reference, gains_preset, make
from firmware_py.controllers.neural import SCHEMES, NeuralScheme
from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal
from lab.simulate import simulate

# (scheme, eta, factor): second-cycle E_p on the circle must fall below base / factor.
# The etas are points inside each scheme's stable range found by the search (docs/results).
LEARNS = [
    ("nn-ff", 0.01, 1000), ("nn-fb", 0.01, 1000), ("ishiguro", 0.01, 5), ("fe-a", 1e-4, 100),
    ("fe-b", 2e-4, 1000), ("fe-c", 1e-5, 5), ("inv-b", 0.06, 1000), ("inv-c", 0.01, 100),
    ("fel1", 2.4e-4, 50), ("fel2", 3e-6, 10), ("fel2-fd", 1e-7, 1000), ("rct1", 8e-4, 1000),
    ("rct2", 4.6e-4, 1000),
    ("rct2-pos", 1e-6, 50),
    ("pre2", 1e-4, 10),
]
BASE_EP = {}


def base_ep(chapter):
    if chapter not in BASE_EP:
        BASE_EP[chapter] = simulate("ct" if chapter == 4 else "pd", "circle")["cycles"][1]["E_p"]
    return BASE_EP[chapter]


@pytest.mark.parametrize("name,eta,factor", LEARNS)
def test_scheme_reduces_tracking_error(name, eta, factor):
    r = simulate(name, "circle", cycles=2, options={"eta": eta})
    assert "safe_stop" not in r
    assert r["cycles"][1]["E_p"] * factor < base_ep(SCHEMES[name].chapter)


def test_prefilter_one_learns_from_scratch():
    # Prefilter I generates q_r itself (starts at q_r = 0): it learns, but slowly
    e = [c["E_p"] for c in simulate("pre1", "circle", cycles=3, options={"eta": 1e-4})["cycles"]]
    assert e[2] < 0.7 * e[0]


@pytest.mark.parametrize("name,eta,gains", [("inv-b", 0.06, "ch4"), ("pre2", 0.009, "ch5")])
def test_jacobian_schemes_run_at_the_printed_eta_only_as_the_product(name, eta, gains):
    """Issue 17 (b): at Table 4.3's / 5.5's eta J_p E tracks, J_p^T E (signal=jacobian) diverges."""
    g = gains_preset(gains)
    ok = simulate(name, "circle", gains=g, cycles=2, options={"eta": eta})
    assert "safe_stop" not in ok and ok["cycles"][1]["E_p"] < 0.01
    bad = simulate(name, "circle", gains=g, cycles=2, options={"eta": eta, "signal": "jacobian"})
    assert "safe_stop" in bad


def test_every_scheme_is_a_controller_by_name():
    for name in SCHEMES:
        assert name in CONTROLLERS


def test_rct1_and_fel2_fd_are_the_same_loop_when_trained_alike():
    """The earlier FEL II reading (fel2-fd: K_P phi + K_D phi' added to the torque) is RCT I's
    loop moved inside the controller. With the same gradient scaling both give identical
    torques: why it cannot be the thesis's FEL II (docs/schemes.md, "Readings")."""
    model, g, T = RobotModel(nominal()), gains_preset("high"), 0.005
    tb = trajectories.make("circle").table(T)
    a = NeuralScheme(model, g, T, SCHEMES["rct1"], eta=5e-4)
    b = NeuralScheme(model, g, T, dataclasses.replace(SCHEMES["fel2-fd"], grad_gain="unit"),
                     eta=5e-4)
    meas, ref = Measurement(), Reference()
    ta, tb_ = np.zeros(3), np.zeros(3)
    rng = np.random.default_rng(1)
    for k in range(300):
        i = k % tb.n
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        meas.q[:] = tb.q[i] + 0.01 * rng.standard_normal(3)
        meas.qd[:] = tb.qd[i] + 0.05 * rng.standard_normal(3)
        if k == 0:
            a.reset(meas, ref)
            b.reset(meas, ref)
        a.update(k * T, T, meas, ref, ta)
        b.update(k * T, T, meas, ref, tb_)
        np.testing.assert_allclose(ta, tb_, rtol=1e-9, atol=1e-9)


def _drive(c, steps=300, seed=1, before_update=None):
    """The circle with measurement noise; ``before_update(k)`` is called before each update."""
    T = c.period
    tb = trajectories.make("circle").table(T)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    rng = np.random.default_rng(seed)
    for k in range(steps):
        i = k % tb.n
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        meas.q[:] = tb.q[i] + 0.01 * rng.standard_normal(3)
        meas.qd[:] = tb.qd[i] + 0.05 * rng.standard_normal(3)
        if k == 0:
            c.reset(meas, ref)
        if before_update is not None:
            before_update(k)
        c.update(k * T, T, meas, ref, tau)


def test_zero_init_hidden_units_stay_identical_and_uniform_init_differs():
    """SPEC.md section 2: with w(0) = 0 every hidden unit gets the same update forever."""
    model, g = RobotModel(nominal()), gains_preset("ch4")
    z = NeuralScheme(model, g, 0.005, SCHEMES["nn-fb"], hidden=6)
    _drive(z)
    W1, W2 = z.net.state.W1, z.net.state.W2
    assert np.abs(W1).max() > 0          # it learned something
    unit_axis = 0 if W1.shape[0] == 6 else 1
    rows = np.moveaxis(W1, unit_axis, 0)
    assert np.all(rows == rows[0])       # bit-identical hidden units
    u = NeuralScheme(model, g, 0.005, SCHEMES["nn-fb"], hidden=6, init="uniform", seed=3)
    _drive(u)
    rows_u = np.moveaxis(u.net.state.W1, unit_axis, 0)
    assert not np.allclose(rows_u, rows_u[0])


def test_training_signal_choice_changes_the_result():
    ep = {s: simulate("fe-b", "circle", cycles=2, options={"signal": s, "eta": 2e-5})["cycles"][1]["E_p"]
          for s in ("v", "v_pd", "v_p")}
    assert ep["v"] < ep["v_p"]


@pytest.mark.parametrize("opt,val,field", [("eta", -1, "eta"), ("alpha", 1.0, "alpha"),
                                           ("hidden", 0, "hidden"), ("inputs", "x", "inputs"),
                                           ("init", "gauss", "init"), ("signal", "s", "signal"),
                                           ("bp_order", "late", "bp_order")])
def test_bad_scheme_options_are_named_errors(opt, val, field):
    with pytest.raises(ConfigError) as e:
        make("rct1", RobotModel(nominal()), gains_preset("high"), 0.005, **{opt: val})
    assert e.value.field == field


def test_rct1_step_makes_no_allocation_over_10000_steps():
    model, T = RobotModel(nominal()), 0.005
    tb = trajectories.make("circle").table(T)
    c = make("rct1", model, gains_preset("high"), T)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)

    def step(k):
        i = k % tb.n
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        meas.q[:], meas.qd[:] = ref.q, ref.qd
        c.update(k * T, T, meas, ref, tau)

    meas.q[:], meas.qd[:] = tb.q[0], tb.qd[0]
    c.reset(meas, ref)
    for k in range(200):
        step(k)
    blocks0 = sys.getallocatedblocks()
    tracemalloc.start()
    snap0 = tracemalloc.take_snapshot()
    for k in range(10000):
        step(k)
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in snap1.compare_to(snap0, "filename") if s.size_diff > 0)
    assert grown < 2048
    assert sys.getallocatedblocks() - blocks0 < 50


def test_direct_inverse_needs_pd_stabilisation():
    """Ch. 3: bare direct inverse control from w(0) = 0 never moves (dtau = 0 gives a zero
    finite-difference Jacobian); PD-stabilised (Fig. 3.5) it learns."""
    bare = simulate("direct-inverse", "circle", cycles=2, options={"eta": 1.0})["cycles"]
    assert bare[1]["E_p"] > 1000
    stab = simulate("direct-inverse", "circle", cycles=3,
                    options={"eta": 1.0, "stabilised": True})["cycles"]
    assert stab[2]["E_p"] < 0.5 * stab[0]["E_p"]


def _one_step(name, opts, q_err, qd_err, gains="ch4"):
    model, g, T = RobotModel(nominal()), gains_preset(gains), 0.005
    c = make(name, model, g, T, **opts)
    meas, ref = Measurement(), Reference()
    ref.q[:], ref.qd[:], ref.qdd[:] = [0.1, 0.5, -1.2], [0.2, -0.1, 0.3], [1.0, -0.5, 0.2]
    meas.q[:] = ref.q - q_err
    meas.qd[:] = ref.qd - qd_err
    c.reset(meas, ref)
    c._have_prev = True          # measured acceleration from the previous sample
    c._qd_prev[:] = meas.qd - 0.005 * np.array([0.7, -0.2, 0.4])
    c._a[:] = (meas.qd - c._qd_prev) / 0.005
    c._signal(meas, ref)
    return c, ref, meas


def test_jp_product_is_v_over_the_gains_and_the_transpose_stays_selectable():
    """(4.42) read as the product J_p E = [v/K_P; v/K_D; v]; signal="jacobian" is J_p^T E."""
    e, ed = np.array([0.01, -0.02, 0.03]), np.array([0.1, 0.05, -0.2])
    c, ref, meas = _one_step("inv-b", {}, e, ed)
    kp, kd = c.gains.kp, c.gains.kd
    edd = ref.qdd - c._a
    v = edd + kd * ed + kp * e
    np.testing.assert_allclose(c._e, np.concatenate([v / kp, v / kd, v]).astype(np.float32),
                               rtol=1e-6)
    t, _, _ = _one_step("inv-b", {"signal": "jacobian"}, e, ed)
    np.testing.assert_allclose(t._e[0:3], (e + kp / kd * ed + kp * edd).astype(np.float32),
                               rtol=1e-6)
    p, _, _ = _one_step("pre2", {}, e, ed, "high")       # 2x2 block: [v_PD/K_P; v_PD/K_D]
    vpd = p.gains.kd * ed + p.gains.kp * e
    np.testing.assert_allclose(p._e, np.concatenate([vpd / p.gains.kp, vpd / p.gains.kd])
                               .astype(np.float32), rtol=1e-6)


def test_fel2_is_two_output_groups_through_the_pd_gains_trained_on_v_pd():
    """Fig. 5.4 read as PD + K_P phi_p + K_D phi_d, both groups trained on v_PD: the same loop
    as PD on (q_d + phi_p, qd_d + phi_d); the old reading stays as fel2-fd."""
    assert SCHEMES["fel2"].groups == ("p", "d") and SCHEMES["fel2"].signal == "v_pd"
    assert SCHEMES["fel2-fd"].place == "tau_pd" and SCHEMES["fel2-fd"].grad_gain == "pd"
    model, g, T = RobotModel(nominal()), gains_preset("high"), 0.005
    a = make("fel2", model, g, T, eta=1e-4, init="uniform", seed=2)
    b = NeuralScheme(model, g, T, dataclasses.replace(SCHEMES["pre2"], signal="v_pd"), eta=1e-4,
                     init="uniform", seed=2)
    tb = trajectories.make("circle").table(T)
    meas, ref, ta, tb_ = Measurement(), Reference(), np.zeros(3), np.zeros(3)
    rng = np.random.default_rng(4)
    for k in range(200):
        i = k % tb.n
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        meas.q[:] = tb.q[i] + 0.01 * rng.standard_normal(3)
        meas.qd[:] = tb.qd[i] + 0.05 * rng.standard_normal(3)
        if k == 0:
            a.reset(meas, ref)
            b.reset(meas, ref)
        a.update(k * T, T, meas, ref, ta)
        b.update(k * T, T, meas, ref, tb_)
        np.testing.assert_array_equal(ta, tb_)
        phi = a._phi.astype(float)
        pd = g.kp * (ref.q - meas.q) + g.kd * (ref.qd - meas.qd)
        np.testing.assert_allclose(ta, pd + g.kp * phi[0:3] + g.kd * phi[3:6], rtol=1e-9,
                                   atol=1e-9)


def test_craig_gamma_is_a_per_sample_increment_and_per_second_stays_selectable():
    """Appendix A's gamma read like eta: gamma / T per second; the earlier units by name."""
    model, g = RobotModel(nominal()), gains_preset("ch4")
    c = make("craig", model, g, 0.005, gamma=0.01)
    assert c.gamma_rate == pytest.approx(2.0)
    r1 = simulate("craig", "circle", cycles=1, options={"gamma": 0.05})
    r2 = simulate("craig", "circle", cycles=1, options={"gamma": 10.0, "gamma_units": "per_second"})
    assert r1["cycles"] == r2["cycles"]
    with pytest.raises(ConfigError) as e:
        make("craig", model, g, 0.005, gamma_units="hertz")
    assert e.value.field == "gamma_units"


def test_bp_order_sets_which_weights_give_this_cycles_output():
    """Issue 17, readings (k)/(m): "update_first" (default) and "current_then_forward" give
    Phi(t) from the weights after this cycle's update, "forward_first" from the weights before
    it; the two gradient points give different weights; a non-default order runs the generic
    path (the fused step implements the default only)."""
    import copy

    from firmware_py.controllers.neural import BP_ORDERS

    model, g, T = RobotModel(nominal()), gains_preset("ch4"), 0.005
    theta = {}
    for order in BP_ORDERS:
        c = NeuralScheme(model, g, T, SCHEMES["nn-ff"], bp_order=order)
        if order != "update_first":
            assert c._fast is None                              # generic path
        nets = {}

        def keep(k, c=c, nets=nets):
            if k == 40:
                nets["before"] = copy.deepcopy(c.net)
        _drive(c, steps=41, before_update=keep)
        before = nets["before"]
        out_before, out_after = np.zeros(3, np.float32), np.zeros(3, np.float32)
        before.forward(c._x, out_before)
        copy.deepcopy(c.net).forward(c._x, out_after)
        assert not np.array_equal(out_before, out_after)      # the update changed the output
        want = out_before if order == "forward_first" else out_after
        np.testing.assert_array_equal(c._phi, want)
        theta[order] = c.net.state.theta.copy()
    assert not np.array_equal(theta["update_first"], theta["current_then_forward"])
