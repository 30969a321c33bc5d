"""Telemetry: drop accounting (a full ring drops and counts, the loop never blocks), the writer
thread, CSV that PlotJuggler reads, MCAP, read_log round trip, nnctl plot."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.executive import Clock, Executive
from firmware_py.model import RobotModel, nominal, true_robot
from drivers.memory import memory_hardware as loopback_hardware
from firmware_py.rt.ring import RingBuffer
from firmware_py.rt.ringpush import spsc_push, spsc_push4, storage
from firmware_py.safety import SafetyConfig
from firmware_py.telemetry import (CsvSink, McapSink, Telemetry, columns, read_log,
                                   sinks_for)
from hil.plant import Plant

T = 0.005


class StepClock(Clock):
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def sleep_until(self, t):
        self.t = t


def executive(name="rct1", capacity=4096, **cfg):
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset("high"), T)
    if hasattr(c, "eta"):
        c.eta = 1e-5
    tel = Telemetry.for_controller(c, capacity)
    ex = Executive(c, loopback_hardware(plant, step_plant=True), tb, StepClock(),
                   telemetry=tel, safety=SafetyConfig(**cfg))
    return ex, tel


def test_columns_unique_time_first():
    cols = columns(3)
    assert cols[0] == "t" and len(cols) == len(set(cols))
    for c in ("q_1", "qdot_3", "q_d_2", "tau_1", "tau_raw_3", "f_e_x", "f_d_z", "nn_3",
              "t_read_us", "t_update_us", "t_write_us", "t_cycle_us", "latency_us", "missed",
              "safety_flags", "seq"):
        assert c in cols


def test_full_ring_drops_new_records_counts_them_and_never_blocks():
    ex, tel = executive(capacity=8)
    t0 = time.perf_counter()
    ex.run(20)                                   # nobody drains: 8 kept, 12 dropped
    assert ex.cycles == 20 and ex.stopped_reason is None
    assert tel.pushed == 8 and tel.dropped == 12
    assert ex.summary()["telemetry"] == {"pushed": 8, "dropped": 12}
    rows = np.zeros((16, tel.width))
    n = tel.ring.drain(rows)
    assert n == 8
    np.testing.assert_array_equal(rows[:8, 1], np.arange(8))   # the oldest kept, in order
    ex.step()                                    # room again: the next record goes in
    assert tel.pushed == 9 and tel.dropped == 12
    assert time.perf_counter() - t0 < 30


def test_slow_sink_makes_drops_not_a_slow_loop(tmp_path):
    class SlowSink:
        rows = 0

        def write(self, rows):
            time.sleep(0.05)
            self.rows += rows.shape[0]

        def close(self):
            pass

    ex, tel = executive(capacity=16)
    tel.sinks = [SlowSink()]
    tel.start_writer(tel.sinks, period=0.001)
    ex.start()
    try:
        for _ in range(2000):
            assert ex.step()
    finally:
        tel.stop_writer()
    assert tel.dropped > 0                          # the ring filled while the sink slept
    assert tel.pushed + tel.dropped == ex.cycles    # every record delivered or counted
    assert tel.sinks[0].rows == tel.pushed


def test_spsc_push_kernels_match_ring_semantics_and_wrap():
    """The allocation-free producer (rt/ringpush) on RingBuffer storage: same drop rule, same
    order through many wrap-arounds, drained by RingBuffer.drain."""
    ring = RingBuffer(5, 3, mode="spsc")
    buf, ctr = storage(ring)
    out = np.zeros((3, 3))
    got = []
    for i in range(40):
        row = np.array([i, 10 * i, 100 * i], float)
        assert spsc_push(buf, ctr, row)
        if i % 3 == 2:
            n = ring.drain(out)
            got.extend(out[:n, 0].tolist())
    got.extend(out[:ring.drain(out), 0].tolist())
    got.extend(out[:ring.drain(out), 0].tolist())
    assert got == list(range(40)) and ring.dropped == 0
    with pytest.raises(ValueError):
        spsc_push(buf, ctr, np.zeros(4))
    with pytest.raises(ValueError):
        spsc_push4(buf, ctr, 0.0, 1.0, 2.0, 3.0)      # a 3-wide ring
    ev = RingBuffer(5, 4, mode="spsc")
    b4, c4 = storage(ev)
    for i in range(7):
        spsc_push4(b4, c4, float(i), 1.0, 2.0, 3.0)
    assert ev.dropped == 2 and len(ev) == 5
    o4 = np.zeros((8, 4))
    assert ev.drain(o4) == 5 and o4[:5, 0].tolist() == [0, 1, 2, 3, 4]


def test_writer_thread_csv_is_complete_and_plotjuggler_ready(tmp_path):
    path = tmp_path / "run.csv"
    ex, tel = executive()
    tel.sinks = sinks_for(path, tel.columns)
    ex.run(600)                                   # the executive starts and stops the writer
    assert tel.dropped == 0
    with open(path) as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert header == tel.columns and len(header) == len(set(header))
    assert len(body) == 600 and all(len(r) == len(header) for r in body)
    t = np.array([float(r[0]) for r in body])
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)        # strictly increasing seconds
    np.testing.assert_allclose(t, np.arange(600) * T, atol=1e-6)
    log = read_log(path)
    assert set(log) == set(header)
    np.testing.assert_allclose(log["q_1"][-1], ex.meas.q[0], rtol=1e-8)
    assert log["cycle"][-1] == 599 and float(body[-1][header.index("cycle")]).is_integer()


def test_mcap_round_trip(tmp_path):
    pytest.importorskip("mcap")
    path = tmp_path / "run.mcap"
    ex, tel = executive()
    tel.sinks = sinks_for(path, tel.columns)
    ex.run(200)
    log = read_log(path)
    assert log["t"].size == 200 and np.all(np.diff(log["t"]) > 0)
    assert {"q_1", "tau_raw_3", "nn_1", "latency_us", "safety_flags"} <= set(log)
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        assert schema.encoding == "jsonschema"
        (ch,) = summary.channels.values()
        assert ch.topic == "/telemetry" and ch.message_encoding == "json"
        times = [m.log_time for _, _, m in reader.iter_messages()]
    assert times == sorted(times) and len(set(times)) == 200


def test_both_formats_and_bad_path(tmp_path):
    sinks = sinks_for(tmp_path / "x", columns(0), "both")
    assert [type(s) for s in sinks] == [CsvSink, McapSink]
    for s in sinks:
        s.close()
    from firmware_py.errors import ConfigError

    with pytest.raises(ConfigError):
        sinks_for(tmp_path / "x.txt", columns(0))
    with pytest.raises(ConfigError):
        read_log(tmp_path / "missing.csv")


def test_decimation():
    tb = trajectories.make("circle").table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("ch4"), T)
    tel = Telemetry(0, 1000, decimation=4)
    ex = Executive(c, loopback_hardware(plant), tb, StepClock(), telemetry=tel)
    ex.run(40)
    assert tel.pushed == 10


def test_nnctl_plot_makes_the_standard_figures(tmp_path):
    path = tmp_path / "run.csv"
    ex, tel = executive(tau_max=(100.0, 100.0, 100.0))
    tel.sinks = sinks_for(path, tel.columns)
    ex.run(300)
    p = subprocess.run([sys.executable, "-m", "nnctl", "plot", str(path),
                        "-o", str(tmp_path / "fig"), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    names = {f.rsplit("_", 1)[1] for f in out["figures"]}
    assert {"tracking.png", "torque.png", "timing.png", "nn.png"} <= names
    for f in out["figures"]:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run([sys.executable, "-m", "nnctl", "plot",
                          str(tmp_path / "nope.csv")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "error: log:" in bad.stderr
