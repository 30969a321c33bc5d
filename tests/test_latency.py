"""Offline actuation latency (lab/latency.py) and sync-offset prediction
(firmware_py/controllers/sync_offset.py)."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.memory import MemoryEncoder
from firmware_py.controllers.sync_offset import SyncOffsetEncoder, sync_offset_predict
from firmware_py.errors import ConfigError
from firmware_py.model import nominal, true_robot
from firmware_py.rt import alloccount, ptr
from lab.latency import LatencyAmplifier, LatencyClock, simulate_latency
from hil.plant import Plant
from lab.simulate import simulate

T = 0.005


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.ERROR)      # the divergences below are expected safe stops
    yield
    logging.disable(logging.NOTSET)


@pytest.mark.parametrize("name", ["pd", "rct1"])
def test_zero_latency_is_bit_identical_to_simulate(name):
    a = simulate(name, "circle", cycles=1, keep_log=True)
    b = simulate_latency(name, "circle", cycles=1, latency=0.0, keep_log=True)
    assert a["cycles"] == b["cycles"]
    for key in ("q", "tau"):
        assert np.array_equal(a["_log"][key], b["_log"][key])
    assert b["latency"] == 0.0 and "stopped_at_s" not in b


def test_latency_changes_the_run():
    a = simulate_latency("pd", "circle", cycles=1, latency=0.0, keep_log=True)
    b = simulate_latency("pd", "circle", cycles=1, latency=0.5e-3, keep_log=True)
    assert not np.array_equal(a["_log"]["q"], b["_log"]["q"])
    assert a["cycles"][0]["E_p"] != b["cycles"][0]["E_p"]


def test_new_torque_acts_latency_into_the_period():
    d = 0.7e-3
    params = true_robot(10.0, 5.0, 8.0)
    q0 = (0.0, 0.7, -1.1)
    p = Plant(params, T, q0=q0)
    amp = LatencyAmplifier(p)
    clock = LatencyClock(p, amp, d)
    p.command(np.array([1.0, 2.0, 3.0]))              # held from the previous cycle
    amp.write(np.array([40.0, -30.0, 20.0]))
    assert np.array_equal(p.tau_cmd, [1.0, 2.0, 3.0])  # not applied at write time
    clock.sleep_until(T)
    ref = Plant(params, T, q0=q0)
    ref.command(np.array([1.0, 2.0, 3.0]))
    ref.advance(d)
    ref.command(np.array([40.0, -30.0, 20.0]))
    ref.advance(T - d)
    assert np.array_equal(p.x, ref.x) and p.t == pytest.approx(T)
    assert np.array_equal(p.tau_cmd, [40.0, -30.0, 20.0])


def test_brake_acts_at_once():
    p = Plant(nominal(), T)
    amp = LatencyAmplifier(p)
    p.command(np.array([5.0, 5.0, 5.0]))
    amp.write(np.array([7.0, 7.0, 7.0]))
    amp.brake()
    assert not amp.has_pending and np.all(p.tau_cmd == 0.0) and amp.braked


@pytest.mark.parametrize("bad", [-1e-4, T, 0.01, float("nan")])
def test_latency_out_of_range_is_a_config_error(bad):
    p = Plant(nominal(), T)
    with pytest.raises(ConfigError) as e:
        LatencyClock(p, LatencyAmplifier(p), bad)
    assert e.value.field == "latency"


def test_rct1_diverges_with_latency_and_tracks_with_prediction_at_half_eta():
    """The docs' figures (docs/schemes.md, 'Actuation latency'): at d = 0.75 ms the thesis
    setting diverges; the sync-offset prediction with half the thesis eta tracks."""
    late = simulate_latency("rct1", "circle", latency=0.75e-3)
    assert late["cycles"] == [] and late["safe_stop"].startswith("SENSOR_NONFINITE")
    assert late["stopped_at_s"] < 1.0
    fixed = simulate_latency("rct1", "circle", latency=0.75e-3, sync_offset=0.75e-3,
                             options={"eta": 0.0004})
    assert "safe_stop" not in fixed and fixed["cycles"][1]["E_p"] < 1e-5


class _Samples:
    """An encoder replaying a sampled trajectory; the sequence number repeats on demand."""

    def __init__(self, q, qd):
        self.q, self.qd, self.k, self.seq = q, qd, 0, 0

    def read(self, q_out, qd_out):
        np.copyto(q_out, self.q[self.k])
        np.copyto(qd_out, self.qd[self.k])
        return self.seq


@given(q0=st.floats(-2, 2), v=st.floats(-3, 3), a=st.floats(-50, 50),
       d=st.floats(0.0, 0.99 * T))
def test_prediction_is_exact_for_constant_acceleration(q0, v, a, d):
    t = np.arange(4) * T
    q = (q0 + v * t + 0.5 * a * t * t)[:, None] * np.ones(3)
    qd = (v + a * t)[:, None] * np.ones(3)
    src = _Samples(q, qd)
    enc = SyncOffsetEncoder(src, d, T)
    qm, qdm = np.zeros(3), np.zeros(3)
    for k in range(4):
        src.k, src.seq = k, k + 1
        enc.read(qm, qdm)
    tk = t[3] + d
    assert np.allclose(qm, q0 + v * tk + 0.5 * a * tk * tk, rtol=0, atol=1e-9)
    assert np.allclose(qdm, v + a * tk, rtol=0, atol=1e-9)


def test_prediction_first_sample_stale_sample_and_nan():
    q = np.array([[0.0] * 3, [0.01] * 3])
    qd = np.array([[1.0] * 3, [2.0] * 3])
    src = _Samples(q, qd)
    d = 1e-3
    enc = SyncOffsetEncoder(src, d, T)
    qm, qdm = np.zeros(3), np.zeros(3)
    src.seq = 1
    enc.read(qm, qdm)                       # no previous sample: a = 0
    assert np.allclose(qm, d * 1.0) and np.allclose(qdm, 1.0)
    src.k, src.seq = 1, 2
    enc.read(qm, qdm)                       # a = (2 - 1) / T
    assert np.allclose(qdm, 2.0 + d * 200.0)
    enc.read(qm, qdm)                       # same sequence: same acceleration, not a = 0
    assert np.allclose(qdm, 2.0 + d * 200.0)
    src.qd = np.array([[np.nan] * 3, [2.0] * 3])
    src.k, src.seq = 0, 3
    enc.read(qm, qdm)                       # a bad sample passes through (the safety layer's)
    assert np.isnan(qdm).all()
    src.qd = qd
    src.k, src.seq = 1, 4
    enc.read(qm, qdm)                       # and the next finite one starts over
    assert np.allclose(qdm, 2.0)


def test_zero_offset_passes_through_and_bad_offset_is_refused():
    src = _Samples(np.array([[0.1, 0.2, 0.3]]), np.array([[1.0, -2.0, 3.0]]))
    enc = SyncOffsetEncoder(src, 0.0, T)
    qm, qdm = np.zeros(3), np.zeros(3)
    enc.read(qm, qdm)
    assert np.array_equal(qm, [0.1, 0.2, 0.3]) and np.array_equal(qdm, [1.0, -2.0, 3.0])
    for bad in (-1e-3, T, float("inf")):
        with pytest.raises(ConfigError) as e:
            SyncOffsetEncoder(src, bad, T)
        assert e.value.field == "sync-offset"


def test_compiled_and_reference_prediction_agree():
    rng = np.random.default_rng(1)
    st_a, st_b = np.zeros(8), np.zeros(8)
    st_a[7] = st_b[7] = -1e9
    for seq in range(20):
        q, qd = rng.normal(size=3), rng.normal(size=3)
        qa, qda, qb, qdb = q.copy(), qd.copy(), q.copy(), qd.copy()
        sync_offset_predict(qa, qda, st_a, seq // 2, 7e-4, T)
        sync_offset_predict.py_func(qb, qdb, st_b, seq // 2, 7e-4, T)
        assert np.array_equal(qa, qb) and np.array_equal(qda, qdb)


@pytest.mark.skipif(not (alloccount.available() and ptr.AVAILABLE),
                    reason="needs numba (allocator hooks, pointer kernels)")
def test_predicting_read_is_allocation_free():
    enc = SyncOffsetEncoder(MemoryEncoder(Plant(nominal(), T, q0=(0.1, 0.5, -1.0))), 7e-4, T)
    q, qd = np.zeros(3), np.zeros(3)
    r = alloccount.measure(lambda: enc.read(q, qd), 5000)
    assert r["calls"] == 0 and r["blocks"] == 0, r


def test_rct1_default_eta_at_1_khz_tolerates_a_one_period_actuation_delay():
    """Below 5 ms RCT I's default eta is thesis * (T / 5 ms)^2 / 2 (controllers.neural.
    default_eta): at 1 kHz a sample that acts 0.95 ms late (one period over CAN) tracks as if
    it acted at once; the older T / 5 ms scaling (1.6e-4) diverges with the same delay."""
    from firmware_py.controllers.neural import SCHEMES, default_eta

    assert default_eta(SCHEMES["rct1"], 0.001) == pytest.approx(8e-4 * 0.5 * 0.2 ** 2)
    assert default_eta(SCHEMES["rct1"], 0.005) == 8e-4           # the thesis's period: printed
    now = simulate_latency("rct1", "circle", T=0.001, cycles=1)
    late = simulate_latency("rct1", "circle", T=0.001, cycles=1, latency=0.95e-3)
    assert "safe_stop" not in late
    assert late["cycles"][0]["E_p"] == pytest.approx(now["cycles"][0]["E_p"], rel=0.05)
    old = simulate_latency("rct1", "circle", T=0.001, cycles=1, latency=0.95e-3,
                           options={"eta": 8e-4 * 0.2})
    assert old["cycles"] == [] and old["safe_stop"].startswith("SENSOR_NONFINITE")
