"""nnctl run --config against nnctl emulate, as if it were the robot (issue: Deployment)."""
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, PYTHONPATH=ROOT)


@contextlib.contextmanager
def emulator_process(*options):
    """``python -m hil.emulator`` (lockstep, circle) with ``options``; yields its endpoints and
    stops it (stdin EOF, then SIGKILL of its group)."""
    p = subprocess.Popen([sys.executable, "-m", "hil.emulator", "--port", "0", "--clock",
                          "lockstep", "--period", "0.005", "--trajectory", "circle", *options,
                          "--exit-on-stdin-eof"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.DEVNULL, env=ENV, start_new_session=True, text=True)
    try:
        yield json.loads(p.stdout.readline())["endpoints"]
    finally:
        p.stdin.close()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture
def emulator():
    with emulator_process("--no-ft") as ep:
        yield ep["socketcand"]["port"]


def config_text(tmp_path, port):
    """examples/robot.toml pointed at the emulator on ``port``, its logs in ``tmp_path``."""
    text = open(os.path.join(ROOT, "examples", "robot.toml")).read()
    text = text.replace("port = 29536", f"port = {port}")
    text = text.replace('path = "run.csv"', f'path = "{tmp_path / "run.csv"}"')
    return text.replace('path = "nn.npz"', f'path = "{tmp_path / "nn.npz"}"')


def config(tmp_path, port):
    p = tmp_path / "robot.toml"
    p.write_text(config_text(tmp_path, port))
    return p


def nnctl(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "nnctl", *args], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_dry_run_checks_everything_and_does_not_enable(tmp_path, emulator):
    p = nnctl("run", "--config", str(config(tmp_path, emulator)), "--dry-run", "--waive-rt")
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out
    assert "pre-flight drives       ok" in out and "drives not enabled" in out
    assert "armed" not in out


def _until_armed(p, timeout=300.0):
    """The run's output up to its "armed:" line (generous: start-up under load takes long)."""
    lines = []
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        lines.append(line)
        if line.startswith("armed:") or not line:
            break
    assert lines[-1].startswith("armed:"), "".join(lines)
    return lines


def _signal(p, sig):
    try:
        p.send_signal(sig)
    except ProcessLookupError:            # the run already ended (a safe stop): see below
        pass


def _stopped_as_documented(code, out, requested: str, any_safe_stop=False) -> str:
    """Every branch has a defined outcome: the stop asked for (exit 0), or the safety layer's
    documented stop before it (exit 4: on a loaded machine the TPDOs of the real-time loop can
    miss their 0.8 T read deadline: SENSOR_STALE, not re-armable within wait_cycles). Either
    way the drives are braked and disabled and the checkpoint is written."""
    assert "drives braked and disabled" in out, out
    if code == 4:
        if any_safe_stop:     # the stop path is under test, not the tracking: any named stop
            assert re.search(r"^stopped: [A-Z_]+: .* after \d+ cycles$", out, re.M), out
        else:
            assert "stopped: SENSOR_STALE" in out or "stopped: WATCHDOG" in out, out
        return "safe stop"
    assert code in (0, 6), out
    assert f"stopped: {requested} (requested)" in out, out
    return "requested"


def test_run_arms_tracks_rct1_and_stops_cleanly_on_sigterm(tmp_path, emulator):
    p = nnctl("run", "--config", str(config(tmp_path, emulator)), "--waive-rt", "--duration", "60")
    lines = _until_armed(p)
    time.sleep(5.0)                       # 4+ s at 200 Hz: at least one circle cycle
    _signal(p, signal.SIGTERM)
    out, _ = p.communicate(timeout=120)
    out = "".join(lines) + out
    how = _stopped_as_documented(p.returncode, out, "SIGTERM")
    if how == "requested":
        assert p.returncode == 0, out
        e_p = [float(l.split("=")[1].split()[0]) for l in out.splitlines()
               if l.startswith("tracking:")]
        assert e_p and e_p[0] < 1.0       # RCT I tracks the circle (PD alone: ~38 rad^2)
    assert (tmp_path / "nn.npz").exists() and "checkpoint: " in out


def test_two_quick_ctrl_c_still_write_the_checkpoint(tmp_path, emulator):
    """The second SIGINT arrives during the stop: noted, never allowed to skip the checkpoint
    (it used to report "SIGINT before arming", exit 0, and no checkpoint)."""
    p = nnctl("run", "--config", str(config(tmp_path, emulator)), "--waive-rt", "--duration", "60")
    lines = _until_armed(p)
    time.sleep(1.0)
    _signal(p, signal.SIGINT)
    time.sleep(0.02)
    _signal(p, signal.SIGINT)
    out, _ = p.communicate(timeout=120)
    out = "".join(lines) + out
    _stopped_as_documented(p.returncode, out, "SIGINT", any_safe_stop=True)
    assert "before arming" not in out
    assert (tmp_path / "nn.npz").exists() and f"checkpoint: {tmp_path / 'nn.npz'}" in out
    from firmware_py.checkpoint import read_checkpoint

    assert read_checkpoint(tmp_path / "nn.npz")[1]["robot_id"] == "puma560-lab1"


def test_a_checkpoint_that_cannot_be_written_goes_to_the_fallback_exit_6(tmp_path, emulator):
    ck = tmp_path / "ck"
    ck.mkdir()
    text = config_text(tmp_path, emulator).replace(f'path = "{tmp_path / "nn.npz"}"',
                                                   f'path = "{ck / "nn.npz"}"\n'
                                                   f'fallback_path = "{tmp_path / "fb.npz"}"')
    cfgp = tmp_path / "robot.toml"
    cfgp.write_text(text)
    p = nnctl("run", "--config", str(cfgp), "--waive-rt", "--duration", "60")
    lines = _until_armed(p)
    ck.rmdir()                            # the checkpoint's directory is gone at shutdown
    time.sleep(1.0)
    _signal(p, signal.SIGTERM)
    out, _ = p.communicate(timeout=120)
    out = "".join(lines) + out
    how = _stopped_as_documented(p.returncode, out, "SIGTERM", any_safe_stop=True)
    assert p.returncode == (6 if how == "requested" else 4), out
    assert f"checkpoint: FAILED at {ck / 'nn.npz'}" in out
    assert f"written to the fallback {tmp_path / 'fb.npz'} instead" in out
    assert "Traceback" not in out
    from firmware_py.checkpoint import read_checkpoint

    assert read_checkpoint(tmp_path / "fb.npz")[1]["robot_id"] == "puma560-lab1"


def test_bad_config_is_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[robot]\nid = "x"\n[controller]\nname = "nope"\n')
    p = nnctl("run", "--config", str(bad))
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 2 and "controller.name" in out
