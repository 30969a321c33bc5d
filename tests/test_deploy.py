"""nnctl run --config against nnctl emulate, as if it were the robot (issue: Deployment)."""
import contextlib
import json
import os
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


def test_run_arms_tracks_rct1_and_stops_cleanly_on_sigterm(tmp_path, emulator):
    p = nnctl("run", "--config", str(config(tmp_path, emulator)), "--waive-rt", "--duration", "60")
    lines = []
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end:
        line = p.stdout.readline()
        lines.append(line)
        if line.startswith("armed:") or not line:
            break
    assert lines[-1].startswith("armed:"), "".join(lines)
    time.sleep(5.0)                       # 4+ s at 200 Hz: at least one circle cycle
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=60)
    out = "".join(lines) + out
    assert p.returncode == 0, out
    assert "stopped: SIGTERM (requested)" in out
    assert "drives braked and disabled" in out
    e_p = [float(l.split("=")[1].split()[0]) for l in out.splitlines() if l.startswith("tracking:")]
    assert e_p and e_p[0] < 1.0           # RCT I tracks the circle (PD alone: ~38 rad^2)
    assert (tmp_path / "nn.npz").exists()


def test_bad_config_is_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[robot]\nid = "x"\n[controller]\nname = "nope"\n')
    p = nnctl("run", "--config", str(bad))
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 2 and "controller.name" in out
