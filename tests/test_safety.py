"""Safety layer: every reaction injected, with its reaction and reason code asserted.

Each test drives the real executive (fast path, and the reference path where it matters) with
in-memory drivers; "safe stop" = zero torque written, then the amplifier's brake request.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from drivers.base import Amplifier, Encoder, ForceSensor, Hardware
from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers.base import Controller
from firmware_py.errors import ConfigError
from firmware_py.executive import Executive
from firmware_py.rt.clock import DeadlineClock as StepClock   # each sleep jumps to its deadline
from firmware_py.model import RobotModel, nominal, true_robot
from firmware_py import safety as S
from firmware_py.safety import (N_REASONS, Reason, SafetyConfig, SafetyLayer,
                                check_inputs_kernel, end_cycle_kernel, filter_kernel,
                                mark_kernel, nn_check)
from firmware_py.telemetry import Telemetry
from hil.plant import Plant

T = 0.005


class FakeEncoder(Encoder):
    """q, qd set by the test; ``seq_fn(k)`` gives the k-th read's sequence number."""

    def __init__(self, q=(0.1, 0.5, -1.0), seq_fn=None):
        self.q = np.array(q, float)
        self.qd = np.zeros(3)
        self.k = 0
        self.seq_fn = seq_fn or (lambda k: k & 0xFF)
        self.stamp = None

    def read(self, q_out, qd_out):
        np.copyto(q_out, self.q)
        np.copyto(qd_out, self.qd)
        self.k += 1
        return self.seq_fn(self.k)


class RecordingAmplifier(Amplifier):
    def __init__(self):
        self.writes = []
        self.braked = False
        self.brake_after_zero = None

    def write(self, tau):
        self.writes.append(np.array(tau))

    def brake(self):
        self.braked = True
        self.brake_after_zero = bool(self.writes) and not np.any(self.writes[-1])


class Const(Controller):
    """tau = value(k) (a callable of the update count), counting its calls."""

    name = "const"

    def __init__(self, value):
        super().__init__(RobotModel(nominal()), ctl.gains_preset("ch4"), T)
        self.value = value
        self.calls = 0

    def update(self, t, period, meas, ref, tau_out):
        tau_out[:] = self.value(self.calls)
        self.calls += 1


def table():
    return trajectories.make("circle").table(T)


def make(controller, enc=None, amp=None, fast=True, telemetry=None, fs=None, **cfg):
    enc = enc or FakeEncoder()
    amp = amp or RecordingAmplifier()
    ex = Executive(controller, Hardware(enc, amp, fs), table(), StepClock(),
                   safety=SafetyConfig(**cfg), fast=fast, telemetry=telemetry)
    return ex, enc, amp


def assert_safe_stop(ex, amp, code):
    assert ex.stopped_reason is not None and ex.stopped_reason.startswith(code.name + ":")
    assert amp.braked and amp.brake_after_zero          # zero torque written, then brake
    assert ex.safety.counts[code] >= 1
    assert not ex.step()                                # stays stopped, drivers untouched


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def fast(request):
    return request.param


# -- command guards --------------------------------------------------------------------------------

def test_nonfinite_torque_is_a_safe_stop(fast, caplog):
    c = Const(lambda k: [1.0, np.nan, 0.0] if k == 5 else [1.0, 2.0, 3.0])
    ex, enc, amp = make(c, fast=fast)
    with caplog.at_level(logging.WARNING):
        n = ex.run(20)
    assert n == 5                        # cycles 0-4 ran; the NaN command was never written
    assert all(np.isfinite(w).all() for w in amp.writes)
    assert_safe_stop(ex, amp, Reason.NONFINITE_TORQUE)
    assert "NONFINITE_TORQUE" in caplog.text


@pytest.mark.parametrize("bad", [np.inf, -np.inf])
def test_infinite_torque_is_a_safe_stop(bad):
    ex, enc, amp = make(Const(lambda k: [0.0, bad, 0.0]))
    ex.run(5)
    assert_safe_stop(ex, amp, Reason.NONFINITE_TORQUE)


def test_torque_limit_clamps_and_counts(fast, caplog):
    c = Const(lambda k: [50.0, -500.0, 10.0])
    ex, enc, amp = make(c, fast=fast, tau_max=(100.0, 200.0, 300.0))
    with caplog.at_level(logging.WARNING):
        ex.run(10)
    assert ex.stopped_reason is None
    np.testing.assert_array_equal(amp.writes[-1], [50.0, -200.0, 10.0])
    np.testing.assert_array_equal(ex.tau_raw, [50.0, -500.0, 10.0])
    assert ex.safety.counts[Reason.TORQUE_LIMIT] == 10
    assert caplog.text.count("TORQUE_LIMIT") == 1      # one event per episode, counted per cycle


def test_torque_rate_limit_like_limitrate(fast):
    c = Const(lambda k: [0.0, 100.0 if k >= 2 else 0.0, -30.0])
    rate = 1000.0                                         # N m/s -> 5 N m per cycle
    ex, enc, amp = make(c, fast=fast, tau_rate_max=(rate,) * 3)
    ex.run(30)
    w = np.array(amp.writes)
    d = np.diff(np.vstack([np.zeros(3), w]), axis=0)
    assert np.abs(d).max() <= rate * T + 1e-12
    np.testing.assert_allclose(w[2:8, 1], 5.0 * np.arange(1, 7))   # ramps at 5 N m per cycle
    assert w[-1, 1] == 100.0 and w[-1, 2] == -30.0                  # then reaches the command
    assert ex.safety.counts[Reason.TORQUE_RATE] == 21    # cycles 0-20 (the last step is exact)


def test_position_limit_is_a_safe_stop(fast):
    enc = FakeEncoder()
    c = Const(lambda k: [0.0, 0.0, 0.0])
    ex, enc, amp = make(c, enc=enc, fast=fast, q_min=(-1, -1, -2), q_max=(1, 1, 2))
    ex.start()
    for _ in range(3):
        assert ex.step()
    enc.q[1] = 1.2
    assert not ex.step()
    assert_safe_stop(ex, amp, Reason.POSITION_LIMIT)
    assert "q = [0.1, 1.2, -1.0]" in ex.stopped_reason
    assert c.calls == 3                 # the controller did not run on the violating sample


def test_velocity_limit_is_a_safe_stop(fast):
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), fast=fast, qd_max=(2.0, 2.0, 2.0))
    ex.start()
    ex.step()
    enc.qd[2] = -2.5
    assert not ex.step()
    assert_safe_stop(ex, amp, Reason.VELOCITY_LIMIT)


# -- sensor freshness ------------------------------------------------------------------------------

@pytest.mark.parametrize("hold", [0, 1, 3])
def test_stale_encoder_is_held_then_stopped(fast, hold, caplog):
    frozen = {"on": False, "seq": 0}

    def seq_fn(k):
        if not frozen["on"]:
            frozen["seq"] = k
        return frozen["seq"]

    enc = FakeEncoder(seq_fn=seq_fn)
    c = Const(lambda k: [float(k), 0.0, 0.0])
    ex, enc, amp = make(c, enc=enc, fast=fast, stale_hold=hold)
    ex.start()
    for _ in range(4):
        assert ex.step()
    frozen["on"] = True
    calls = c.calls
    last = amp.writes[-1].copy()
    with caplog.at_level(logging.WARNING):
        for _ in range(hold):
            assert ex.step()                       # held: last command re-sent
            np.testing.assert_array_equal(amp.writes[-1], last)
        assert c.calls == calls                    # controller not run on stale data
        assert not ex.step()                       # hold + 1: safe stop
    assert_safe_stop(ex, amp, Reason.SENSOR_STALE)
    assert ex.safety.counts[Reason.SENSOR_STALE] == hold + 1
    assert f"for {hold + 1} cycles" in ex.stopped_reason
    assert "SENSOR_STALE" in caplog.text


def test_stale_then_fresh_resumes(fast):
    seqs = iter([1, 2, 3, 3, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12])
    enc = FakeEncoder(seq_fn=lambda k: next(seqs))
    c = Const(lambda k: [1.0, 1.0, 1.0])
    ex, enc, amp = make(c, enc=enc, fast=fast, stale_hold=2)
    ex.run(12)
    assert ex.stopped_reason is None
    assert ex.safety.counts[Reason.SENSOR_STALE] == 2
    assert c.calls == 10


def test_missing_sample_is_held_then_stopped(fast):
    enc = FakeEncoder(seq_fn=lambda k: -1)
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), enc=enc, fast=fast, stale_hold=2)
    assert ex.run(10) == 2
    assert_safe_stop(ex, amp, Reason.SENSOR_MISSING)


def test_nonfinite_sample_is_a_safe_stop(fast):
    c = Const(lambda k: [0.0] * 3)
    ex, enc, amp = make(c, fast=fast, stale_hold=3)
    ex.start()
    ex.step()
    enc.q[0] = np.nan
    assert not ex.step()                      # invalid, not late: no hold
    assert_safe_stop(ex, amp, Reason.SENSOR_NONFINITE)
    assert c.calls == 1


def test_transport_error_in_a_read_is_a_bus_error_stop(fast):
    """Encoder.bus_errors moved during a cycle's read (a garbled frame, a wedged parser, a lost
    connection): BUS_ERROR safe stop on that cycle, the controller not run on its data, not
    re-armed even with resume on; errors before the loop started are history."""
    class TransportEncoder(FakeEncoder):
        def __init__(self):
            super().__init__()
            self.bus_errors = 2                  # before the loop: not this run's
            self.fail_at = None

        def read(self, q_out, qd_out):
            seq = super().read(q_out, qd_out)
            if self.k == self.fail_at:
                self.bus_errors += 1             # e.g. SocketcandBus.on_error during the read
            return seq

    enc = TransportEncoder()
    c = Const(lambda k: [1.0, 1.0, 1.0])
    ex, enc, amp = make(c, enc=enc, fast=fast, resume=True)
    ex.start()
    for _ in range(5):
        assert ex.step()
    enc.fail_at = enc.k + 1
    calls = c.calls
    assert not ex.step()
    assert c.calls == calls                      # its data never reached the controller
    assert ex.stopped_reason.startswith("BUS_ERROR: 1 transport error(s) in the read of cycle 5")
    assert_safe_stop(ex, amp, Reason.BUS_ERROR)
    assert not ex.recovering and ex.recoveries == []
    assert S.ACTIONS[Reason.BUS_ERROR] == "safe stop" and Reason.BUS_ERROR not in S.REARMABLE
    assert int(Reason.BUS_ERROR) == 25


def test_memory_drivers_have_no_transport_errors():
    from drivers.memory import memory_hardware

    hw = memory_hardware(Plant(true_robot(), T))
    assert hw.encoder.bus_errors == 0 and S.bus_error_source(hw.encoder) is None


def test_old_sample_by_timestamp_is_stale(fast):
    enc = FakeEncoder()
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), enc=enc, fast=fast, stale_hold=0,
                        max_sample_age=0.004)
    ex.start()
    enc.stamp = ex.clock.now()             # fresh
    assert ex.step()
    enc.stamp = ex.clock.now() - 0.010     # 10 ms old, sequence still advancing
    assert not ex.step()
    assert_safe_stop(ex, amp, Reason.SENSOR_STALE)


def test_stale_force_sensor_is_held_then_stopped(fast):
    class FS(ForceSensor):
        def __init__(self):
            self.seq = 0
            self.frozen = False

        def read(self, out):
            out[:] = [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]
            if not self.frozen:
                self.seq += 1
            return self.seq

    fs = FS()
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), fast=fast, fs=fs, stale_hold=1)
    ex.start()
    assert ex.step() and ex.step()
    np.testing.assert_array_equal(ex.meas.wrench[:3], [1.0, 2.0, 3.0])   # read every cycle
    fs.frozen = True
    assert ex.step()
    assert not ex.step()
    assert_safe_stop(ex, amp, Reason.FORCE_STALE)


# -- NN divergence guard ---------------------------------------------------------------------------

def nn_loop(name="rct2-pos", fast=True, **cfg):
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    from drivers.memory import memory_hardware as loopback_hardware

    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset("high"), T)
    ex = Executive(c, loopback_hardware(plant, step_plant=True), tb, StepClock(),
                   safety=SafetyConfig(**cfg), fast=fast,
                   telemetry=Telemetry.for_controller(c, 1024))
    return ex, c


@pytest.mark.parametrize("inject,kind,out_bound", [
    ("weights_nan", "is NaN/Inf", 10.0),          # NaN weights: the output is NaN as well
    ("weights_big", "weight norm", math.inf),     # the norm bound alone
    ("output_big", "output beyond", 10.0)])
def test_nn_divergence_drops_to_the_base_controller(fast, inject, kind, out_bound, caplog):
    ex, c = nn_loop(fast=fast, nn_guard=True, nn_output_bound=out_bound, nn_weight_bound=100.0)
    ex.start()
    for _ in range(20):
        assert ex.step()
    assert ex.active is c
    if inject == "weights_nan":
        c.net.state.theta[3] = np.nan
    elif inject == "weights_big":
        c.net.state.theta[:] = 50.0
    else:
        c.net.state.b2[:] = 20.0          # output bias: |phi| = 20 > 10
    with caplog.at_level(logging.WARNING):
        for _ in range(30):
            assert ex.step()
        ex.safety.log_events()
    assert ex.stopped_reason is None               # not a stop: a fallback
    assert ex.active is ex.fallback and ex.fallback.name == "pd"
    assert ex.safety.counts[Reason.NN_DIVERGED] == 1
    assert "NN_DIVERGED" in ex.safety.fallback_reason
    assert "NN_DIVERGED" in caplog.text and kind in caplog.text
    # from then on the command is the PD base law on the plain reference
    tau = np.zeros(3)
    ctl.make("pd", c.model, c.gains, T).update(0, T, ex.meas, ex.ref, tau)
    np.testing.assert_allclose(ex.tau_raw, tau, rtol=0, atol=0)


def test_nn_guard_off_by_default_in_simulation():
    ex, c = nn_loop()
    assert not ex._nn_armed and ex.fallback is None


def test_nn_guard_is_armed_for_generic_schemes_and_ct_base():
    ex, c = nn_loop("nn-fb", nn_guard=True)
    assert ex._nn_armed and ex.fallback.name == "ct"


# -- bookkeeping -----------------------------------------------------------------------------------

def test_reason_codes_in_kernels_match_the_enum():
    """The kernels use plain-int copies of the reason codes (numba types IntEnum members apart):
    check each against Reason, and each kernel's reaction."""
    for r in Reason:
        name = "_R_" + r.name
        if hasattr(S, name):
            assert getattr(S, name) == int(r), name
    lim = np.array([[-1.0] * 3, [1.0] * 3, [2.0] * 3, [10.0] * 3, [1.0] * 3])
    layer = SafetyLayer(SafetyConfig(stale_hold=0, max_sample_age=0.001, force_frozen_frames=1,
                                     encoder_jump_margin=0.0,
                                     force_status_mask=S.FT_STATUS_INVALID, force_max=100.0),
                        T)

    def inputs(q=(0, 0, 0), qd=(0, 0, 0), seq=5, last=4, fseq=-2, age=-1.0, q_last=None,
               w=None, fstat=0):
        layer.reset()
        st = layer.st
        S._remember(st, last)
        st[S._LAST_FSEQ] = 3
        st[S._JUMP_RATE:S._JUMP_RATE + 3] = 0.01
        if q_last is not None:
            st[S._ENC_HAVE], st[S._Q_LAST:S._Q_LAST + 3] = 1.0, q_last
        if w is not None:
            st[S._W_LAST:S._W_LAST + 6] = w
        a = check_inputs_kernel(np.array(q, float), np.array(qd, float),
                                np.zeros(6) if w is None else np.array(w, float), lim, st,
                                seq, fseq, age, fstat)
        return a, int(st[S._FLAGS]), int(st[S._STOP])

    assert inputs() == (0, 0, 0)
    assert inputs(q=(0, 2, 0))[1:] == (1 << Reason.POSITION_LIMIT, Reason.POSITION_LIMIT)
    assert inputs(qd=(3, 0, 0))[1:] == (1 << Reason.VELOCITY_LIMIT, Reason.VELOCITY_LIMIT)
    assert inputs(seq=4)[1:] == (1 << Reason.SENSOR_STALE, Reason.SENSOR_STALE)
    assert inputs(seq=-1)[1:] == (1 << Reason.SENSOR_MISSING, Reason.SENSOR_MISSING)
    assert inputs(q=(np.nan, 0, 0))[1:] == (1 << Reason.SENSOR_NONFINITE, Reason.SENSOR_NONFINITE)
    assert inputs(age=0.01)[1] == 1 << Reason.SENSOR_STALE
    assert inputs(fseq=3)[1:] == (1 << Reason.FORCE_STALE, Reason.FORCE_STALE)
    assert inputs(q=(0.05, 0, 0), q_last=(0, 0, 0))[1:] == (1 << Reason.ENCODER_JUMP,
                                                             Reason.ENCODER_JUMP)
    assert inputs(q=(0.005, 0, 0), q_last=(0, 0, 0)) == (0, 0, 0)
    assert inputs(fseq=4, w=[1.0] * 6)[1:] == (1 << Reason.FORCE_FROZEN, Reason.FORCE_FROZEN)
    assert inputs(fseq=4, fstat=0x20)[1:] == (1 << Reason.FORCE_INVALID, Reason.FORCE_INVALID)
    assert inputs(fseq=4, w=[0, 0, 150.0, 0, 0, 0])[1] == 1 << Reason.FORCE_INVALID
    st = np.zeros(S._ST_SIZE)
    st[S._FE_MAX:S._FE_MAX + 3] = np.inf
    out, z = np.zeros(3), np.zeros(3)
    assert filter_kernel(np.array([np.nan, 0, 0]), lim, st, out, z, z) == 1
    assert int(st[S._FLAGS]) == 1 << Reason.NONFINITE_TORQUE
    assert int(st[S._STOP]) == Reason.NONFINITE_TORQUE
    st[S._FLAGS] = 0
    filter_kernel(np.array([20.0, 0, 0]), lim, st, out, z, z)
    assert int(st[S._FLAGS]) == (1 << Reason.TORQUE_LIMIT) | (1 << Reason.TORQUE_RATE)
    st[S._FLAGS] = 0
    st[S._FE_MAX:S._FE_MAX + 3] = 0.5
    assert filter_kernel(np.zeros(3), lim, st, out, z, np.array([0.0, 0.6, 0.0])) == 1
    assert int(st[S._STOP]) == Reason.FOLLOWING_ERROR and int(st[S._DET_JOINT]) == 1
    phi, th = np.zeros(3, np.float32), np.zeros(5, np.float32)
    assert nn_check(phi, th, 1.0, 1.0) == 0
    phi[0] = np.nan
    assert nn_check(phi, th, 1.0, 1.0) == 1
    counts = np.zeros(N_REASONS, np.int64)
    ev, evc = np.zeros((4, 4)), np.zeros(3, np.int64)
    st[:] = 0
    mark_kernel(st, ev, evc, 7.0, int(Reason.NN_DIVERGED), 0.0, 2.0)
    flags = end_cycle_kernel(st, counts, ev, evc, 7.0)
    assert int(flags) == 1 << Reason.NN_DIVERGED and counts[Reason.NN_DIVERGED] == 1
    assert evc[0] == 1 and list(ev[0]) == [7.0, Reason.NN_DIVERGED, 0.0, 2.0]


def test_state_layout_is_one_table():
    """Every slot constant is the offset the table gives; the slots tile the vector exactly."""
    off = 0
    names = set()
    for name, n, doc in S.STATE_LAYOUT:
        assert n >= 1 and doc and name not in names
        names.add(name)
        off += n
    assert off == S._ST_SIZE
    layer = SafetyLayer(SafetyConfig(), T)
    st = layer.state()
    assert list(st) == [n for n, _, _ in S.STATE_LAYOUT]
    assert st["period"] == T and st["seq_hist"] == [-1.0] * S.SEQ_HISTORY


def test_ft_status_mask_matches_the_protocol():
    from drivers import ft_protocol as ftp

    assert S.FT_STATUS_INVALID == (ftp.STATUS_SATURATED | ftp.STATUS_OVERTEMPERATURE
                                   | ftp.STATUS_SUPPLY_FAULT)


def test_flags_go_into_telemetry_and_events_are_queued_not_logged_in_the_loop(caplog):
    tel = Telemetry(0, 64)
    c = Const(lambda k: [500.0, 0.0, 0.0])
    ex, enc, amp = make(c, telemetry=tel, tau_max=(100.0,) * 3)
    ex.start()
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            ex.step()
        assert "TORQUE_LIMIT" not in caplog.text     # the loop only queues
        assert len(ex.safety.events) == 1
        ex.safety.log_events()
        assert "cycle 0: TORQUE_LIMIT: clamp" in caplog.text
    rows = np.zeros((8, tel.width))
    n = tel.ring.drain(rows)
    flags = rows[:n, tel.columns.index("safety_flags")]
    assert n == 5 and all(int(f) == 1 << Reason.TORQUE_LIMIT for f in flags)


def test_event_queue_overflow_is_counted_never_blocks():
    layer = SafetyLayer(SafetyConfig(), T, event_capacity=4)
    for k in range(10):
        layer.mark(float(k), int(Reason.DEADLINE_MISSED), 1.0, 0.0)
        layer.end_cycle(float(k))
    assert len(layer.events) == 4 and layer.events.dropped == 6
    assert layer.counts[Reason.DEADLINE_MISSED] == 10
    assert layer.summary()["events_dropped"] == 6


@pytest.mark.parametrize("kw,field", [
    (dict(tau_max=(0, 1, 1)), "tau_max"), (dict(qd_max=-1), "qd_max"),
    (dict(q_min=(0, 0, 0), q_max=(0, 1, 1)), "q_min"), (dict(stale_hold=-1), "stale_hold"),
    (dict(stale_hold=1.5), "stale_hold"), (dict(max_sample_age=0), "max_sample_age"),
    (dict(watchdog_cycles=0), "watchdog_cycles"), (dict(nn_output_bound=0), "nn_output_bound"),
    (dict(tau_rate_max=(1, np.nan, 1)), "tau_rate_max")])
def test_bad_config_is_a_named_error(kw, field):
    with pytest.raises(ConfigError) as e:
        SafetyConfig(**kw)
    assert e.value.field == field


def test_deployment_preset_lets_the_thesis_circle_run():
    """The deployment limits do not trip on the thesis's circle with TDC (the fast path)."""
    from drivers.memory import memory_hardware as loopback_hardware

    tb = trajectories.make("circle").table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("tdc", RobotModel(nominal()), ctl.gains_preset("ch4"), T)
    ex = Executive(c, loopback_hardware(plant, step_plant=True), tb, StepClock(),
                   safety=SafetyConfig.deployment(watchdog_timeout=None))
    ex.run(tb.n)
    assert ex.stopped_reason is None
    assert set(ex.safety.summary()["counts"]) <= {"TORQUE_RATE"}   # the first cycles ramp
