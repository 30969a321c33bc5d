"""Fused steps of the non-NN joint controllers (controllers/fused_joint.py) against their
reference ``update`` (array kernels called through numba's dispatcher): bit-identical torques
and states over whole closed-loop runs, cycle-by-cycle interchangeable, rebound after copies,
and no allocator call in any domain."""
from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers import fused_joint
from firmware_py.model import RobotModel, nominal
from firmware_py.rt import alloccount, ptr
from test_executive_fast import closed_loop as run_closed_loop

T = 0.005
pytestmark = pytest.mark.skipif(not ptr.AVAILABLE, reason="compiled kernels unavailable")

JOINT = ("pd", "ct", "tdc", "craig", "direct-inverse", "indirect-inverse")
# (controller, options): defaults, then variants that take every branch of the fused kernels
CASES = [
    ("pd", {}),
    ("ct", {}),
    ("ct", {"ct_eval": "sample"}),
    ("tdc", {}),
    ("tdc", {"ct_eval": "sample"}),
    ("tdc", {"delay": 3}),
    ("craig", {}),
    ("craig", {"ct_eval": "sample", "gamma": 50.0, "beta": 5.0}),
    ("direct-inverse", {"init": "uniform", "seed": 3, "eta": 1e-3}),
    ("direct-inverse", {"init": "uniform", "seed": 1, "eta": 1e-3, "stabilised": True}),
    ("indirect-inverse", {"init": "uniform", "seed": 2}),
    ("indirect-inverse", {"init": "uniform", "seed": 5, "eta": 1e-2, "eta_id": 1e-2,
                          "hidden": 4, "alpha": 0.5}),
]


def make(name, **opts):
    chapter = ctl.CONTROLLERS[name][1]
    gains = ctl.gains_preset("ch4" if chapter == 4 else "high")
    return ctl.make(name, RobotModel(nominal()), gains, T, **opts)


def pair(name, **opts):
    fast, ref = make(name, **opts), make(name, **opts)
    fused_joint.detach(ref)
    assert fast._fast is not None and ref._fast is None
    return fast, ref


def state(c):
    """Every array the controller keeps between cycles (weights, estimates, delay lines)."""
    out = {}
    for k, v in vars(c).items():
        if isinstance(v, np.ndarray):
            out[k] = v.copy()
        elif hasattr(v, "_buf") and hasattr(v, "_idx"):            # RingBuffer
            out[k] = np.concatenate([v._buf.ravel(), v._idx.astype(float)])
        elif hasattr(v, "_packed"):                                 # Network
            out[k] = v._packed[0].copy()
    return out


def closed_loop(c, cycles=1, traj="circle", perturb=0.02):
    """``c`` on the true plant (10 kg payload, friction), its chapter's trajectory; the (N, 3)
    torques."""
    return run_closed_loop(c, cycles, traj, ctl.CONTROLLERS[c.name][1], perturb)


def assert_same_state(a, b):
    sa, sb = state(a), state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


@pytest.mark.parametrize("name,opts", CASES, ids=[f"{n}-{i}" for i, (n, _) in enumerate(CASES)])
def test_fused_step_is_bit_identical_to_the_reference_update(name, opts):
    """Bit for bit (assert_array_equal, not a tolerance): the fused kernel calls the same
    compiled kernels in the same order, one IEEE operation per statement as the numpy calls."""
    fast, ref = pair(name, **opts)
    a = closed_loop(fast)
    b = closed_loop(ref)
    assert np.isfinite(a).all() and np.abs(a).max() > 1.0
    np.testing.assert_array_equal(a, b)
    assert_same_state(fast, ref)
    assert fast.diagnostics() == ref.diagnostics()


def test_the_runs_exercise_what_they_claim():
    """The variants above are not degenerate: learning, adaptation and the delay line act."""
    di, _ = pair("direct-inverse", init="uniform", seed=3, eta=1e-3)
    theta0 = di.net.state.theta.copy()
    closed_loop(di)
    assert not np.array_equal(di.net.state.theta, theta0)
    ii, _ = pair("indirect-inverse", init="uniform", seed=2)
    closed_loop(ii)
    assert ii.diagnostics()["identifier_mean_sq_error"] > 0.0
    cr, _ = pair("craig")
    closed_loop(cr)
    assert cr.theta_hat[2] > 0.1                  # payload estimate moved off 0
    td = make("tdc", delay=3)
    closed_loop(td)
    assert len(td._hist) == 3 and td._hist.pushed > 3


@pytest.mark.parametrize("name", JOINT)
def test_fused_and_reference_paths_alternate_cycle_by_cycle(name):
    """They share the controller's state arrays: switching path every cycle changes nothing."""
    opts = {"init": "uniform", "seed": 4} if name.endswith("inverse") else {}
    a, _ = pair(name, **opts)
    b, _ = pair(name, **opts)
    keep = b._fast
    tb = trajectories.make("circle", chapter=ctl.CONTROLLERS[name][1]).table(T)
    m, r = ctl.Measurement(), ctl.Reference()
    ta, tb_ = np.zeros(3), np.zeros(3)
    r.q[:], r.qd[:], r.qdd[:] = tb.q[0], tb.qd[0], tb.qdd[0]
    m.q[:] = tb.q[0]
    a.reset(m, r)
    b.reset(m, r)
    rng = np.random.default_rng(0)
    for k in range(200):
        i = k % tb.n
        m.q[:] = tb.q[i] + rng.normal(scale=0.01, size=3)
        m.qd[:] = tb.qd[i] + rng.normal(scale=0.05, size=3)
        r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        b._fast = keep if k % 2 else None
        a.update(k * T, T, m, r, ta)
        b.update(k * T, T, m, r, tb_)
        np.testing.assert_array_equal(ta, tb_)
    assert_same_state(a, b)


@pytest.mark.parametrize("name", ["tdc", "craig", "indirect-inverse"])
def test_copies_rebind_to_their_own_arrays(name):
    """deepcopy / pickle: the copy's fused step works on the copy's arrays (the original is
    untouched) and reproduces the original's run."""
    opts = {"init": "uniform", "seed": 6} if name.endswith("inverse") else {}
    c, ref = pair(name, **opts)
    fresh = [copy.deepcopy(c), pickle.loads(pickle.dumps(c))]
    a = closed_loop(c)
    np.testing.assert_array_equal(a, closed_loop(ref))
    before = state(c)
    for c2 in fresh:
        assert c2._fast is not None and c2._fast.c is c2
        np.testing.assert_array_equal(closed_loop(c2), a)
    after = state(c)
    for k in before:
        np.testing.assert_array_equal(before[k], after[k], err_msg=k)


def test_other_io_arrays_are_rebound():
    """A caller passing other Measurement/Reference/torque arrays gets them read and written."""
    c, ref = pair("ct")
    m1, m2, r = ctl.Measurement(), ctl.Measurement(), ctl.Reference()
    m1.q[:] = [0.1, 0.2, -0.3]
    m2.q[:] = [0.0, -0.4, 0.5]
    r.q[:] = [0.2, 0.1, -0.2]
    t1, t2, w1, w2 = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
    c.update(0.0, T, m1, r, t1)
    c.update(0.0, T, m2, r, t2)
    ref.update(0.0, T, m1, r, w1)
    ref.update(0.0, T, m2, r, w2)
    np.testing.assert_array_equal(t1, w1)
    np.testing.assert_array_equal(t2, w2)
    assert not np.array_equal(t1, t2)


@pytest.mark.skipif(not alloccount.available(), reason="allocator hooks need numba")
@pytest.mark.parametrize("name", JOINT)
def test_fused_step_makes_no_allocator_call(name):
    """The reference path pays numba's MemInfo per array argument (raw domain); the fused step
    pays nothing in any domain."""
    fast, ref = pair(name)
    tb = trajectories.make("circle", chapter=ctl.CONTROLLERS[name][1]).table(T)
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    r.q[:], r.qd[:], r.qdd[:] = tb.q[10], tb.qd[10], tb.qdd[10]
    m.q[:], m.qd[:] = tb.q[10] + 0.01, tb.qd[10] - 0.02
    for c in (fast, ref):
        c.reset(m, r)
        for _ in range(5):                     # past the first-cycle branches
            c.update(0.0, T, m, r, tau)
    r_fast = alloccount.measure(lambda: fast.update(0.0, T, m, r, tau), 2000)
    assert r_fast["calls"] == 0 and r_fast["blocks"] == 0, r_fast
    r_ref = alloccount.measure(lambda: ref.update(0.0, T, m, r, tau), 200)
    assert r_ref["domains"]["raw"] > 0, r_ref


def test_without_pointer_kernels_the_reference_runs(monkeypatch):
    monkeypatch.setattr(ptr, "AVAILABLE", False)
    for name in JOINT:
        assert make(name)._fast is None
