"""Limits in every run, seen from the CLI (issue 16 items 3, 4, 6): the robot's limits and the
peak torque in the text and JSON of nnctl simulate and nnctl hil, a relaxing flag that says so,
gain sanity (named error, exit 2; a gain too small for the arm ends in a named safe stop, exit
4), calibration values with physical ranges and the robot id checked wherever a file is loaded.
"""
from __future__ import annotations

import json

import pytest

from firmware_py import calibration_file as cf
from nnctl.main import main


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_simulate_runs_with_the_robots_limits_and_reports_peak_torque(capsys):
    code, out, _ = run(capsys, "simulate", "--controller", "pd", "--trajectory", "circle",
                       "--cycles", "1", "--json")
    assert code == 0
    r = json.loads(out)
    assert r["limits"]["relaxed"] is False and r["limits"]["tau_max"] == [300.0, 600.0, 300.0]
    assert r["limits"]["following_error_max"] == [1.0, 1.0, 1.0] and r["limits"]["plausibility"]
    p = r["peak_torque"]
    assert p["max"] == [300.0, 600.0, 300.0] and all(0 < v <= m for v, m in zip(p["value"],
                                                                                p["max"]))
    code, text, _ = run(capsys, "simulate", "--controller", "pd", "--trajectory", "circle",
                        "--cycles", "1")
    assert code == 0 and "limits (robot):" in text and "peak torque: [" in text


def test_no_limits_says_so(capsys):
    code, out, _ = run(capsys, "simulate", "--controller", "pd", "--trajectory", "circle",
                       "--cycles", "1", "--no-limits")
    assert code == 0 and "limits: RELAXED by --no-limits" in out
    code, out, _ = run(capsys, "simulate", "--controller", "pd", "--trajectory", "circle",
                       "--cycles", "1", "--no-limits", "--json")
    assert json.loads(out)["limits"]["relaxed"] is True


def test_rct1_safe_start_stays_within_max_torque_offline(capsys):
    """The README's scheme: the quiet start keeps every command inside the drives' max torque
    with no safety reaction at all (the thesis's zero start asks for 54 685 N m)."""
    code, out, _ = run(capsys, "simulate", "--controller", "rct1", "--trajectory", "circle",
                       "--json")
    r = json.loads(out)
    assert code == 0 and "safe_stop" not in r and r["safety"]["counts"] == {}
    assert r["diagnostics"]["init"] == "quiet"
    assert all(v <= m for v, m in zip(r["peak_torque"]["controller"], r["peak_torque"]["max"]))
    code, out, _ = run(capsys, "simulate", "--controller", "rct1", "--trajectory", "circle",
                       "--json", "--no-limits")
    assert json.loads(out)["peak_torque"]["controller"][2] > 10_000


@pytest.mark.parametrize("cmd", ["simulate", "hil"])
def test_absurd_gain_is_a_named_error(capsys, cmd):
    code, _, err = run(capsys, cmd, "--controller", "pd", "--trajectory", "circle",
                       "--kp", "1e300", "--kd", "20")
    assert code == 2 and "kp" in err and "(0, 1e+06]" in err


def test_too_small_gains_end_in_a_named_safe_stop(capsys):
    code, out, _ = run(capsys, "simulate", "--controller", "pd", "--trajectory", "circle",
                       "--kp", "0.001", "--kd", "0.001", "--json")
    r = json.loads(out)
    assert code == 4
    assert r["safe_stop"].split(":")[0] in ("FOLLOWING_ERROR", "POSITION_LIMIT", "VELOCITY_LIMIT"), r["safe_stop"]


def test_hil_too_small_gains_end_in_a_named_safe_stop(capsys):
    code, out, _ = run(capsys, "hil", "--controller", "pd", "--trajectory", "circle",
                       "--cycles", "1", "--transport", "virtual", "--kp", "0.001", "--kd", "0.001",
                       "--json")
    r = json.loads(out)
    assert code == 4
    assert r["safe_stop"].split(":")[0] in ("FOLLOWING_ERROR", "POSITION_LIMIT", "VELOCITY_LIMIT"), r["safe_stop"]
    assert r["limits"]["source"] == "robot" and r["peak_torque"]["max"] == [300.0, 600.0, 300.0]


# -- calibration plausibility ----------------------------------------------------------------------
def _cal(robot="emulator-default-seed-0"):
    c = cf.CalibrationFile(robot_id=robot)
    c.set("amplifiers", "gain", [1.01, 0.99, 1.0], [1e-4] * 3, "", "amplifiers")
    c.set("amplifiers", "offset", [0.1, -0.2, 0.0], [1e-3] * 3, "N m", "amplifiers")
    c.set("payload", "mass", 10.03, 0.07, "kg", "payload")
    return c


def _tampered(tmp_path, old: bytes, new: bytes):
    """A file with a valid checksum whose value was changed (as an attacker would write it)."""
    import hashlib

    p = tmp_path / "calib.toml"
    cf.save(_cal(), p)
    body = p.read_bytes().partition(b"\n")[2].replace(old, new)
    assert body != p.read_bytes().partition(b"\n")[2]
    p.write_bytes(b'checksum = "sha256:' + hashlib.sha256(body).hexdigest().encode() + b'"\n'
                  + body)
    return p


@pytest.mark.parametrize("old,new,what", [
    (b"estimate = [1.01, 0.99, 1.0]", b"estimate = [1e300, 0.99, 1.0]", "amplifiers.gain"),
    (b"estimate = [0.1, -0.2, 0.0]", b"estimate = [1e6, -0.2, 0.0]", "amplifiers.offset"),
    (b"estimate = 10.03", b"estimate = 1e9", "payload.mass"),
    (b"[payload.mass]", b"[payload.mystery]", "a known calibration value")])
def test_implausible_calibration_values_are_refused(tmp_path, capsys, old, new, what):
    p = _tampered(tmp_path, old, new)
    with pytest.raises(cf.CalibrationImplausible) as e:
        cf.load(p)
    assert what in str(e.value)
    for argv in (["simulate", "--controller", "ct", "--trajectory", "circle"],
                 ["hil", "--controller", "pd", "--trajectory", "circle"]):
        code, _, err = run(capsys, *argv, "--calibration", str(p))
        assert code == 2 and what in err, err


def test_implausible_values_are_never_written():
    c = cf.CalibrationFile(robot_id="r")
    with pytest.raises(cf.CalibrationImplausible):
        c.set("payload", "mass", 1e9, 0.1, "kg", "payload")


def test_robot_id_is_checked_wherever_a_file_is_loaded(tmp_path, capsys):
    p = tmp_path / "calib.toml"
    cf.save(_cal("puma560-lab1"), p)                  # another robot's file
    code, _, err = run(capsys, "simulate", "--controller", "ct", "--trajectory", "circle",
                       "--calibration", str(p))
    assert code == 2 and "puma560-lab1" in err
    code, _, err = run(capsys, "hil", "--controller", "pd", "--trajectory", "circle",
                       "--calibration", str(p))
    assert code == 2 and "emulator-default-seed-0" in err and "puma560-lab1" in err
    code, _, err = run(capsys, "hil", "--scenario", "fig-8.16", "--calibration", str(p))
    assert code == 2 and "emulator-default-seed-0" in err and "puma560-lab1" in err
    cf.save(_cal("emulator-default-seed-0"), p)
    assert cf.load(p, robot_id=cf.SIMULATED_ROBOT).robot_id == "emulator-default-seed-0"


def test_attached_arm_away_from_the_start_is_refused_before_enable(capsys):
    """nnctl hil --channel to a bus we did not start (the robot): the start pose is checked as
    in nnctl run's pre-flight, before the drives are enabled (named error, exit 2)."""
    import os
    import signal
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.Popen([sys.executable, "-m", "hil.emulator", "--port", "0", "--period", "0.005",
                          "--q0", "0.0,0.3,-0.5", "--no-ft"], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         env=dict(os.environ, PYTHONPATH=root), start_new_session=True)
    try:
        info = json.loads(p.stdout.readline())
        port = info["endpoints"]["socketcand"]["port"]
        code, _, err = run(capsys, "hil", "--controller", "pd", "--trajectory", "circle",
                           "--cycles", "1", "--channel", f"127.0.0.1:{port}")
        assert code == 2 and "channel" in err and "start" in err and "rad" in err, err
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(10)
        p.stdout.close(), p.stdin.close()
