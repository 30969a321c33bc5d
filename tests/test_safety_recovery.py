"""Detection from the data alone (encoder jump, frozen force values, drive fault / lost link),
the force-control degrade to position hold, and the resume after a re-arm.

Real executive, real controllers, the plant behind loopback / in-memory drivers; each fault is
made in the driver data the executive reads.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest

from drivers.base import Hardware
from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.executive import Executive, Recorder
from firmware_py.model import RobotModel, nominal, true_robot
from drivers.memory import memory_hardware as loopback_hardware
from firmware_py.safety import REARMABLE, Reason, SafetyConfig
from hil.plant import Plant

from test_safety import Const, FakeEncoder, RecordingAmplifier, StepClock, assert_safe_stop, make

T = 0.005


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def fast(request):
    return request.param


# -- detection -------------------------------------------------------------------------------------

def test_encoder_jump_is_a_safe_stop_and_smooth_motion_is_not(fast):
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), fast=fast, qd_max=(4.0,) * 3,
                        encoder_jump_margin=0.01)
    ex.start()
    for _ in range(5):                      # 3.9 rad/s: inside qd_max T + margin per cycle
        enc.q[1] += 3.9 * T
        assert ex.step()
    enc.q[1] += 4.0 * T + 0.011             # one sample beyond the allowance
    assert not ex.step()
    assert_safe_stop(ex, amp, Reason.ENCODER_JUMP)
    assert "joint 2 moved" in ex.stopped_reason
    assert Reason.ENCODER_JUMP not in REARMABLE


def test_encoder_jump_allowance_grows_over_held_cycles(fast):
    seqs = iter([1, 2, 2, 3, 4])             # one stale cycle between 2 and 3
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), fast=fast, qd_max=(4.0,) * 3,
                        encoder_jump_margin=0.0, stale_hold=2)
    enc.seq_fn = lambda k: next(seqs)
    ex.start()                               # seq 1
    assert ex.step()                         # seq 2: baseline
    enc.q[0] += 0.015                        # stale read (seq 2): ignored
    assert ex.step()
    enc.q[0] += 0.015                        # 0.03 rad over 2 cycles <= 4 * 2 T = 0.04
    assert ex.step() and ex.stopped_reason is None


def test_frozen_force_values_with_a_running_counter(fast):
    class Stuck:
        def __init__(self):
            self.seq, self.noise = 0, True

        def read(self, out):
            self.seq = (self.seq + 1) & 0xFF
            out[:] = [1.0 + (1e-6 * self.seq if self.noise else 0.0), 0, 0, 0, 0, 0]
            return self.seq

    fs = Stuck()
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), fast=fast, fs=fs, stale_hold=1,
                        force_frozen_frames=3)
    ex.start()
    for _ in range(20):                      # values move: fresh
        assert ex.step()
    fs.noise = False
    steps = 0
    while ex.step():
        steps += 1
    # 3 repeats flag it, stale_hold 1 cycle held, the next one stops
    assert steps == 4, steps
    assert_safe_stop(ex, amp, Reason.FORCE_FROZEN)


class FaultyAmp(RecordingAmplifier):
    class Stats:
        heartbeat_timeouts = 0

    def __init__(self):
        super().__init__()
        self.faults, self.stats, self.enabled = [], self.Stats(), 0

    @property
    def fault(self):
        return self.faults[0] if self.faults else None

    def enable(self):
        self.faults.clear()
        self.enabled += 1


@pytest.mark.parametrize("what,code", [("emcy", Reason.DRIVE_FAULT),
                                       ("heartbeat", Reason.EMULATOR_LOST)])
def test_drive_fault_and_lost_link_are_safe_stops(fast, what, code):
    amp = FaultyAmp()
    ex, enc, amp = make(Const(lambda k: [1.0] * 3), amp=amp, fast=fast)
    assert ex.drive_monitor is not None
    ex.start()
    assert ex.step() and ex.step()
    if what == "emcy":
        amp.faults.append("node 1: EMCY 0x2310")
    else:
        amp.stats.heartbeat_timeouts += 1
    assert not ex.step()
    assert_safe_stop(ex, amp, code)


# -- resume after a re-arm -------------------------------------------------------------------------

class Stall:
    """The loopback encoder, with its sequence frozen for cycles [a, b) (a bus-off)."""

    def __init__(self, inner, a, b):
        self.inner, self.a, self.b, self.n, self.last = inner, a, b, 0, 0

    def read(self, q, qd):
        s = self.inner.read(q, qd)
        self.n += 1
        if self.a <= self.n < self.b:
            return self.last
        self.last = s
        return s


class BrakedAmp:
    """The loopback amplifier plus the drives' holding brake (as the emulator's: braked, the
    joints are held where they stopped); counts enable() calls (the re-arm)."""

    def __init__(self, inner, plant):
        self.inner, self.plant, self.enables, self.hold = inner, plant, 0, None

    def write(self, tau):
        self.inner.write(tau)
        if self.hold is not None:
            self.plant.q[:] = self.hold
            self.plant.qd[:] = 0.0

    def brake(self):
        self.inner.brake()
        self.hold = self.plant.q.copy()

    def enable(self):
        self.enables += 1
        self.hold = None
        self.inner.enable()


def _nn_run(n, stall, fast, **cfg):
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    lb = loopback_hardware(plant, step_plant=True)
    amp = BrakedAmp(lb.amplifier, plant)
    c = ctl.make("rct2", RobotModel(nominal()), ctl.gains_preset("high"), T, eta=1e-4)
    rec = Recorder(n + 10)
    ex = Executive(c, Hardware(Stall(lb.encoder, *stall), amp), tb, StepClock(), rec,
                   safety=SafetyConfig.deployment(watchdog_timeout=None, **cfg), fast=fast)
    return ex, c, rec, amp


def test_resume_after_a_rearmable_stop_finishes_the_run_without_a_step(fast):
    logging.disable(logging.CRITICAL)
    try:
        ex, c, rec, amp = _nn_run(600, (150, 156), fast, resume_fresh_cycles=5,
                                  resume_blend_s=0.5)
        ex.start()
        theta = {}
        steps = 0
        while steps < 600:
            was_recovering = ex.recovering
            ok = ex.step()
            steps += 1
            if ex.recovering and not was_recovering:
                theta["stop"] = c.net.state.theta.copy()
            if was_recovering and not ex.recovering:
                theta["resume"] = c.net.state.theta.copy()
            assert ok
    finally:
        logging.disable(logging.NOTSET)
    assert ex.stopped_reason is None and amp.enables == 1
    (r,) = ex.recoveries
    assert r["reason"] == "SENSOR_STALE" and r["recovered"] and r["blend_cycles"] == 100
    assert r["stop_cycle"] == 150                 # 148, 149 held (stale_hold 2), 150 stops
    assert r["resume_cycle"] == r["stop_cycle"] + r["waited_cycles"]
    np.testing.assert_array_equal(theta["stop"], theta["resume"])    # weights kept
    assert ex.safety.counts[Reason.RESUMED] == 1
    # every cycle recorded, the reference continuous through the stop and the rejoin
    n = rec.n
    k = np.rint(rec.t[:n] / T).astype(int)
    assert np.array_equal(k, np.arange(n)) and n == 600
    kr = r["resume_cycle"]
    np.testing.assert_allclose(rec.q_d[kr], rec.q[kr], atol=1e-12)  # starts where the arm is
    np.testing.assert_allclose(rec.qd_d[kr], 0.0, atol=1e-12)      # at rest
    dq = np.abs(np.diff(rec.q_d[kr:n], axis=0)).max()
    assert dq < 4.0 * T                                               # no step, < qd_max T
    end = kr + r["blend_cycles"]
    tb = ex.table
    np.testing.assert_allclose(rec.q_d[end:n], tb.q[np.arange(end, n) % tb.n])  # rejoined
    assert np.abs(rec.q[n - 1] - rec.q_d[n - 1]).max() < 0.05         # and tracking it


def test_no_resume_for_a_stop_the_table_does_not_rearm():
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), amp=FaultyAmp(), qd_max=(4.0,) * 3,
                        resume=True)
    ex.start()
    assert ex.step()
    enc.q[0] += 0.5                           # encoder jump: not REARMABLE
    assert not ex.step()
    assert not ex.recovering and ex.recoveries == [] and amp.enabled == 0
    assert not ex.step()


def test_resume_gives_up_when_data_stays_bad():
    ex, enc, amp = make(Const(lambda k: [0.0] * 3), amp=FaultyAmp(), resume=True,
                        stale_hold=0, resume_wait_cycles=10)
    enc.seq_fn = lambda k: 7                  # never a new sample
    ex.start()
    n = 0
    while ex.step():
        n += 1
    assert n == 11 and amp.enabled == 0       # cycle 0, the stop cycle, 9 waiting, gave up
    assert ex.stopped_reason.startswith("SENSOR_STALE") and "gave_up" in ex.recoveries[0]


# -- force control: degrade to position hold -------------------------------------------------------

def _force_run(monkeypatch, freeze, **kw):
    import lab.force_simulation as fsim

    made = {}

    class FreezingSensor(fsim.MemoryForceSensor):
        """The sensor's frame counter stops for reads [a, b) (the values too)."""

        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            self.n = 0
            made["fs"] = self

        def read(self, out):
            self.n += 1
            if freeze[0] <= self.n < freeze[1]:
                return self.seq
            return super().read(out)

    class Ex(fsim.Executive):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made["ex"] = self

    monkeypatch.setattr(fsim, "MemoryForceSensor", FreezingSensor)
    monkeypatch.setattr(fsim, "Executive", Ex)
    r = fsim.simulate_force("tbic", "tilted", ke=1000.0, fd=5.0, duration=4.0, **kw)
    return r, made["ex"]


def test_stale_force_degrades_to_position_hold_and_resumes(monkeypatch):
    r, ex = _force_run(monkeypatch, (300, 340))
    assert "safe_stop" not in r
    c = ex.active
    assert not c.position_hold                                   # resumed force control
    counts = ex.safety.counts
    # bad for 40 cycles: 3 held (stale_hold), then position hold until 10 fresh cycles
    assert counts[Reason.FORCE_STALE] == 40
    assert counts[Reason.POSITION_HOLD] == 40 - 3 + 10 - 1
    m = r["metrics"]
    assert m["contact_s"] < 1.5                                  # in contact when it froze
    assert m["f_ss"] == pytest.approx(m["fd_ss"], rel=0.5)      # force control again at the end


def test_force_bad_beyond_the_longer_bound_is_a_safe_stop(monkeypatch):
    r, ex = _force_run(monkeypatch, (300, 600))
    assert r["safe_stop"].startswith("FORCE_STALE:")
    assert "force_hold_max = 200" in r["safe_stop"]
    assert ex.safety.counts[Reason.POSITION_HOLD] == 200 - 3    # bad cycles 4..200 held
