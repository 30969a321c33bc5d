"""Identified payload and friction reach the controllers' model (issue: Calibration)."""
import json

import numpy as np
import pytest

from firmware_py import calibration_file as cf
from nnctl.main import main
from firmware_py.model import nominal
from firmware_py.model.params import P_KC, P_KV, P_MP
from firmware_py.system.setup import RunSetup
from lab.simulate import simulate


def _identified(robot_id="emulator-default-seed-0"):
    c = cf.CalibrationFile(robot_id=robot_id)
    c.set("encoders", "zero_offset_counts", [3, -4, 5], [0.5] * 3, "counts", "encoders")
    c.set("payload", "mass", 9.71, 0.05, "kg", "payload")
    c.set("payload", "link_masses", [18.0, 10.7], [0.2, 0.1], "kg (M2, M3)", "payload")
    c.set("friction", "coulomb", [4.9, 5.1, 5.05], [0.1] * 3, "N m", "payload")
    c.set("friction", "viscous", [7.9, 8.1, 8.2], [0.1] * 3, "N m s/rad", "payload")
    return c


def test_identified_values_become_the_params(tmp_path):
    p = tmp_path / "c.toml"
    cf.save(_identified(), p)
    par = cf.load(p).robot_params()
    assert par.payload == 9.71 and par.vec[P_MP] == 9.71
    assert par.coulomb == (4.9, 5.1, 5.05) and tuple(par.vec[P_KC:P_KV]) == (4.9, 5.1, 5.05)
    assert par.viscous == (7.9, 8.1, 8.2) and tuple(par.vec[P_KV:]) == (7.9, 8.1, 8.2)
    # everything else is the nominal model's (the link masses are not taken: docs/calibration.md)
    assert par.replace(name=nominal().name, payload=0.0, coulomb=(0.0,) * 3,
                       viscous=(0.0,) * 3) == nominal()
    assert RunSetup("ct", "circle", model=par).controller.model.params is par


def test_a_file_without_payload_values_leaves_the_model_nominal(tmp_path):
    c = cf.CalibrationFile(robot_id="r")
    c.set("encoders", "zero_offset_counts", [3, -4, 5], [0.5] * 3, "counts", "encoders")
    p = tmp_path / "c.toml"
    cf.save(c, p)
    base = nominal()
    assert cf.load(p).robot_params(base) is base
    a = simulate("tdc", "circle", cycles=1)
    b = simulate("tdc", "circle", cycles=1, model=cf.load(p).robot_params())
    assert a == b and "model" not in a                  # bit-identical, same JSON keys


def test_negative_friction_in_a_file_is_refused(tmp_path):
    c = _identified()
    with pytest.raises(cf.CalibrationImplausible, match="friction.viscous"):   # never written
        c.set("friction", "viscous", [7.9, -0.5, 8.2], [0.1] * 3, "N m s/rad", "payload")
    # nor read: the same value in a file with a valid checksum
    c.set("friction", "viscous", [7.9, 0.5, 8.2], [0.1] * 3, "N m s/rad", "payload")
    p = tmp_path / "c.toml"
    cf.save(c, p)
    import hashlib

    body = p.read_text().partition("\n")[2].replace("[7.9, 0.5, 8.2]", "[7.9, -0.5, 8.2]")
    p.write_text(f'checksum = "sha256:{hashlib.sha256(body.encode()).hexdigest()}"\n' + body)
    with pytest.raises(cf.CalibrationImplausible, match="friction.viscous"):
        cf.load(p)


@pytest.fixture(scope="module")
def identified_file(tmp_path_factory):
    """``nnctl calibrate payload --emulator-seed 0``: the real procedure, real drivers."""
    p = tmp_path_factory.mktemp("cal") / "c.toml"
    assert main(["calibrate", "payload", "--emulator-seed", "0", "--out", str(p)]) in (0, 1)
    return p


def test_ct_with_the_identified_model_tracks_far_better(identified_file, capsys):
    par = cf.load(identified_file).robot_params()
    assert par.payload == pytest.approx(10.0, rel=0.05)
    nom = simulate("ct", "circle")["cycles"][1]["E_p"]
    ide = simulate("ct", "circle", model=par)["cycles"][1]["E_p"]
    assert ide < nom / 10, (nom, ide)                   # measured 44.9 -> 1.63 rad^2 (27 x)
    # the CLI: same figure, the model it used in the JSON, nominal run unchanged
    capsys.readouterr()
    assert main(["simulate", "--controller", "ct", "--trajectory", "circle", "--calibration",
                 str(identified_file), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["cycles"][1]["E_p"] == ide and r["model"]["payload"] == par.payload
    assert r["model"]["coulomb"] == list(par.coulomb)


def test_hil_runner_passes_the_model_through(identified_file):
    from hil.runner import run_hil

    par = cf.load(identified_file).robot_params()
    r = run_hil("ct", "circle", cycles=1, transport="virtual", model=par)
    assert r["model"]["payload"] == par.payload
    assert r["cycles"][0]["E_p"] < 0.2 * simulate("ct", "circle", cycles=1)["cycles"][0]["E_p"]


def test_bad_calibration_file_is_exit_2(tmp_path, capsys):
    p = tmp_path / "c.toml"
    p.write_text("not a calibration\n")
    assert main(["simulate", "--controller", "ct", "--trajectory", "circle",
                 "--calibration", str(p)]) == 2
    assert main(["simulate", "--controller", "ct", "--trajectory", "circle",
                 "--calibration", str(tmp_path / "none.toml")]) == 2


def test_deploy_config_takes_the_calibration_toml(tmp_path):
    from firmware_py.config import parse_config
    from firmware_py.system.builder import load_calibration
    from firmware_py.errors import ConfigError

    p = tmp_path / "c.toml"
    cf.save(_identified("puma560-lab1"), p)
    base = '[robot]\nid = "{}"\n[controller]\nname = "ct"\n[calibration]\nfile = "' + str(p) + '"\n'
    cfg = parse_config(base.format("puma560-lab1"))
    cal = load_calibration(cfg)
    assert cal.robot_params().payload == 9.71
    assert cal.drive_calibration().zero_offset_counts == (3.0, -4.0, 5.0)
    with pytest.raises(ConfigError) as e:                # another robot's file
        load_calibration(parse_config(base.format("other-robot")))
    assert e.value.field == "calibration.file"
    p.write_bytes(p.read_bytes()[:-20])                  # cut short
    with pytest.raises(ConfigError) as e:
        parse_config(base.format("puma560-lab1"))
    assert e.value.field == "calibration.file"
