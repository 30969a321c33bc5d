"""CAN logs (drivers.can_bus.CanLogWriter): timestamp order, direction and channel of the
master's frames, every format read back and replayed by python-can's own tools, and a log that
fails never stops the control loop."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from itertools import pairwise

import can
import numpy as np
import pytest

from drivers.can_bus import CAN_LOG_SUFFIXES, CanLogWriter, GuardedListener
from drivers.can_drives import CanDriveSet
from firmware_py.errors import ConfigError
from hil.emulator import Emulator, EmulatorThread

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHANNEL = "test-can-logs"
# NMT, SYNC, RxPDO1, SDO requests (the start-up configuration) / TPDO1, TPDO2, heartbeat, EMCY,
# SDO responses of nodes 1-3 (standard mapping, docs/protocols.md)
NODES = (1, 2, 3)
MASTER_IDS = {0x000, 0x080} | {b + n for b in (0x200, 0x600) for n in NODES}
DRIVE_IDS = {b + n for b in (0x180, 0x280, 0x700, 0x080, 0x580) for n in NODES}


def _session(listeners, cycles=60, channel=CHANNEL):
    """The master against the emulator on a virtual bus: enable + ``cycles`` cycles."""
    emu = Emulator()
    th = EmulatorThread(emu, channel)
    ds = CanDriveSet(interface="virtual", channel=channel, read_timeout=1.0, listeners=listeners,
                     enable_timeout=30.0, probe_timeout=0.5)     # bounded, generous under load
    th.start()
    try:
        ds.enable()
        q, qd = np.zeros(3), np.zeros(3)
        for _ in range(cycles):
            ds.read(q, qd)
            ds.write(np.zeros(3))
        stats = ds.stats.as_dict()
    finally:
        ds.close()
        th.stop()
    return stats


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("canlogs")
    writers = {s: CanLogWriter(str(d / f"session{s}")) for s in CAN_LOG_SUFFIXES}
    stats = _session(list(writers.values()))
    for w in writers.values():
        w.stop()
    return writers, stats


@pytest.mark.parametrize("suffix", CAN_LOG_SUFFIXES)
def test_log_reads_back_in_timestamp_order_with_direction(logs, suffix):
    writers, stats = logs
    w = writers[suffix]
    assert w.complete and w.error is None and w.frames_dropped == 0
    msgs = list(can.LogReader(w.path))
    # everything the master sent and received (close() sends after the counters were read)
    assert len(msgs) == w.frames_written >= stats["frames_tx"] + stats["frames_rx"]
    ts = [m.timestamp for m in msgs]
    assert all(b >= a for a, b in pairwise(ts)), "timestamps go backwards"
    if suffix == ".csv":            # python-can's CSV has no direction or channel column
        return
    sent = [m for m in msgs if not m.is_rx]
    assert {m.arbitration_id for m in sent} <= MASTER_IDS
    assert {m.arbitration_id for m in msgs if m.is_rx} <= DRIVE_IDS
    assert len(sent) >= stats["frames_tx"]
    if suffix == ".log":            # the only format that keeps the channel's name
        assert {m.channel for m in msgs} == {CHANNEL}


@pytest.mark.parametrize("suffix", CAN_LOG_SUFFIXES)
def test_can_player_replays_every_log_to_the_end(logs, suffix):
    """`python -m can.player` (python-can's own tool) against the virtual interface, to the end
    of the file, in recorded time (a hang would hit the timeout)."""
    w = logs[0][suffix]
    r = subprocess.run([sys.executable, "-m", "can.player", "-v", "-i", "virtual", "-c",
                        f"replay{suffix}", w.path], capture_output=True, text=True, timeout=120,
                       cwd=ROOT, check=False)
    assert r.returncode == 0, r.stderr[-1000:]
    played = [line for line in r.stdout.splitlines() if "ID:" in line]
    assert len(played) == w.frames_written


def test_a_full_disk_never_stops_the_loop(tmp_path):
    """The log file is /dev/full: every write fails with ENOSPC. The master runs all its
    cycles; the log says it is incomplete and why."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    path = tmp_path / "full.asc"
    path.symlink_to("/dev/full")
    w = CanLogWriter(str(path), flush_s=0.01, window_s=0.0)
    stats = _session([w], cycles=80, channel=CHANNEL + "-full")
    w.stop()
    assert stats["syncs"] >= 83 and stats["tpdo_missing"] == 0
    st = w.status()
    assert st["can_log_complete"] is False and "No space left" in st["can_log_error"]
    assert st["can_log_frames_dropped"] > 0


def test_a_full_disk_is_named_first_after_an_earlier_late_frame(tmp_path):
    """A late frame marks the log incomplete; when the disk then fails, the error names the
    disk first (writing ended there) and keeps the late frame after it. The write thread is
    held off (flush_s 60 s) and the steps run here, so the order is fixed, not raced."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    path = tmp_path / "full.asc"
    path.symlink_to("/dev/full")
    w = CanLogWriter(str(path), window_s=0.05, flush_s=60.0)
    w.on_message_received(can.Message(timestamp=10.0, arbitration_id=0x181, data=b""))
    w._take()
    w._write_until(10.0)                     # buffered by the file: no error yet
    w.on_message_received(can.Message(timestamp=9.0, arbitration_id=0x183, data=b""))
    w.stop()                                 # 9.0 is late; closing flushes into /dev/full
    assert not w.complete
    assert w.error.startswith("writer: OSError") and "No space left" in w.error
    assert "; before it: frame 0x183 at t=9.000000 came more than" in w.error


def test_nan_timestamp_and_late_frames_are_named_not_raised(tmp_path):
    w = CanLogWriter(str(tmp_path / "x.blf"), window_s=0.05, flush_s=0.01)
    w.on_message_received(can.Message(timestamp=100.0, arbitration_id=0x181, data=b"\x01"))
    w.on_message_received(can.Message(timestamp=math.nan, arbitration_id=0x182, data=b"\x02"))
    w.on_message_received(can.Message(timestamp=100.02, arbitration_id=0x183, data=b"\x03"))
    w.on_message_received(can.Message(timestamp=99.98, arbitration_id=0x201, data=b"\x04"))
    w.stop()
    assert not w.complete and "nan" in w.error
    msgs = list(can.LogReader(w.path))
    assert [m.arbitration_id for m in msgs] == [0x201, 0x181, 0x183]   # reordered by time
    assert w.frames_dropped == 1

    odd = CanLogWriter(str(tmp_path / "odd.trc"))
    odd.on_message_received(object())        # not even a message
    odd.stop()
    assert not odd.complete and "frame not logged" in odd.error

    late = CanLogWriter(str(tmp_path / "late.log"), window_s=0.05, flush_s=0.01)
    late.on_message_received(can.Message(timestamp=10.0, arbitration_id=0x181, data=b""))
    late.on_message_received(can.Message(timestamp=11.0, arbitration_id=0x182, data=b""))
    import time

    time.sleep(0.3)                          # 10.0 is written (older than 11.0 - window)
    late.on_message_received(can.Message(timestamp=9.0, arbitration_id=0x183, data=b""))
    late.stop()
    assert not late.complete and "came more than" in late.error
    ts = [m.timestamp for m in can.LogReader(late.path)]
    assert ts == sorted(ts) and len(ts) == 2


def test_any_listener_is_guarded_in_the_drive_set(tmp_path):
    class Broken(can.Listener):
        def on_message_received(self, msg):
            raise OSError(28, "No space left on device")

    broken = Broken()
    stats = _session([broken], cycles=20, channel=CHANNEL + "-guard")
    assert stats["syncs"] >= 23 and stats["tpdo_missing"] == 0
    g = GuardedListener(broken)
    g.on_message_received(can.Message())
    g.on_message_received(can.Message())
    assert not g.complete and "No space left" in g.error
    assert g.frames_dropped == 2                 # counted, also after it was switched off


def test_hil_with_a_failing_can_log_runs_every_cycle_and_exits_6(tmp_path, monkeypatch, capsys):
    """The CAN log's writer fails (ENOSPC) mid-run: nnctl hil runs all its cycles, says the log
    is incomplete and why, in the text and the JSON, and exits 6 (it used to exit 0)."""
    import errno
    import json

    from nnctl.main import main

    real_logger = can.Logger

    class FullAfter:                   # a python-can writer whose disk fills after 200 frames
        def __init__(self, path):
            self.inner, self.n = real_logger(path), 0

        def on_message_received(self, msg):
            self.n += 1
            if self.n > 200:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.inner.on_message_received(msg)

        def stop(self):
            self.inner.stop()

    monkeypatch.setattr(can, "Logger", FullAfter)
    argv = ["hil", "--controller", "pd", "--trajectory", "circle", "--transport", "virtual",
            "--cycles", "1", "--can-log", str(tmp_path / "run.asc")]
    assert main(argv + ["--json"]) == 6
    r = json.loads(capsys.readouterr().out)
    assert r["hil"]["cycles_run"] == 800 and "safe_stop" not in r
    assert r["can_log_complete"] is False and "No space left" in r["can_log_error"]
    assert r["can_log_frames_dropped"] > 0
    assert main(argv) == 6
    assert "can log: INCOMPLETE" in capsys.readouterr().out


def test_hil_exit_codes_are_the_documented_ones():
    from nnctl.hil import exit_code

    assert exit_code({}) == 0
    assert exit_code({"telemetry_complete": True, "can_log_complete": True}) == 0
    assert exit_code({"telemetry_complete": None}) == 0            # no telemetry configured
    assert exit_code({"telemetry_complete": False, "telemetry_error": "ENOSPC"}) == 6
    assert exit_code({"can_log_complete": False}) == 6
    assert exit_code({"safe_stop": "VELOCITY_LIMIT: x", "telemetry_complete": False}) == 4


def test_the_hil_accepts_exactly_the_formats_the_writer_writes():
    from hil.runner import CAN_LOG_SUFFIXES as HIL_SUFFIXES

    assert HIL_SUFFIXES == CAN_LOG_SUFFIXES


def test_bad_log_names_are_config_errors(tmp_path):
    with pytest.raises(ConfigError) as e:
        CanLogWriter(str(tmp_path / "x.pcap"))
    assert e.value.field == "can-log"
    with pytest.raises(ConfigError) as e:
        CanLogWriter(str(tmp_path / "no" / "such" / "x.asc"))
    assert e.value.field == "can-log"


@pytest.mark.parametrize("lost, crashes, code", [(0, 0, 0), (3, 0, 6), (3, 1, 1)])
def test_a_fault_campaign_that_lost_telemetry_exits_6(lost, crashes, code, monkeypatch, capsys):
    """nnctl hil --faults: crashes/hangs are 1 (as before), telemetry cycles lost 6 (was 0)."""
    from hil import fault_campaign
    from nnctl.main import main

    r = {"faults": [], "telemetry_cycles_lost": lost, "crashes": crashes, "hangs": 0,
         "all_detected": True, "all_as_documented": True}
    monkeypatch.setattr(fault_campaign, "run_campaign", lambda *a, **k: r)
    sc = os.path.join(ROOT, "examples", "faults", "all.toml")
    assert main(["hil", "--controller", "pd", "--trajectory", "circle", "--transport",
                 "virtual", "--faults", sc]) == code
    assert f"telemetry cycles lost {lost}" in capsys.readouterr().out
