"""nnctl run with a calibration .toml: identified model and the tool-compensated F/T sensor in
the pre-flight (dry run against the emulator process with a tool on its sensor)."""
import subprocess
import sys

from firmware_py import calibration_file as cf
from test_deploy import ENV, config_text, emulator_process

TOOL = (1.25, 0.004, -0.006, 0.07)


def test_dry_run_with_calibration_file_and_tool(tmp_path):
    with emulator_process("--tool", ",".join(map(str, TOOL))) as ep:
        cal = cf.CalibrationFile(robot_id="puma560-lab1")
        cal.set("payload", "mass", 10.1, 0.05, "kg", "payload")
        cal.set("friction", "coulomb", [5.0] * 3, [0.1] * 3, "N m", "payload")
        cal.set("friction", "viscous", [8.0] * 3, [0.1] * 3, "N m s/rad", "payload")
        cal.set("tool", "mass", TOOL[0], 0.001, "kg", "tool")
        cal.set("tool", "cog", TOOL[1:], [1e-4] * 3, "m", "tool")
        cal.set("force_sensor", "bias", [0.0] * 6, [1e-3] * 6, "N, N m", "tool")
        cf.save(cal, tmp_path / "calib.toml")
        text = config_text(tmp_path, ep["socketcand"]["port"])
        text = text.replace("[drivers.ft]\nenabled = false", f'[drivers.ft]\nenabled = true\nport = "{ep["ft"]}"')
        text += f'\n[calibration]\nfile = "{tmp_path / "calib.toml"}"\n'
        (tmp_path / "robot.toml").write_text(text)
        p = subprocess.run([sys.executable, "-m", "nnctl", "run", "--config",
                            str(tmp_path / "robot.toml"), "--dry-run", "--waive-rt"], env=ENV,
                           capture_output=True, text=True, timeout=120)
        out = p.stdout + p.stderr
        assert p.returncode == 0, out
        assert "pre-flight force sensor ok" in out and "tool 1.25 kg" in out, out
        assert "calibrated bias" in out
        assert "pre-flight model" in out and "identified payload 10.1 kg" in out, out
        # another robot's file is refused before anything moves (exit 2)
        cal.robot_id = "another-robot"
        cf.save(cal, tmp_path / "calib.toml")
        p = subprocess.run([sys.executable, "-m", "nnctl", "run", "--config",
                            str(tmp_path / "robot.toml"), "--dry-run", "--waive-rt"], env=ENV,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p.stdout + p.stderr
        assert "Traceback" not in p.stderr
