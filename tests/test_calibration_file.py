"""The calibration file: round trip, atomic write, named errors on bad files."""
import os

import pytest

from firmware_py import calibration_file as cf
from nnctl.main import main


def _cal():
    c = cf.CalibrationFile(robot_id="emulator-default-seed-1")
    c.set("encoders", "zero_offset_counts", [12, -40, 7], [0.5, 0.5, 0.5], "counts", "encoders")
    c.set("amplifiers", "gain", [1.01, 0.99, 1.0], [1e-4] * 3, "", "amplifiers")
    c.set("amplifiers", "offset", [0.1, -0.2, 0.0], [1e-3] * 3, "N m", "amplifiers")
    c.set("payload", "mass", 10.03, 0.07, "kg", "payload")
    return c


def test_round_trip_and_consumers(tmp_path):
    p = tmp_path / "calib.toml"
    cf.save(_cal(), p)
    c = cf.load(p)
    assert c.robot_id == "emulator-default-seed-1"
    assert c.get("payload", "mass").estimate == 10.03
    assert c.get("payload", "mass").uncertainty == 0.07
    dc = c.drive_calibration()
    assert dc.zero_offset_counts == (12.0, -40.0, 7.0)
    assert dc.rated_torque == pytest.approx((101.0, 198.0, 100.0))
    assert c.torque_offset() == [0.1, -0.2, 0.0]
    assert [f for f in os.listdir(tmp_path)] == ["calib.toml"]      # no temporary left


def test_corrupt_truncated_wrong_version(tmp_path):
    p = tmp_path / "calib.toml"
    cf.save(_cal(), p)
    good = p.read_bytes()
    p.write_bytes(good[: len(good) // 2])                   # cut short
    with pytest.raises(cf.CalibrationTruncated):
        cf.load(p)
    cut = good[: good.index(b"\n[payload") + 1]              # cut at a line boundary: valid TOML
    p.write_bytes(cut)
    with pytest.raises(cf.CalibrationTruncated):
        cf.load(p)
    p.write_bytes(good.replace(b"10.03", b"10.04"))          # edited: checksum mismatch
    with pytest.raises(cf.CalibrationTruncated):
        cf.load(p)
    p.write_bytes(b"\xff\xfe garbage")
    with pytest.raises(cf.CalibrationCorrupt):
        cf.load(p)
    p.write_bytes(b"checksum = \nschema = [\n")
    with pytest.raises(cf.CalibrationCorrupt):
        cf.load(p)
    c = _cal()
    text = c.to_toml()
    body = text.partition("\n")[2].replace("schema_version = 1", "schema_version = 2")
    import hashlib

    p.write_text(f'checksum = "sha256:{hashlib.sha256(body.encode()).hexdigest()}"\n' + body)
    with pytest.raises(cf.CalibrationVersionError) as e:
        cf.load(p)
    assert e.value.field == "calibration"
    # a well-formed file with a value of the wrong shape
    body = text.partition("\n")[2].replace("estimate = [12.0, -40.0, 7.0]", "estimate = [12.0, -40.0]")
    body = body.replace("uncertainty = [0.5, 0.5, 0.5]", "uncertainty = [0.5, 0.5]")
    p.write_text(f'checksum = "sha256:{hashlib.sha256(body.encode()).hexdigest()}"\n' + body)
    with pytest.raises(cf.CalibrationImplausible, match="3 value"):     # the shape of RANGES
        cf.load(p)


def test_interrupted_write_keeps_previous(tmp_path):
    p = tmp_path / "calib.toml"
    cf.save(_cal(), p)
    before = p.read_bytes()
    c = _cal()
    c.set("payload", "mass", 49.0, 1.0, "kg")         # (inside the physical range 0..50 kg)

    def boom(tmp):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cf.save(c, p, _before_replace=boom)
    assert p.read_bytes() == before
    assert os.listdir(tmp_path) == ["calib.toml"]


def test_cli_refuses_bad_files_and_interrupted_run_keeps_file(tmp_path, monkeypatch, capsys):
    p = tmp_path / "calib.toml"
    p.write_text("schema_version = 7\n")
    assert main(["calibrate", "encoders", "--out", str(p), "--json"]) == 2
    assert "calibration" in capsys.readouterr().err
    assert main(["hil", "--controller", "pd", "--trajectory", "circle",
                 "--calibration", str(p)]) == 2
    c = _cal()
    c.robot_id = "emulator-default-seed-0"
    cf.save(c, p)
    before = p.read_bytes()
    import calibration.encoders as enc

    def dies(s, **kw):
        s.hold(0.05)
        raise KeyboardInterrupt

    monkeypatch.setattr(enc, "home", dies)
    assert main(["calibrate", "encoders", "--out", str(p)]) == 130
    assert p.read_bytes() == before
    assert main(["calibrate", "encoders", "--out", str(p), "--emulator-seed", "5"]) == 2  # robot_id
    assert main(["calibrate", "nothing", "--out", str(p)]) == 2
