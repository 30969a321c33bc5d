"""The executive: absolute deadlines, overrun skip-ahead, watchdog, real-time setup, paths."""
from __future__ import annotations

import logging
import os
import threading
import time

import numpy as np
import pytest

from drivers.base import Amplifier, Encoder, Hardware
from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers.base import Controller
from firmware_py.errors import ConfigError
from firmware_py.executive import Clock, Executive, Recorder
from firmware_py.model import RobotModel, nominal, true_robot
from firmware_py.rt import ptr
from drivers.memory import memory_hardware as loopback_hardware
from firmware_py.rt.realtime import (RealtimeClock, RealtimeConfig, RealtimeError,
                                     RealtimeSession, parse_cpus)
from firmware_py.safety import Reason, SafetyConfig
from firmware_py.telemetry import Telemetry
from hil.plant import Plant
from lab.simulate import LockstepClock

T = 0.005


class FakeClock(Clock):
    """Simulated wall clock: time passes only when the test says so (``work`` per update) or
    by sleeping; records every sleep target."""

    def __init__(self, t0=100.0):
        self.t = t0
        self.sleeps = []

    def now(self):
        return self.t

    def sleep_until(self, t):
        self.sleeps.append(t)
        if t > self.t:
            self.t = t


class Busy(Controller):
    """Zero torque; cycle ``k`` costs ``cost(k)`` seconds of the fake clock."""

    name = "busy"

    def __init__(self, clock, cost):
        super().__init__(RobotModel(nominal()), ctl.gains_preset("ch4"), T)
        self.clock, self.cost, self.calls, self.times = clock, cost, 0, []

    def update(self, t, period, meas, ref, tau_out):
        self.times.append((t, period))
        self.clock.t += self.cost(self.calls)
        self.calls += 1
        tau_out[:] = 0.0


def loop(cost, fast=True, telemetry=None, **cfg):
    tb = trajectories.make("circle").table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    clock = FakeClock()
    c = Busy(clock, cost)
    ex = Executive(c, loopback_hardware(plant), tb, clock, safety=SafetyConfig(**cfg),
                   fast=fast, telemetry=telemetry)
    return ex, clock, c


@pytest.fixture(params=[True, False], ids=["fast", "reference"])
def fast(request):
    if request.param and not ptr.AVAILABLE:
        pytest.skip("compiled kernels unavailable")
    return request.param


def test_deadlines_are_absolute_no_drift(fast):
    ex, clock, c = loop(lambda k: 0.0013, fast)      # 1.3 ms of work every cycle
    ex.run(1000)
    t0 = ex.t0
    assert clock.sleeps == [t0 + (k + 1) * T for k in range(1000)]   # t0 + k T exactly
    assert ex.missed == 0 and ex.cycles == 1000


def test_overrun_skips_ahead_counts_and_logs_never_bursts(fast, caplog):
    # cycle 10 takes 3.5 periods: deadlines 11, 12, 13 are missed; the next cycle is 14
    ex, clock, c = loop(lambda k: 3.5 * T if k == 10 else 0.001, fast,
                        telemetry=Telemetry(0, 256))
    with caplog.at_level(logging.WARNING):
        ex.run(20)
    ts = [t for t, _ in c.times]
    assert ts[:11] == [k * T for k in range(11)]
    assert ts[11] == 14 * T                          # skipped ahead, not 11, 12, 13 in a burst
    assert c.times[11][1] == 4 * T                   # the controller is told the elapsed period
    assert ex.missed == 3 and ex.summary()["overruns"] == 1 and ex.k == 23
    assert ex.safety.counts[Reason.DEADLINE_MISSED] == 1
    assert "DEADLINE_MISSED" in caplog.text and "missed 3 cycle(s)" in caplog.text
    # every sleep target is in the future when it is set (no catch-up)
    t0 = ex.t0
    assert clock.sleeps[10] == t0 + 14 * T
    assert all(b - a >= T - 1e-9 for a, b in zip(clock.sleeps, clock.sleeps[1:]))
    rows = np.zeros((64, ex.telemetry.width))
    n = ex.telemetry.ring.drain(rows)
    t = rows[:n, 0]
    assert n == 20 and np.all(np.diff(t) > 0)        # telemetry time strictly increasing
    missed = rows[:n, ex.telemetry.columns.index("missed")]
    assert missed[10] == 3 and missed.sum() == 3


def test_overrun_by_an_exact_multiple_lands_after_now(fast):
    ex, clock, c = loop(lambda k: 2 * T if k == 3 else 0.0, fast)
    ex.run(6)
    assert all(s > 0 for s in np.diff(clock.sleeps))
    assert ex.missed >= 1


def test_watchdog_cycle_counts_then_stops(fast):
    ex, clock, c = loop(lambda k: 0.7 * T if 5 <= k else 0.0001, fast,
                        watchdog_budget=0.5 * T, watchdog_cycles=3)
    ex.run(50)
    assert ex.stopped_reason.startswith("WATCHDOG_CYCLE")
    assert ex.safety.counts[Reason.WATCHDOG_CYCLE] >= 3
    assert ex.cycles == 8


def test_watchdog_thread_stops_a_hung_loop():
    """The encoder read hangs (GIL released): the watchdog thread commands zero torque + brake
    from its own thread and the loop ends with WATCHDOG_TIMEOUT."""

    class HangingEncoder(Encoder):
        def __init__(self):
            self.k = 0

        def read(self, q, qd):
            self.k += 1
            if self.k == 6:
                time.sleep(0.4)
            return self.k

    class Amp(Amplifier):
        def __init__(self):
            self.log = []

        def write(self, tau):
            self.log.append(("write", threading.current_thread().name, np.array(tau)))

        def brake(self):
            self.log.append(("brake", threading.current_thread().name, None))

    amp = Amp()
    tb = trajectories.make("circle").table(T)
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("ch4"), T)
    ex = Executive(c, Hardware(HangingEncoder(), amp), tb, RealtimeClock("sleep"),
                   safety=SafetyConfig(watchdog_timeout=0.05))
    t0 = time.perf_counter()
    ex.run(100)
    assert time.perf_counter() - t0 < 2.0
    assert ex.stopped_reason.startswith("WATCHDOG_TIMEOUT")
    wd = [e for e in amp.log if e[1] == "executive-watchdog"]
    assert [e[0] for e in wd] == ["write", "brake"] and not wd[0][2].any()
    assert ex.safety.counts[Reason.WATCHDOG_TIMEOUT] == 1


def test_request_stop_from_another_thread():
    tb = trajectories.make("circle").table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("ch4"), T)
    ex = Executive(c, loopback_hardware(plant), tb, RealtimeClock("sleep"))
    threading.Timer(0.05, ex.request_stop).start()
    ex.run(10_000)
    assert ex.stopped_reason.startswith("STOP_REQUESTED") and ex.hw.amplifier.braked
    assert ex.cycles < 1000


@pytest.mark.parametrize("name", ["pd", "tdc", "craig", "rct1", "fel1", "ishiguro"])
def test_fast_and_reference_paths_agree(name):
    """Same torques, telemetry records (timing columns aside), recorder rows and counts."""
    if not ptr.AVAILABLE:
        pytest.skip("compiled kernels unavailable")
    out = []
    for fast in (True, False):
        tb = trajectories.make("circle", chapter=ctl.CONTROLLERS[name][1]).table(T)
        plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
        c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset("high"), T)
        if hasattr(c, "eta"):
            c.eta = min(c.eta, 1e-4)
        tel = Telemetry.for_controller(c, 2 * tb.n)
        rec = Recorder(tb.n)
        ex = Executive(c, hw := loopback_hardware(plant), tb, LockstepClock(plant), rec,
                       telemetry=tel, fast=fast,
                       safety=SafetyConfig(tau_max=(300.0,) * 3, tau_rate_max=(3e4,) * 3))
        ex.run(tb.n)
        rows = np.zeros((2 * tb.n, tel.width))
        n = tel.ring.drain(rows)
        keep = [i for i, col in enumerate(tel.columns) if not col.endswith("_us")]
        out.append((rows[:n][:, keep], rec.tau[:rec.n].copy(), ex.safety.counts.copy(),
                    ex.stopped_reason))
    (a, ta, ca, sa), (b, tb_, cb, sb) = out
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ta, tb_)
    np.testing.assert_array_equal(ca, cb)
    assert sa == sb


def test_simulation_uses_the_same_executive_with_the_lockstep_clock():
    from lab.simulate import simulate

    r = simulate("tdc", "circle", cycles=1)
    assert "safe_stop" not in r and r["cycles"][0]["E_p"] < 0.1


def test_summary_has_the_run_report():
    tb = trajectories.make("circle").table(0.001)
    plant = Plant(true_robot(), 0.001, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("ch4"), 0.001)
    ex = Executive(c, loopback_hardware(plant, step_plant=True), tb, RealtimeClock("spin", 2e-4),
                   realtime=RealtimeConfig(priority=None, mlock=False, gc_freeze=True))
    ex.run(200)
    s = ex.summary()
    assert s["cycles"] + s["missed"] >= 200 - 1
    for key in ("latency_us", "phase_us", "loop_cpu_pct", "safety", "realtime", "path"):
        assert key in s
    assert set(s["phase_us"]) == {"read", "update", "write", "cycle"}
    assert {"median", "p99", "p999", "max"} <= set(s["latency_us"])
    assert s["realtime"]["gc_freeze"]["applied"]
    # wall-clock pacing: sleep_until never returns early
    for pacing in ("sleep", "spin"):
        clk = RealtimeClock(pacing, 3e-4)
        for _ in range(20):
            t = clk.now() + 1e-3
            clk.sleep_until(t)
            assert clk.now() >= t



def test_realtime_clock_keeps_the_loop_statistics():
    """The one RealtimeClock (the HIL harness's too): response time from each release to the
    next sleep_until, wake-up lateness, overruns (a deadline already past: no sleep), the hook
    once per cycle before sleeping; at most ``stats`` cycles kept, none without it."""
    calls = []
    clk = RealtimeClock("spin", 2e-4, stats=4, hook=lambda: calls.append(1))
    clk.begin()
    for _ in range(3):
        clk.sleep_until(clk.now() + 1e-3)
    clk.sleep_until(clk.now() - 1.0)                 # already past: an overrun
    for _ in range(3):
        clk.sleep_until(clk.now() + 5e-4)            # beyond capacity: not recorded
    assert len(calls) == 7 and clk.overruns == 1
    assert clk.n == 4 and clk.nw == 4
    assert np.all(clk.wake[:4] >= 0.0) and np.all(clk.resp[:4] >= 0.0)
    s = clk.summary()
    assert s["overruns"] == 1 and s["latency_us"]["n"] == 4 and s["wake_us"]["n"] == 4
    assert s["wake_us"]["max"] < 1e6
    plain = RealtimeClock("sleep")
    plain.sleep_until(plain.now() + 1e-4)
    assert plain.n == 0 and plain.summary()["latency_us"] == {"n": 0}


def test_one_place_sets_scheduling_affinity_and_memory_locking():
    """Only firmware_py/rt/realtime.py calls the OS for SCHED_FIFO, affinity and mlockall."""
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1]
    pat = re.compile(r"os\.sched_setscheduler|os\.sched_setaffinity|\.mlockall\(")
    found = sorted(str(p.relative_to(root)) for d in ("firmware_py", "drivers", "hil", "calibration",
                                                      "lab", "nnctl")
                   for p in (root / d).rglob("*.py") if pat.search(p.read_text()))
    assert found == ["firmware_py/rt/realtime.py"]


# -- real-time setup -------------------------------------------------------------------------------

def _policy():
    return os.sched_getscheduler(0), os.sched_getaffinity(0)


def test_realtime_session_applies_and_restores():
    before = _policy()
    cpu = max(os.sched_getaffinity(0))
    with RealtimeSession(RealtimeConfig(priority=10, cpus=(cpu,), mlock=False)) as s:
        rep = s.report
        for k in ("sched_fifo", "cpu_affinity", "gc_freeze", "switch_interval"):
            assert k in rep
        if rep["sched_fifo"]["applied"]:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        if rep["cpu_affinity"]["applied"]:
            assert os.sched_getaffinity(0) == {cpu}
    assert _policy() == before


def test_refused_setting_is_a_warning_or_an_error_with_require(caplog, monkeypatch):
    import firmware_py.rt.realtime as rtm

    def refuse(*a, **k):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rtm.os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING):
        with RealtimeSession(RealtimeConfig(priority=50, mlock=False)) as s:
            assert s.refused == ["sched_fifo"]
            assert not s.report["sched_fifo"]["applied"]
    assert "real-time setting refused: sched_fifo" in caplog.text
    assert "Operation not permitted" in caplog.text
    with pytest.raises(RealtimeError) as e:
        RealtimeSession(RealtimeConfig(priority=50, mlock=False, require=True)).apply()
    assert isinstance(e.value, ConfigError) and e.value.field == "sched_fifo"


def test_refused_mlockall_is_reported(monkeypatch):
    import firmware_py.rt.realtime as rtm

    class FakeLibc:
        def mlockall(self, flags):
            return -1

        def prctl(self, *a):
            return 0

    monkeypatch.setattr(rtm, "_libc", lambda: FakeLibc())
    monkeypatch.setattr(rtm.ctypes, "get_errno", lambda: 12)
    s = RealtimeSession(RealtimeConfig(priority=None, mlock=True))
    s.apply()
    s.restore()
    assert s.refused == ["mlockall"] and "memlock" in s.report["mlockall"]["detail"]


def test_realtime_config_validation():
    for kw, field in ((dict(priority=0), "priority"), (dict(priority=100), "priority"),
                      (dict(cpus=(-1,)), "cpus"), (dict(switch_interval=2.0), "switch_interval")):
        with pytest.raises(ConfigError) as e:
            RealtimeConfig(**kw)
        assert e.value.field == field
    assert parse_cpus("0,2-3") == (0, 2, 3) and parse_cpus("") is None
    with pytest.raises(ConfigError):
        parse_cpus("x")
    with pytest.raises(ConfigError):
        RealtimeClock("busy")


def test_nnctl_bench_json_shape():
    """Smoke test of the benchmark command (shape only: no speed assertion)."""
    import json
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "nnctl", "bench", "--json",
                        "--controllers", "pd,rct1", "--steps", "200", "--alloc-steps", "20",
                        "--rates", "1000,200", "--duration", "0.1", "--no-rt",
                        "--telemetry", "ring"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for name in ("pd", "rct1"):
        assert {"median_us", "p99_us", "p999_us", "allocs_per_step"} <= set(out["controllers"][name])
    assert out["controllers"]["rct1"]["allocs_per_step"] == 0
    for rate in ("1000", "200"):
        loop = out["loop"][rate]
        assert {"missed", "cycles", "latency_us", "cpu_pct"} <= set(loop)
        assert set(loop["latency_us"]) == {"median", "p99", "p999", "max"}
    assert out["plant"]["realtime_factor"] > 0 and "load" in out
    bad = subprocess.run([sys.executable, "-m", "nnctl", "bench", "--rates", "0"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "error: rates:" in bad.stderr
