"""``nnctl hil``: the executive with the CAN drivers against the emulator process."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import can
import pytest

from nnctl.main import main
from hil.procs import alive, children, kill_tree, wait_gone

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def sim_rct1():
    from lab.simulate import simulate

    return simulate("rct1", "circle", cycles=2)


@pytest.fixture(scope="module")
def hil_rct1():
    """The README's job: lockstep, socketcand, emulator in a child process."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["hil", "--controller", "rct1", "--trajectory", "circle", "--cycles", "2",
                     "--json"])
    assert code == 0
    assert children() == [], "the emulator process was left behind"
    return json.loads(buf.getvalue())


def test_hil_matches_simulate_within_quantisation(hil_rct1, sim_rct1):
    r = hil_rct1
    assert r["hil"]["transport"] == "socketcand" and r["hil"]["clock"] == "lockstep"
    # the simulate JSON ...
    for key in ("controller", "trajectory", "T", "gains", "reference", "cycles"):
        assert key in r
    assert r["gains"] == sim_rct1["gains"] and len(r["cycles"]) == 2
    e_hil, e_sim = r["cycles"][1]["E_p"], sim_rct1["cycles"][1]["E_p"]
    assert e_sim / 2 <= e_hil <= 2 * e_sim, (e_hil, e_sim)
    # ... plus loop and bus statistics
    assert r["bus"]["frames_lost"] == 0 and r["loop"]["missed"] == 0
    assert set(r["loop"]["latency_us"]) >= {"p50", "p99", "max"}
    # SYNC + 3 x (TPDO1 + TPDO2 + RPDO1) (+ heartbeats) at 200 Hz, 1 Mbit/s: ~18.4 %, between
    # no stuffing (854 bits a cycle: 17.1 %) and worst-case stuffing (1030 bits: 20.6 %)
    assert 17.0 < r["bus"]["load_pct"] < 20.7
    assert r["bus"]["rpdo_lost"] == 0 and r["bus"]["tpdo_missing"] == 0
    # the true states: the uncalibrated encoder zero offsets show up there only
    assert "cycles_true" in r and r["cycles_true"][1]["E_p"] > e_hil
    assert r["drives"]["faults"] == [] and r["drives"]["calibration"]["zero_offset_counts"] == [0, 0, 0]


def test_virtual_transport_gives_the_same_bits(hil_rct1):
    from hil.runner import run_hil

    r = run_hil("rct1", "circle", cycles=2, transport="virtual")
    assert r["cycles"] == hil_rct1["cycles"]          # lockstep: deterministic across transports
    assert r["cycles_true"] == hil_rct1["cycles_true"]
    assert r["bus"]["frames_lost"] == 0


def test_can_log_decodes_with_the_dbc(tmp_path):
    cantools = pytest.importorskip("cantools")
    from hil.runner import run_hil

    log = tmp_path / "session.asc"
    r = run_hil("ct", "circle", cycles=1, rate=100, transport="virtual", can_log=str(log),
                imperfections="none")
    db = cantools.database.load_file(os.path.join(ROOT, "drivers", "firmware_py.dbc"))
    msgs = list(can.LogReader(str(log)))
    assert len(msgs) > 400 * 7
    ids = {m.arbitration_id for m in msgs}
    assert {0x000, 0x080, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203, 0x701} <= ids
    for m in msgs:
        db.decode_message(m.arbitration_id, m.data)
    assert r["bus"]["frames_lost"] == 0
    # timestamp order, the master's frames as sent (is_rx False), the run's JSON says complete
    ts = [m.timestamp for m in msgs]
    assert all(b >= a for a, b in zip(ts, ts[1:]))
    assert {m.arbitration_id for m in msgs if not m.is_rx} == {0x000, 0x080, 0x201, 0x202, 0x203}
    assert r["can_log_complete"] is True and r["can_log_error"] is None
    assert r["can_log_frames"] == len(msgs)
    e = r["cycles"][0]["E_p"]
    assert e == pytest.approx(r["cycles_true"][0]["E_p"], rel=0.05)   # no offsets: same


@pytest.mark.parametrize("args, field", [
    (["--transport", "vcan"], "transport"),
    (["--transport", "udp_multicast"], "transport"),
    (["--clock", "fast"], "clock"),
    (["--rate", "2.7"], "rate"),
    (["--rate", "0"], "rate"),
    (["--can-log", "x.pcap"], "can-log"),
    (["--can-log", "/no/such/dir/x.asc"], "can-log"),
    (["--imperfections", "some"], "imperfections"),
    (["--bitrate", "42"], "bitrate"),
    (["--cycles", "0"], "cycles"),
    (["--node-ids", "1,2,200"], "node_id"),
    (["--node-ids", "1,2"], "node-ids"),
    (["--ft-baud", "1234"], "ft-baud"),
    (["--channel", "no-port"], "channel"),
    (["--transport", "slcan", "--channel", "/dev/ttyNOPE0"], "channel"),
    (["--ft-port", "/dev/ttyNOPE0"], "ft-port"),
])
def test_bad_input_is_a_named_error_exit_2(args, field, capsys):
    code = main(["hil", "--controller", "pd", "--trajectory", "circle", *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("nnctl hil: error: ") and field in err
    assert children() == []


@pytest.mark.parametrize("args, field", [
    (["--node-ids", "1,2,4"], "node_id"),         # a node nobody answers for
    (["--ft-baud", "115200"], "baud"),            # the sensor runs at 921600
])
def test_wrong_node_or_baud_against_the_emulator_exit_2(args, field, capsys):
    t0 = time.monotonic()
    code = main(["hil", "--controller", "pd", "--trajectory", "circle", *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith(f"nnctl hil: error: {field}: ")
    assert time.monotonic() - t0 < 120     # bounded, not hung (a cold numba cache under load)
    assert children() == []


def test_unknown_controller_exit_2(capsys):
    assert main(["hil", "--controller", "nope", "--trajectory", "circle"]) == 2
    assert "controller" in capsys.readouterr().err


def _spawn_hil(*args):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.Popen([sys.executable, "-m", "nnctl", "hil", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def _has_socket(pid):
    try:
        return any(os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:")
                   for fd in os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return False


def _emulator_of(pid, timeout=30.0):
    """The emulator child of ``pid`` once the run is going (``pid`` holds the CAN socket)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        kids = children(pid)
        if kids and _has_socket(pid):
            time.sleep(1.0)          # enable() and the first cycles
            return kids[0]
        time.sleep(0.05)
    raise AssertionError("the HIL run did not start")


@pytest.mark.parametrize("victim", ["hil-sigint", "emulator-crash"])
def test_clean_shutdown_after_ctrl_c_or_emulator_crash(victim):
    p = _spawn_hil("--controller", "pd", "--trajectory", "circle", "--cycles", "100")
    emu = None
    try:
        emu = _emulator_of(p.pid)
        assert alive(emu)
        t0 = time.monotonic()
        if victim == "hil-sigint":
            p.send_signal(signal.SIGINT)
        else:
            os.kill(emu, signal.SIGKILL)
        out, err = p.communicate(timeout=20)
        elapsed = time.monotonic() - t0
        if victim == "hil-sigint":
            assert p.returncode == 130, err
            assert b"interrupted" in err
        else:
            assert p.returncode == 1, err
            assert b"emulator exited" in err
        assert elapsed < 10
        assert wait_gone(emu, 10), "emulator left behind"
    finally:
        if p.poll() is None:
            kill_tree(p.pid)
            p.wait(5)
        if emu is not None and alive(emu):
            kill_tree(emu)
        for f in (p.stdout, p.stderr):
            f.close()
    assert children() == []


def test_realtime_clock_reports_loop_and_bus_statistics():
    from hil.runner import run_hil

    r = run_hil("pd", "circle", cycles=1, rate=200, clock="realtime", transport="socketcand",
                imperfections="none")
    loop, bus, h = r["loop"], r["bus"], r["hil"]
    assert h["clock"] == "realtime" and "sched" in h and h["wall_s"] < 6.0
    assert set(loop) >= {"missed", "miss_rate", "overruns", "stale_reads", "wake_us", "latency_us"}
    assert loop["latency_us"]["n"] > 0 and loop["latency_us"]["p50"] < 5000
    assert bus["enforce_timing"] is True and 17.0 < bus["load_pct"] < 20.7   # standard mapping
    assert children() == []
    if "safe_stop" not in r:       # tracked: the whole cycle ran
        assert 3.9 < h["wall_s"]
        assert loop["latency_us"]["n"] >= 790
        assert bus["frames_lost"] <= 0.05 * 800 * 3
        assert r["cycles"][0]["E_p"] < 100        # PD tracks (thesis friction and payload)
    else:                          # or a documented real-time reaction of a loaded machine:
        # late TPDOs (SENSOR_STALE) or cycles over budget (WATCHDOG_CYCLE), never anything else
        reason = str(r["safe_stop"]).split(":")[0]
        assert reason in ("SENSOR_STALE", "WATCHDOG_CYCLE"), r["safe_stop"]


def test_attach_to_a_running_emulator():
    from hil.runner import run_hil

    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.Popen([sys.executable, "-m", "hil.emulator", "--port", "0", "--period", "0.01",
                          "--trajectory", "circle"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env,
                         start_new_session=True)
    try:
        info = json.loads(p.stdout.readline())
        sc = info["endpoints"]["socketcand"]
        r = run_hil("ct", "circle", cycles=1, rate=100, channel=f"127.0.0.1:{sc['port']}",
                    ft_port=info["endpoints"]["ft"])
        assert r["bus"]["frames_lost"] == 0 and "safe_stop" not in r
        assert r["bus"]["load_pct"] is None and "cycles_true" not in r    # no emulator report
        assert r["cycles"][0]["E_p"] < 50 and r["ft"]["frames"] >= 400
        assert alive(p.pid)                          # attached: not ours to stop
        r2 = run_hil("ct", "circle", cycles=1, rate=100, channel=f"127.0.0.1:{sc['port']}")
        assert r2["cycles"] == r["cycles"]           # a new session: the same run again
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(10)
        p.stdout.close(), p.stdin.close()
    assert children() == []


def test_announce_env_spelled_out_matches_jit():
    from firmware_py import _jit
    from hil import emulator_process

    assert emulator_process.ANNOUNCE_ENV == _jit.ANNOUNCE_ENV


def test_emulator_started_before_its_arguments():
    """--argv-stdin: the process loads its kernels, then takes its arguments from stdin; a bad
    line is a named error (exit 2); stdin closed before any line: a clean exit."""
    from firmware_py.errors import ConfigError
    from hil.emulator_process import EmulatorProcess, prestart, take_started

    p = EmulatorProcess(None)
    info = p.send_argv(["--port", "0", "--no-ft", "--exit-on-stdin-eof"])
    assert info["event"] == "ready" and info["endpoints"]["socketcand"]["port"] > 0
    assert p.stop(timeout=10.0) == 0
    p.close()
    p = EmulatorProcess(None)
    with pytest.raises(ConfigError, match="emulator"):
        p.send_argv(["--imperfections", "bogus", "--no-ft"])
    assert not p.alive()
    p = EmulatorProcess(None)
    assert p.stop(timeout=10.0) == 0                  # no arguments ever came
    p.close()
    prestart()
    p = take_started()
    q = take_started()                               # handed out once: a new one
    assert q is not p and p.alive() and q.alive()
    p.kill(), q.kill()
    assert children() == []


def test_1_khz_sends_the_sync_at_write_and_tracks_in_lockstep():
    """Above 500 Hz the drive set sends the SYNC right after the cycle's RPDOs (sync_at
    "write"); in lockstep the run tracks with RCT I's default eta at
    1 kHz (thesis * (T / 5 ms)^2 / 2) and every sample is fresh."""
    from hil.runner import run_hil

    r = run_hil("rct1", "circle", cycles=1, rate=1000, transport="virtual")
    h = r["hil"]
    assert h["sync_at"] == "write" and h["read_timeout_s"] == 0.5     # lockstep: 0.5 s
    assert r["diagnostics"]["eta"] == pytest.approx(1.6e-5)
    assert r["loop"]["missed"] == 0 and r["bus"]["frames_lost"] == 0
    assert "safe_stop" not in r and r["cycles"][0]["E_p"] < 0.1      # PD alone: ~190
    r2 = run_hil("pd", "circle", cycles=1, rate=200, transport="virtual")
    assert r2["hil"]["sync_at"] == "read"
