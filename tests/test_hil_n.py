"""HIL with n CiA 402 nodes (issue 19, item 4 and 5): ``nnctl hil --robot puma560`` runs the
6-joint PUMA 560 in lockstep against the emulator's 6 drives through the same builder,
executive and safety layer as the 3-link arm, and tracks as ``nnctl simulate --robot puma560``
does; the deployment validator's bus-load refusal applies to the n-node bus."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytest.importorskip("pinocchio")

from firmware_py.config import validate  # noqa: E402
from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.model import robots  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: second-cycle E_p of `nnctl simulate --robot puma560 --controller rct1` (docs/arms.md)
SIMULATE_E_P = 2.864e-06


def _urdf(name):
    return os.path.join(os.path.dirname(robots.__file__), f"{name}.urdf")


def _doc(robot, rate, **can):
    return {"robot": {"id": "emulator", "urdf": _urdf(robot)},
            "controller": {"name": "rct1", "trajectory": "circle", "rate_hz": rate},
            "drivers.can": {"interface": "socketcand", **can}}


def test_puma560_lockstep_hil_tracks_as_simulate_with_six_nodes():
    # with the limits on (the URDF's) and the safe start they bring (init="quiet", as for
    # 3 links): the zero start's transient passed 16 rad/s (VELOCITY_LIMIT at cycle 7)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run([sys.executable, "-m", "nnctl", "hil", "--robot", "puma560",
                        "--controller", "rct1", "--cycles", "2", "--json",
                        "--quiet"], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=850)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout)
    assert r["joints"] == 6 and r["robot"] == "puma560" and "safe_stop" not in r
    assert r["drives"]["node_ids"] == [1, 2, 3, 4, 5, 6]
    assert r["hil"]["emulator_node_ids"] == [1, 2, 3, 4, 5, 6]
    assert r["hil"]["clock"] == "lockstep" and r["T"] == 0.005
    assert r["hil"]["cycles_run"] == 1600 and r["loop"]["missed"] == 0
    assert r["bus"]["frames_lost"] == 0
    assert len(r["peak_torque"]["value"]) == 6
    assert r["limits"]["relaxed"] is False and r["diagnostics"]["init"] == "quiet"
    assert max(r["peak_torque"]["value"]) < 200.0        # no start-up transient
    assert r["drives"]["calibration"]["rated_torque"] == pytest.approx([1000.0 / 3] * 6)
    e_p = r["cycles"][1]["E_p"]
    assert SIMULATE_E_P / 2 <= e_p <= 2 * SIMULATE_E_P, e_p


def test_bus_load_over_100_percent_is_refused_for_a_real_bus():
    """7 nodes at 1 kHz on 1 Mbit/s (143.7 % without stuff bits, with the mapping planned for
    1 kHz: the statusword TPDO on every 10th SYNC): refused for a deployment and a real-time
    HIL run; a lockstep HIL run (no bus timing) gets a warning saying so."""
    with pytest.raises(ConfigError) as e:
        validate(_doc("panda", 1000.0))
    assert e.value.field == "drivers.can" and "143.7 %" in str(e.value.value)
    cfg = validate(_doc("panda", 1000.0), bus_timing=False)
    assert any("143.7 %" in w and "lockstep" in w for w in cfg.warnings)
    assert cfg.override({"controller": {"cycles": 1}}).bus_timing is False
    ok = validate(_doc("panda", 400.0))               # 93.7 % worst case: fits
    assert ok.node_ids() == tuple(range(1, 8)) and ok.joints == 7


def test_robot_urdf_config_is_sized_from_the_urdf():
    """[robot] urdf: nnctl hil and nnctl run accept it; the plan, limits and drives have n."""
    from firmware_py.system import builder

    cfg = validate(_doc("puma560", 200.0, node_ids=[11, 12, 13, 14, 15, 16]))
    opts = cfg.hil_options()                          # no longer refused by name
    assert opts["node_ids"] == (11, 12, 13, 14, 15, 16)
    safety = cfg.safety_config()
    assert safety.joints == 6 and safety.qd_max == (10.0,) * 6
    assert safety.tau_max == pytest.approx((1000.0,) * 6)
    cal = builder.drive_calibration(cfg, None)
    assert cal.joints == 6 and cal.rated_torque == pytest.approx((1000.0 / 3,) * 6)
    with pytest.raises(ConfigError, match="drivers.can.node_ids"):
        validate(_doc("puma560", 200.0, node_ids=[1, 2, 3]))
