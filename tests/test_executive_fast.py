"""The compiled fast paths against their references: the fused RCT step vs NeuralScheme's
generic update (bit-identical torques over whole closed-loop runs), and the time-delay
controller's delay line (d >= 1 samples) vs the previous kernel and a plain numpy reference."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers import fast_rct
from firmware_py.controllers.kernels import tdc_torque
from firmware_py.controllers.neural import SCHEMES
from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal, true_robot
from firmware_py.rt import ptr
from hil.plant import Plant

T = 0.005
needs_jit = pytest.mark.skipif(not ptr.AVAILABLE, reason="compiled kernels unavailable")


def closed_loop(c, cycles=2, traj="circle", chapter=5, perturb=0.0):
    """Run ``c`` on the true plant; returns the (N, 3) torques."""
    tb = trajectories.make(traj, chapter=chapter).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0] + perturb, qd0=tb.qd[0])
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    np.copyto(m.q, plant.q)
    np.copyto(m.qd, plant.qd)
    r.q[:], r.qd[:], r.qdd[:] = tb.q[0], tb.qd[0], tb.qdd[0]
    c.reset(m, r)
    out = np.zeros((cycles * tb.n, 3))
    for k in range(cycles * tb.n):
        i = k % tb.n
        np.copyto(m.q, plant.q)
        np.copyto(m.qd, plant.qd)
        r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        c.update(k * T, T, m, r, tau)
        out[k] = tau
        plant.command(tau)
        plant.advance()
    return out


def pair(name, **opts):
    mk = lambda: ctl.make(name, RobotModel(nominal()), ctl.gains_preset("high"), T, **opts)
    fast, ref = mk(), mk()
    fast_rct.detach(ref)
    return fast, ref


@needs_jit
@pytest.mark.parametrize("name", sorted(SCHEMES))
def test_every_scheme_is_fused_and_bit_identical_to_the_generic_update(name):
    spec = SCHEMES[name]
    mk = lambda: ctl.make(name, RobotModel(nominal()),
                          ctl.gains_preset("ch4" if spec.chapter == 4 else "high"), T,
                          eta=spec.eta * 0.05, init="uniform", seed=1)
    fast, ref = mk(), mk()
    fast_rct.detach(ref)
    assert fast._fast is not None, fast_rct.unsupported(spec, fast)
    a = closed_loop(fast, 1, chapter=spec.chapter, perturb=0.02)
    b = closed_loop(ref, 1, chapter=spec.chapter, perturb=0.02)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(fast.net.state.theta, ref.net.state.theta)


@needs_jit
@pytest.mark.parametrize("name,opts", [
    ("rct1", dict(eta=2e-5)),
    ("rct1", dict(eta=2e-5, init="uniform", seed=4)),
    ("rct1", dict(eta=1e-5, init="uniform", seed=1, recurrent=True)),
    ("rct1", dict(eta=2e-5, taps=2, hidden=4, signal="v", inputs="q_hist", init="uniform")),
    ("rct1", dict(eta=2e-5, signal="v_p", alpha=0.5, init="uniform", seed=2)),
    ("rct2", dict(eta=2e-5, init="uniform", seed=5)),
    ("rct2-pos", dict(init="uniform", seed=6)),
    ("ishiguro", dict(init="uniform", seed=2, bound=5.0)),
    ("fel2", dict(eta=1e-8, init="uniform", seed=3, recurrent=True)),
    ("nn-fb", dict(eta=1e-4, taps=2, init="uniform", seed=7, signal="v_pd")),
    ("fe-b", dict(eta=1e-6, inputs="q_derivs", init="uniform", seed=9)),
    ("pre1", dict(eta=1e-4, init="uniform", seed=1)),
    ("inv-c", dict(eta=1e-5, inputs="qd_vel", init="uniform", seed=5)),
])
def test_fused_step_equals_the_generic_update_option_variants(name, opts):
    fast, ref = pair(name, **opts)
    assert fast._fast is not None and ref._fast is None
    a = closed_loop(fast, perturb=0.02)
    b = closed_loop(ref, perturb=0.02)
    assert np.isfinite(a).all() and np.abs(a).max() > 1.0
    np.testing.assert_array_equal(a, b)                      # bit for bit
    np.testing.assert_array_equal(fast.net.state.theta, ref.net.state.theta)
    np.testing.assert_array_equal(fast.phi_min, ref.phi_min)
    np.testing.assert_array_equal(fast.phi_max, ref.phi_max)
    assert fast.diagnostics() == ref.diagnostics()


@needs_jit
def test_fused_and_generic_paths_can_alternate_cycle_by_cycle():
    """Same state arrays: switching paths in the middle of a run changes nothing."""
    a_fast, _ = pair("rct1", eta=2e-5, init="uniform", seed=3)
    b_fast, _ = pair("rct1", eta=2e-5, init="uniform", seed=3)
    keep = b_fast._fast
    tb = trajectories.make("circle", chapter=5).table(T)
    m, r = ctl.Measurement(), ctl.Reference()
    ta, tb_ = np.zeros(3), np.zeros(3)
    r.q[:], r.qd[:], r.qdd[:] = tb.q[0], tb.qd[0], tb.qdd[0]
    a_fast.reset(m, r)
    b_fast.reset(m, r)
    rng = np.random.default_rng(0)
    for k in range(300):
        i = k % tb.n
        m.q[:] = tb.q[i] + rng.normal(scale=0.01, size=3)
        m.qd[:] = tb.qd[i] + rng.normal(scale=0.05, size=3)
        r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        b_fast._fast = keep if k % 2 else None
        a_fast.update(k * T, T, m, r, ta)
        b_fast.update(k * T, T, m, r, tb_)
        np.testing.assert_array_equal(ta, tb_)


@needs_jit
def test_fused_step_rebinds_other_measurement_arrays_and_survives_copies():
    """A deep copy or unpickled copy rebinds its fused step to its *own* arrays: running it
    leaves the original untouched, agrees with the copy's generic path, and - Network re-cuts
    its views into the copy's buffer (nn/network.py __setstate__) - a copy of a fresh
    controller reproduces the original's run bit for bit."""
    c, ref = pair("rct1", eta=2e-5, init="uniform", seed=8)
    fresh = [clone(c) for clone in (copy.deepcopy, lambda x: pickle.loads(pickle.dumps(x)))]
    a = closed_loop(c)
    np.testing.assert_array_equal(a, closed_loop(ref))
    mem = c.net._packed[0].copy()
    for c3 in fresh:
        assert np.shares_memory(c3.net.state.theta, c3.net._packed[0])
        np.testing.assert_array_equal(closed_loop(c3), a)
    for clone in (copy.deepcopy, lambda x: pickle.loads(pickle.dumps(x))):
        c2, c2_ref = clone(c), clone(c)
        fast_rct.detach(c2_ref)
        assert c2._fast is not None and c2._fast.c is c2
        b, b_ref = closed_loop(c2), closed_loop(c2_ref)
        np.testing.assert_array_equal(c.net._packed[0], mem)     # the original untouched
        np.testing.assert_array_equal(b, b_ref)


def test_which_specs_are_fused():
    import dataclasses

    assert all(fast_rct.unsupported(s) is None for s in SCHEMES.values())
    odd = dataclasses.replace(SCHEMES["fel1"], place="elsewhere")
    assert fast_rct.unsupported(odd) == "place elsewhere"
    assert "groups" in fast_rct.unsupported(dataclasses.replace(SCHEMES["pre2"], groups=("d", "p")))
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Future(type(SCHEMES["rct1"])):
        new_feature: bool = False

    spec = Future(**{f.name: getattr(SCHEMES["rct1"], f.name)
                     for f in dataclasses.fields(SCHEMES["rct1"])})
    assert fast_rct.unsupported(spec) is None                       # unknown field at default
    assert "new_feature" in fast_rct.unsupported(dataclasses.replace(spec, new_feature=True))


# -- time-delay control: the delay line -------------------------------------------------------------

def test_tdc_delay_one_equals_the_previous_kernel():
    """lambda = T through the ring buffer reproduces the old 3x3-history kernel bit for bit."""
    model = RobotModel(nominal())
    gains = ctl.gains_preset("ch4")
    new = ctl.make("tdc", model, gains, T)

    class Old(ctl.Controller):
        name = "old-tdc"

        def __init__(self):
            super().__init__(model, gains, T)
            self.half_t = 0.5 * T
            self.hist = np.zeros((3, 3))
            self.have = False
            self.qm, self.vm, self.u, self.w = (np.zeros(3) for _ in range(4))

        def reset(self, meas, ref):
            self.hist[:] = 0.0
            self.have = False

        def update(self, t, period, meas, ref, tau_out):
            tdc_torque(model.theta, gains.kp, gains.kd, meas.q, meas.qd, ref.q, ref.qd, ref.qdd,
                       T, self.half_t, self.hist, self.have, self.qm, self.vm, self.u, self.w,
                       tau_out)
            self.hist[0], self.hist[1], self.hist[2] = tau_out, meas.q, meas.qd
            self.have = True

    for traj in ("circle", "rectangular"):
        np.testing.assert_array_equal(closed_loop(new, 1, traj, 4), closed_loop(Old(), 1, traj, 4))


def reference_tdc(model, gains, d, meas_seq, refs):
    """(8.8) with lambda = d T written out with lists and the model's own inverse dynamics."""
    kp, kd, h = gains.kp, gains.kd, 0.5 * T
    hist = []                                  # [(tau, q, qd)] newest last
    out = []
    for (q, qd), (qr, qdr, qddr) in zip(meas_seq, refs):
        u = qddr + kd * (qdr - qd) + kp * (qr - q)
        qm, vm = q + h * qd + 0.5 * h * h * u, qd + h * u
        tau = model.inverse_dynamics(qm, vm, u)
        if len(hist) >= d:
            tau_l, q_l, qd_l = hist[-d]
            q_n, qd_n = (q, qd) if d == 1 else hist[-d + 1][1:]
            a = (qd_n - qd_l) / T
            tau = tau + tau_l - model.inverse_dynamics(0.5 * (q_n + q_l), 0.5 * (qd_n + qd_l), a)
        hist.append((tau, q.copy(), qd.copy()))
        out.append(tau)
    return np.array(out)


@pytest.mark.parametrize("d", [1, 2, 3, 7])
def test_tdc_delay_line_matches_a_plain_reference(d):
    model = RobotModel(nominal())
    gains = ctl.gains_preset("ch4")
    c = ctl.make("tdc", model, gains, T, delay=d)
    assert c.lam == d * T
    tb = trajectories.make("circle").table(T)
    rng = np.random.default_rng(d)
    n = 60
    meas_seq = [(tb.q[k] + rng.normal(scale=0.01, size=3), tb.qd[k] + rng.normal(scale=0.1, size=3))
                for k in range(n)]
    refs = [(tb.q[k], tb.qd[k], tb.qdd[k]) for k in range(n)]
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    c.reset(m, r)
    got = []
    for (q, qd), (qr, qdr, qddr) in zip(meas_seq, refs):
        m.q[:], m.qd[:], r.q[:], r.qd[:], r.qdd[:] = q, qd, qr, qdr, qddr
        c.update(0.0, T, m, r, tau)
        got.append(tau.copy())
    want = reference_tdc(model, gains, d, meas_seq, refs)
    np.testing.assert_allclose(np.array(got), want, rtol=1e-11, atol=1e-9)
    assert len(c._hist) == d                       # the ring wrapped (n >> d) and holds d rows


def test_tdc_longer_delay_still_tracks_and_bad_delay_is_named():
    from lab.simulate import simulate

    r1 = simulate("tdc", "circle", cycles=2)
    r2 = simulate("tdc", "circle", cycles=2, options={"delay": 2})
    ct = simulate("ct", "circle", cycles=2)
    assert r2["cycles"][1]["E_p"] < ct["cycles"][1]["E_p"]      # still robust at lambda = 2T
    assert r1["cycles"][1]["E_p"] <= r2["cycles"][1]["E_p"] * 1.5
    for bad in (0, 1.5, -2, True):
        with pytest.raises(ConfigError) as e:
            ctl.make("tdc", RobotModel(nominal()), ctl.gains_preset("ch4"), T, delay=bad)
        assert e.value.field == "delay"
