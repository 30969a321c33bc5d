"""Feedback plausibility, limits of every run, F/T validity (issue 16 items 1, 2, 3, 5).

Driver level: in-memory encoders / force sensors feed the real executive (fast and reference
paths); the wire-level freeze and replay of TPDO frames run in lockstep HIL in
tests/test_faults.py (kinds can_frozen, can_replay).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import Amplifier, Encoder, ForceSensor, Hardware
from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers.base import Controller
from firmware_py.executive import Executive
from firmware_py.rt.clock import DeadlineClock as StepClock   # each sleep jumps to its deadline
from firmware_py.limits import PUMA560
from firmware_py.model import RobotModel, nominal
from firmware_py.safety import (REARMABLE, Reason, SafetyConfig, force_status_source,
                                run_safety, with_drive_limits)

T = 0.005


class Zero(Controller):
    name = "zero"

    def __init__(self):
        super().__init__(RobotModel(nominal()), ctl.gains_preset("ch4"), T)
        self.calls = 0

    def update(self, t, period, meas, ref, tau_out):
        tau_out[:] = 0.0
        self.calls += 1


class MovingEncoder(Encoder):
    """q integrates a constant qd exactly (a consistent encoder); ``mode`` changes what it sends:
    'live', 'frozen' (repeats the last sample, sequence advancing), 'replay' (the sample of
    ``age`` reads ago), 'seq_replay' (live data under sequence numbers already delivered)."""

    def __init__(self, q0=(0.1, 0.5, -1.0), qd=(0.6, 0.0, -0.3)):
        self.q = np.array(q0, float)
        self.qd = np.array(qd, float)
        self.mode, self.age, self.k = "live", 10, 0
        self.hist = []
        self.seqs = []
        self.last = None
        self.stamp = None

    def read(self, q_out, qd_out):
        self.k += 1
        live = (self.q + self.qd * T * self.k, self.qd.copy())
        self.hist.append(live)
        if self.mode == "frozen" and self.last is not None:
            q, qd = self.last
        elif self.mode == "replay":
            q, qd = self.hist[-1 - self.age]
        else:
            q, qd = live
        self.last = (q, qd)
        np.copyto(q_out, q)
        np.copyto(qd_out, qd)
        if self.mode == "seq_replay":          # the last 4 sequences delivered, again and again
            return self.seqs[-1 - self.k % 4]
        self.seqs.append(self.k & 0xFFFF)
        return self.seqs[-1]


class Amp(Amplifier):
    def __init__(self):
        self.writes, self.braked, self.enables = [], False, 0

    def write(self, tau):
        self.writes.append(np.array(tau))

    def brake(self):
        self.braked = True

    def enable(self):
        self.enables += 1


def table_along(enc, n=400):
    """A reference that follows the moving encoder exactly (no following error): row k is what
    the encoder reads at its (k+1)-th read, the read of cycle k."""
    k = np.arange(n)[:, None]
    q = enc.q + enc.qd * T * (k + 1)
    qd = np.broadcast_to(enc.qd, q.shape).copy()
    return trajectories.TrajectoryTable("along", T, q, qd, np.zeros_like(q), "foh")


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def fast(request):
    return request.param


def make(enc, fast, cfg, fs=None, table=None):
    amp = Amp()
    tb = table if table is not None else table_along(enc)
    ex = Executive(Zero(), Hardware(enc, amp, fs), tb, StepClock(), safety=cfg, fast=fast)
    return ex, amp


PLAUS = dict(encoder_consistency_margin=0.02, encoder_frozen_frames=5, encoder_jump_margin=0.05,
             qd_max=(4.0,) * 3)


def test_consistent_motion_passes_and_margins_are_reported(fast):
    enc = MovingEncoder()
    ex, amp = make(enc, fast, SafetyConfig(**PLAUS))
    ex.run(300)
    assert ex.stopped_reason is None, ex.stopped_reason
    m = ex.safety.margins()
    assert max(m["consistency"]) < 1e-9          # q integrates qd exactly: no residual
    assert ex.safety.summary()["counts"] == {}


def test_frozen_encoder_is_a_named_safe_stop(fast):
    enc = MovingEncoder()
    ex, amp = make(enc, fast, SafetyConfig(**PLAUS))
    ex.start()
    for _ in range(20):
        assert ex.step()
    enc.mode = "frozen"
    n = 0
    while ex.step():
        n += 1
        assert n < 20
    assert ex.stopped_reason.startswith("ENCODER_FROZEN:"), ex.stopped_reason
    assert "joint 1" in ex.stopped_reason and "5 fresh samples" in ex.stopped_reason
    assert n == 3                  # the 5th identical read (4 repeats) is the stop
    assert amp.braked and Reason.ENCODER_FROZEN not in REARMABLE


def test_frozen_at_rest_is_not_a_fault(fast):
    """A braked arm at rest repeats its sample exactly: no velocity, no fault."""
    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    ex, _ = make(enc, fast, SafetyConfig(**PLAUS), table=trajectories.make("circle").table(T))
    ex.start()
    for _ in range(100):
        assert ex.step()
    assert ex.stopped_reason is None


def test_replayed_old_sample_is_inconsistent(fast):
    enc = MovingEncoder(qd=(1.0, 0.0, -0.3))
    ex, amp = make(enc, fast, SafetyConfig(**PLAUS))
    ex.start()
    for _ in range(30):
        assert ex.step()
    enc.mode, enc.age = "replay", 8          # 8 reads old: 0.045 rad back, under the jump rule
    assert not ex.step()
    assert ex.stopped_reason.startswith("ENCODER_INCONSISTENT:"), ex.stopped_reason
    assert ex.safety.counts[Reason.ENCODER_JUMP] == 0
    assert "replayed or re-ordered" in ex.stopped_reason


def test_an_old_sequence_number_is_stale_not_fresh(fast):
    """A sample whose sequence was already delivered (a replay) is never acted on."""
    enc = MovingEncoder()
    ex, amp = make(enc, fast, SafetyConfig(stale_hold=1))
    ex.start()
    for _ in range(10):
        assert ex.step()
    enc.mode = "seq_replay"                  # sequences already delivered
    calls = ex.controller.calls
    assert ex.step()                          # held
    assert not ex.step()                      # then a safe stop
    assert ex.controller.calls == calls
    assert ex.stopped_reason.startswith("SENSOR_STALE:") and "already seen" in ex.stopped_reason


def test_rearm_only_on_fresh_samples_never_seen_before(fast):
    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    cfg = SafetyConfig(stale_hold=0, resume=True, resume_fresh_cycles=5, resume_wait_cycles=30)
    ex, amp = make(enc, fast, cfg, table=trajectories.make("circle").table(T))
    ex.start()
    for _ in range(10):
        assert ex.step()
    enc.mode = "seq_replay"                    # only samples already seen: stop, no re-arm
    for _ in range(20):
        ex.step()
    assert ex.recovering and amp.enables == 0
    enc.mode = "live"                           # fresh again: re-armed after 5 new samples
    for _ in range(6):
        ex.step()
    assert amp.enables == 1 and not ex.recovering and ex.stopped_reason is None


def test_following_error_is_a_named_safe_stop(fast):
    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    tb = trajectories.make("circle").table(T)
    enc.q = tb.q[0].copy()
    ex, amp = make(enc, fast, SafetyConfig(following_error_max=(0.5, 0.2, 0.5)), table=tb)
    ex.start()
    assert ex.step()
    enc.q[1] += 0.25                            # joint 2 drops 0.25 rad off its reference
    while ex.step():
        pass
    assert ex.stopped_reason.startswith("FOLLOWING_ERROR: joint 2"), ex.stopped_reason
    assert amp.braked and not np.any(amp.writes[-1])


class FS(ForceSensor):
    def __init__(self):
        self.seq, self.status, self.value = 0, 0, np.array([1.0, 2.0, 3.0, 0.1, 0.0, 0.0])

    def read(self, out):
        out[:] = self.value + 1e-6 * self.seq        # moving values: never frozen
        self.seq = (self.seq + 1) & 0xFFFF
        return self.seq


class Wrapper(ForceSensor):           # e.g. a frame transform keeping the driver as ``inner``
    def __init__(self, inner):
        self.inner = inner

    def read(self, out):
        return self.inner.read(out)


@pytest.mark.parametrize("what", ["saturated", "supply", "overtemperature", "force", "moment"])
def test_ft_status_bits_and_magnitude_are_force_invalid(fast, what):
    fs = FS()
    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    cfg = run_safety(realtime=False).with_(stale_hold=1, encoder_frozen_frames=0, resume=False,
                                           following_error_max=(math.inf,) * 3)
    ex, amp = make(enc, fast, cfg, fs=Wrapper(fs), table=trajectories.make("circle").table(T))
    assert force_status_source(ex.hw.force_sensor) is fs
    ex.start()
    for _ in range(5):
        assert ex.step()
    if what == "force":
        fs.value[2] = 1500.0
    elif what == "moment":
        fs.value[4] = -150.0
    else:
        fs.status = {"saturated": 0x01, "supply": 0x20, "overtemperature": 0x02}[what]
    assert ex.step()                            # held (stale_hold = 1)
    assert not ex.step()
    assert ex.stopped_reason.startswith("FORCE_INVALID:"), ex.stopped_reason
    assert Reason.FORCE_INVALID in REARMABLE
    key = {"saturated": "saturated", "supply": "supply fault", "overtemperature":
           "overtemperature", "force": "|Fz|", "moment": "|My|"}[what]
    assert key in ex.stopped_reason


def test_ft_status_bits_not_in_the_mask_are_ignored(fast):
    fs = FS()
    fs.status = 0x08 | 0x80                       # tare active, sync sample: valid frames
    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    ex, _ = make(enc, fast, run_safety().with_(encoder_frozen_frames=0,
                                               following_error_max=(math.inf,) * 3), fs=fs,
                 table=trajectories.make("circle").table(T))
    ex.run(50)
    assert ex.stopped_reason is None


# -- limits of every run -------------------------------------------------------------------------
def test_run_safety_is_the_one_source_of_limits():
    c = run_safety()
    assert c.limited and c.tau_max == PUMA560.tau_max == (300.0, 600.0, 300.0)
    assert c.following_error_max == (1.0,) * 3 and c.watchdog_timeout is None
    assert SafetyConfig.deployment() == run_safety(realtime=True)
    r = run_safety(relaxed=True)
    assert not r.limited and r.tau_max == (math.inf,) * 3
    assert run_safety(tau_max=(250.0, 700.0, 100.0)).tau_max == (250.0, 600.0, 100.0)
    from firmware_py.config import parse_config

    cfg = parse_config('[robot]\nid = "x"\n[controller]\nname = "pd"\n')
    assert cfg.safety_config() == SafetyConfig.deployment()


def test_torque_limited_before_the_codec_from_the_drives():
    from drivers.can_drives import DriveCalibration

    class Drives:
        calibration = DriveCalibration()

    relaxed = run_safety(relaxed=True)
    assert with_drive_limits(relaxed, Drives()).tau_max == pytest.approx((3276.7, 6553.4, 3276.7))

    class WithSdo(Drives):
        max_torque = (250.0, 500.0, 250.0)       # 0x6072 x 0x6076 read at boot (h15core)

    assert with_drive_limits(run_safety(), WithSdo()).tau_max == (250.0, 500.0, 250.0)
    assert with_drive_limits(run_safety(), object()) == run_safety()


def test_peak_torque_is_what_was_sent():
    class Big(Zero):
        def update(self, t, period, meas, ref, tau_out):
            tau_out[:] = [100.0, -900.0, 50.0]

    enc = MovingEncoder(qd=(0.0, 0.0, 0.0))
    ex = Executive(Big(), Hardware(enc, Amp()), trajectories.make("circle").table(T),
                   StepClock(), safety=SafetyConfig(tau_max=(300.0, 600.0, 300.0)))
    ex.run(10)
    p = ex.safety.peak_torque()
    assert p == {"value": [100.0, 600.0, 50.0], "controller": [100.0, 900.0, 50.0],
                 "max": [300.0, 600.0, 300.0]}
