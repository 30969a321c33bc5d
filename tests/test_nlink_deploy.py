"""An arm from a URDF in the deployment TOML ([robot] urdf) and the bus-load check over n nodes.

* ``robot.urdf`` is parsed on load: a bad URDF is refused with the URDF's named error under the
  field ``robot.urdf``; what must match the joint count (kp/kd, node_ids, [[drivers.can.nodes]],
  the scheme) is checked against it; nnctl hil / run size their wiring from it.
* The bus load of the bus description (SYNC + every node's PDOs per cycle, heartbeats) is
  refused over 100 % without stuff bits and warned about over 100 % with worst-case stuffing.
"""
from __future__ import annotations

import os

import pytest
from hypothesis import given, settings, strategies as st

from drivers import can_timing as ct
from drivers.canopen_config import bus_load, check_bus_load, default_nodes
from firmware_py.config import parse_config
from firmware_py.errors import ConfigError

ROBOTS = os.path.join(os.path.dirname(__file__), "..", "firmware_py", "model", "robots")
PANDA = os.path.abspath(os.path.join(ROBOTS, "panda.urdf"))


def toml(robot="", controller='name = "rct1"', can=""):
    return (f'[robot]\nid = "arm"\n{robot}\n[controller]\n{controller}\n'
            + (f"[drivers.can]\n{can}\n" if can else ""))


def test_default_three_link_config_has_three_joints_and_no_bus_warning():
    cfg = parse_config(toml())
    assert cfg.joints == 3 and cfg.warnings == ()


needs_pin = pytest.mark.skipif(__import__("importlib").util.find_spec("pinocchio") is None,
                               reason="needs pinocchio")


@needs_pin
def test_urdf_sets_the_joint_count_and_gains_follow_it():
    cfg = parse_config(toml(f'urdf = "{PANDA}"', 'name = "rct1"\nrate_hz = 200\nkp = [625]\n'
                                                 'kd = [50]'))
    assert cfg.joints == 7
    g = cfg.gains()
    assert g.kp.shape == (7,) and g.kd.shape == (7,)
    parse_config(toml(f'urdf = "{PANDA}"', 'name = "pd"\nkp = [1, 2, 3, 4, 5, 6, 7]\n'
                                           'kd = [1, 2, 3, 4, 5, 6, 7]'))


@needs_pin
@pytest.mark.parametrize("controller, can, field", [
    ('name = "pd"\nkp = [1, 2, 3]\nkd = [1, 2, 3]', "", "controller.kp"),
    ('name = "craig"', "", "controller.name"),
    ('name = "rct1"\ntrajectory = "rectangular"', "", "controller.trajectory"),
    ('name = "rct1"', "node_ids = [1, 2, 3]", "drivers.can.node_ids"),
])
def test_what_must_match_the_urdf_is_refused_by_name(controller, can, field):
    with pytest.raises(ConfigError) as e:
        parse_config(toml(f'urdf = "{PANDA}"', controller, can))
    assert e.value.field == field


@needs_pin
def test_a_bad_urdf_in_the_config_is_refused_with_its_named_error(tmp_path):
    from firmware_py.model.urdf import FloatingBaseError

    bad = tmp_path / "float.urdf"
    bad.write_text('<?xml version="1.0"?><robot name="f"><link name="a"/><link name="b">'
                   '<inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" '
                   'iyz="0" izz="1"/></inertial></link><joint name="j" type="floating">'
                   '<parent link="a"/><child link="b"/></joint></robot>')
    with pytest.raises(FloatingBaseError) as e:
        parse_config(toml(f'urdf = "{bad}"'))
    assert e.value.field == "robot.urdf"
    with pytest.raises(ConfigError) as e:
        parse_config(toml(f'urdf = "{tmp_path / "missing.urdf"}"'))
    assert e.value.field == "robot.urdf"


@needs_pin
def test_the_wiring_takes_an_arm_from_a_urdf_sized_n():
    """nnctl hil / nnctl run accept it (issue 19 item 5): n node ids, the URDF's limits."""
    cfg = parse_config(toml(f'urdf = "{PANDA}"', 'name = "rct1"\nrate_hz = 200'))
    assert cfg.hil_options()["node_ids"] == tuple(range(1, 8))
    assert cfg.safety_config().joints == 7


@needs_pin
def test_seven_nodes_at_1_khz_on_one_1_mbit_bus_are_refused():
    """The Panda's 7 joints, one node each (node ids 1..7 by default), standard mapping (at
    1 kHz its statusword TPDO on every 10th SYNC: still 143.7 % without stuff bits)."""
    with pytest.raises(ConfigError) as e:
        parse_config(toml(f'urdf = "{PANDA}"', 'name = "pd"\nrate_hz = 1000'))
    assert e.value.field == "drivers.can" and "143.7 %" in e.value.value
    with pytest.raises(ConfigError) as e:
        parse_config(toml(f'urdf = "{PANDA}"', 'name = "pd"\nrate_hz = 200',
                          "bitrate = 250000"))
    assert e.value.field == "drivers.can"


@needs_pin
def test_seven_nodes_at_1_mbit_fit_400_hz_and_500_hz_only_without_stuffing():
    ids = "node_ids = [11, 12, 13, 14, 15, 16, 17]"
    ok = parse_config(toml(f'urdf = "{PANDA}"', 'name = "pd"\nrate_hz = 400', ids))
    assert ok.warnings == ()
    w = parse_config(toml(f'urdf = "{PANDA}"', 'name = "pd"\nrate_hz = 500', ids)).warnings
    assert len(w) == 1 and "worst-case stuffing" in w[0]


def test_three_nodes_at_1_khz_fit_with_the_statusword_on_every_10th_sync():
    """Every TPDO on every SYNC: 103.2 % with worst-case stuffing at 1 kHz (a warning); the
    mapping planned for 1 kHz (TPDO2 on every 10th SYNC) is 77.5 % (no warning)."""
    three = [{"node_id": n} for n in (1, 2, 3)]
    every = [dict(t, tpdo_transmission=[1, 1]) for t in three]
    cfg = parse_config(toml(controller='name = "pd"\nrate_hz = 1000'))
    assert cfg.warnings == ()
    r = bus_load(default_nodes((1, 2, 3), 1000.0), 1000.0, 1_000_000)
    assert round(r["worst_pct"], 1) == 77.5 and round(r["nominal_pct"], 1) == 64.3
    assert [s.tpdo_every(1) for s in default_nodes((1, 2, 3), 1000.0)] == [10, 10, 10]
    assert [s.tpdo_every(1) for s in default_nodes((1, 2, 3), 500.0)] == [1, 1, 1]
    from drivers.canopen_config import node_spec

    full = [node_spec(t, f"n[{i}]") for i, t in enumerate(every)]
    assert round(bus_load(full, 1000.0, 1_000_000)["worst_pct"], 1) == 103.2
    assert node_spec(dict(three[0], tpdo_transmission=[1, 10])).tpdo_every(1) == 10
    with pytest.raises(ConfigError) as e:       # position and velocity: every SYNC
        node_spec(dict(three[0], tpdo_transmission=[2, 1]), "n[0]")
    assert e.value.field == "n[0].tpdo_transmission[0]"
    with pytest.raises(ConfigError) as e:
        node_spec(dict(three[0], tpdo_transmission=[1, 241]), "n[0]")
    assert e.value.field == "n[0].tpdo_transmission" and "1..240" in e.value.allowed


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 30), rate=st.floats(10.0, 2000.0), bitrate=st.sampled_from(ct.BITRATES))
def test_bus_load_of_the_standard_mapping_is_the_bus_budget(n, rate, bitrate):
    """Two independent sums of the same frames: the bus description's (sizes from the EDS) and
    the budget's (the standard DLCs)."""
    r = bus_load(default_nodes(range(1, n + 1)), rate, bitrate)
    b = ct.bus_budget((rate,), bitrate=bitrate, n_nodes=n, samples=1)
    assert r["bits_per_cycle"]["nominal"] == b["bits_per_cycle"]["nominal"]
    assert r["bits_per_cycle"]["worst"] == b["bits_per_cycle"]["worst"]
    assert r["worst_pct"] == pytest.approx(b["rates"][f"{rate:g}"]["worst_pct"], rel=1e-12)
    refused = r["nominal_pct"] > 100.0
    try:
        check_bus_load(default_nodes(range(1, n + 1)), rate, bitrate)
        assert not refused
    except ConfigError:
        assert refused


def test_larger_pdos_raise_the_load_by_their_bits():
    a = ct.cycle_load([((8, 4), (4,), None)], 100.0)
    b = ct.cycle_load([((8, 8), (4,), None)], 100.0)
    assert b["bits_per_cycle"]["nominal"] - a["bits_per_cycle"]["nominal"] == 32
