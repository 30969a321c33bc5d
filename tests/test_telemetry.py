"""Telemetry: drop accounting (a full ring drops and counts, the loop never blocks), the writer
thread, CSV that PlotJuggler reads, MCAP, read_log round trip, nnctl plot."""
from __future__ import annotations

import csv
import os
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.executive import Executive
from firmware_py.rt.clock import DeadlineClock as StepClock   # each sleep jumps to its deadline
from firmware_py.model import RobotModel, nominal, true_robot
from drivers.memory import memory_hardware as loopback_hardware
from firmware_py.rt.ring import RingBuffer
from firmware_py.rt.ringpush import spsc_push, spsc_push4, storage
from firmware_py.safety import SafetyConfig
from firmware_py.telemetry import (CsvSink, McapSink, Telemetry, columns, read_log,
                                   sinks_for)
from hil.plant import Plant

T = 0.005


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
    executive(capacity=8)[0].run(2)              # compiled first (minutes on a busy machine)
    ex, tel = executive(capacity=8)
    t0 = time.perf_counter()
    ex.run(20)                                   # nobody drains: 8 kept, 12 dropped
    assert ex.cycles == 20 and ex.stopped_reason is None
    assert tel.pushed == 8 and tel.dropped == 12
    assert ex.summary()["telemetry"] == {"pushed": 8, "dropped": 12}
    st = tel.status()                            # and the log says it is incomplete, and why
    assert st["telemetry_complete"] is False and "12 record(s) dropped" in st["telemetry_error"]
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


# -- nothing lost (issue 16, item 8) -----------------------------------------------------------------
def test_a_failing_sink_is_reported_and_never_stops_the_loop(tmp_path):
    """A full disk (ENOSPC) in one sink: the loop runs every cycle, the other sink's log is
    complete, the status says the telemetry is incomplete and why."""
    import errno

    class FullDisk:
        path = str(tmp_path / "full.mcap")
        rows = 0

        def write(self, rows):
            if self.rows > 100:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.rows += rows.shape[0]

        def close(self):
            pass

    ex, tel = executive()
    csv_path = tmp_path / "ok.csv"
    tel.sinks = [FullDisk(), CsvSink(csv_path, tel.columns)]
    ex.run(600)
    assert ex.cycles == 600 and ex.stopped_reason is None
    st = tel.status()
    assert st["telemetry_complete"] is False
    assert "No space left on device" in st["telemetry_error"] and "full.mcap" in st["telemetry_error"]
    assert read_log(csv_path)["t"].size == 600         # the healthy sink kept every record
    assert tel.dropped == 0


def test_mcap_of_a_killed_run_is_readable(tmp_path):
    """SIGKILL while the writer thread streams: no footer, but every chunk drained before the
    kill is read back (the stream reader), by read_log and by nnctl plot."""
    pytest.importorskip("mcap")
    import signal
    import textwrap

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = tmp_path / "killed.mcap"
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {root!r})
        import numpy as np
        from firmware_py.controllers import Measurement, Reference
        from firmware_py.telemetry import Telemetry, sinks_for
        tel = Telemetry(0, 4096)
        w = tel.start_writer(sinks_for({str(path)!r}, tel.columns), period=0.02)
        m, r, tau, tm = Measurement(), Reference(), np.zeros(3), np.zeros(5)
        for k in range(1_000_000):
            m.q[:] = k
            tel.record(k * 0.005, k, m, r, tau, tau, None, tm, 0, 0, k)
            if k == 500:
                while w.written < 501:
                    time.sleep(0.01)
                time.sleep(0.1)                 # a drain period: its chunk is flushed too
                print("drained", flush=True)
            time.sleep(0.0005)
        """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "drained"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    from mcap.reader import make_reader

    with open(path, "rb") as f:                        # the summary-based reader cannot
        with pytest.raises(Exception):
            list(make_reader(f).iter_messages())
    info = {}
    log = read_log(path, info)
    assert info == {"complete": False, "reader": "mcap stream"}
    n = log["t"].size
    assert n >= 501
    np.testing.assert_array_equal(log["cycle"], np.arange(n))      # in order, no gap
    np.testing.assert_array_equal(log["q_1"], np.arange(n))
    out = subprocess.run([sys.executable, "-m", "nnctl", "plot", str(path), "-o",
                          str(tmp_path / "fig")], capture_output=True, text=True, timeout=600,
                         env=dict(os.environ, PYTHONPATH=root))
    assert out.returncode == 0, out.stderr
    assert "incomplete" in out.stderr and (tmp_path / "fig_tracking.png").exists()


def test_csv_of_a_killed_run_loses_only_its_cut_line(tmp_path):
    p = tmp_path / "cut.csv"
    cols = columns(0)
    rows = "\n".join(",".join(str(float(i)) for _ in cols) for i in range(5))
    p.write_text(",".join(cols) + "\n" + rows + "\n" + "5.0,5.0,5")     # the last line cut
    info = {}
    log = read_log(p, info)
    assert log["t"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0] and info["complete"] is False


def test_bench_loop_whose_log_hits_a_full_disk_says_so_and_exits_6(tmp_path, monkeypatch,
                                                                   capsys):
    """nnctl bench --log: a sink failing with ENOSPC is named in the text and the JSON, and the
    exit code is 6 (it used to be 0); the loop still runs every cycle."""
    import errno

    from firmware_py import telemetry
    from nnctl.main import main

    class FullDisk:
        rows = 0

        def __init__(self, path):
            self.path = str(path)

        def write(self, rows):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def close(self):
            pass
    monkeypatch.setattr(telemetry, "sinks_for", lambda path, cols: [FullDisk(path)])
    argv = ["bench", "--only", "loop", "--rates", "200", "--duration", "0.5", "--no-rt",
            "--loop-controller", "pd", "--log", str(tmp_path / "loop.csv")]
    code = main(argv + ["--json"])
    r = json.loads(capsys.readouterr().out)
    assert r["telemetry_complete"] is False and "No space left" in r["telemetry_error"]
    if r["safe_stop"] is not None:      # both cores busy: the loop's watchdog (documented, 4)
        assert code == 4 and r["safe_stop"].startswith("WATCHDOG"), r["safe_stop"]
    else:
        assert code == 6 and r["loop"]["200"]["cycles"] == 100
    assert main(argv) in (4, 6)
    assert "telemetry: INCOMPLETE" in capsys.readouterr().out
