"""URDF loading: the shipped arms load; every URDF the firmware cannot run is refused with a
named error (a ConfigError: one line naming the link or joint, exit 2 at the CLI)."""
from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.model import robots, urdf  # noqa: E402

INERTIAL = ('<inertial><origin xyz="0.1 0 0"/><mass value="1"/>'
            '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial>')


def link(name, inertial=INERTIAL):
    return f'<link name="{name}">{inertial}</link>'


def joint(name, parent, child, kind="revolute", extra=""):
    lim = '<limit lower="-3" upper="3" effort="10" velocity="2"/>' if kind in (
        "revolute", "prismatic") else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>{lim}{extra}</joint>')


def robot(*parts):
    return '<?xml version="1.0"?><robot name="t">' + "".join(parts) + "</robot>"


GOOD = [link("base", ""), link("l1"), link("l2"), joint("j1", "base", "l1"),
        joint("j2", "l1", "l2", "prismatic")]


def test_a_good_two_joint_arm_loads():
    a = urdf.from_xml(robot(*GOOD))
    assert a.n == 2 and a.joints == ("j1", "j2") and a.tip == "l2"
    assert a.P[16] == 0.0 and a.P[16 + 27] == 1.0          # revolute, prismatic


@pytest.mark.parametrize("name", robots.ROBOTS)
def test_shipped_robots_load(name):
    a = robots.arm(name)
    assert a.n == {"puma3": 3, "puma560": 6, "panda": 7}[name]
    assert np.all(np.isfinite(a.P))


def _refused(cls, text, *words):
    with pytest.raises(cls) as e:
        urdf.from_xml(text)
    assert isinstance(e.value, ConfigError)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, msg
    return msg


def test_branching_tree_is_refused():
    _refused(urdf.NonSerialError, robot(*GOOD, link("l3"), joint("j3", "l1", "l3")),
             "link l1", "moving branches")


def test_a_link_with_two_parents_is_refused():
    _refused(urdf.NonSerialError, robot(*GOOD, joint("j3", "base", "l2")), "link l2", "parents")


def test_two_roots_are_refused():
    _refused(urdf.NonSerialError, robot(*GOOD, link("island")), "root")


def test_floating_base_is_refused():
    _refused(urdf.FloatingBaseError, robot(link("world", ""), *GOOD,
                                            joint("free", "world", "base", "floating")),
             "joint free", "floating")


@pytest.mark.parametrize("kind", ["continuous", "planar", "screw"])
def test_other_joint_types_are_refused(kind):
    parts = [link("base", ""), link("l1"), joint("j1", "base", "l1", kind)]
    _refused(urdf.JointTypeError, robot(*parts), "joint j1 type", kind)


def test_mimic_joint_is_refused():
    parts = GOOD[:-1] + [joint("j2", "l1", "l2", extra='<mimic joint="j1"/>')]
    _refused(urdf.JointTypeError, robot(*parts), "joint j2", "mimic")


def test_missing_inertia_is_refused():
    parts = [link("base", ""), link("l1", ""), link("l2"), joint("j1", "base", "l1"),
             joint("j2", "l1", "l2")]
    _refused(urdf.InertiaError, robot(*parts), "link l1", "no <inertial>")


def test_massless_link_with_a_fixed_heavy_child_is_fine():
    parts = [link("base", ""), link("l1", ""), link("l1b"), link("l2"),
             joint("j1", "base", "l1"), joint("f", "l1", "l1b", "fixed"), joint("j2", "l1b", "l2")]
    assert urdf.from_xml(robot(*parts)).n == 2


@pytest.mark.parametrize("inertia, words", [
    ('ixx="0.01" ixy="0" ixz="0" iyy="-0.02" iyz="0" izz="0.02"', "positive definite"),
    ('ixx="0.01" ixy="0.05" ixz="0" iyy="0.01" iyz="0" izz="0.02"', "positive definite"),
    ('ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"', "positive definite"),
])
def test_non_positive_definite_inertia_is_refused(inertia, words):
    bad = f'<inertial><mass value="1"/><inertia {inertia}/></inertial>'
    parts = [link("base", ""), link("l1"), link("l2", bad), joint("j1", "base", "l1"),
             joint("j2", "l1", "l2")]
    _refused(urdf.InertiaError, robot(*parts), "link l2 inertia", words)


@pytest.mark.parametrize("mass", ["0", "-1", "nan"])
def test_non_positive_mass_is_refused(mass):
    bad = (f'<inertial><mass value="{mass}"/>'
           '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>')
    parts = [link("base", ""), link("l1", bad), joint("j1", "base", "l1")]
    with pytest.raises((urdf.InertiaError, urdf.URDFSyntaxError)) as e:
        urdf.from_xml(robot(*parts))
    assert "link l1" in str(e.value)


def test_malformed_xml_is_refused():
    _refused(urdf.URDFSyntaxError, "<robot><link name='a'></robot>", "well-formed")


def test_no_moving_joint_is_refused():
    _refused(urdf.NonSerialError, robot(link("base", ""), link("l1"),
                                        joint("f", "base", "l1", "fixed")), "revolute or prismatic")


def test_unreadable_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError) as e:
        urdf.from_file(tmp_path / "missing.urdf")
    assert "robot.urdf" in str(e.value)


def test_without_pinocchio_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)
    with pytest.raises(ConfigError) as e:
        urdf.from_xml(robot(*GOOD))
    assert "firmware_py[urdf]" in str(e.value)


def test_shipped_urdfs_are_package_data():
    """A non-editable install (the robot PC) must carry the shipped robots."""
    import fnmatch
    import os
    import tomllib

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "pyproject.toml"), "rb") as f:
        data = tomllib.load(f)["tool"]["setuptools"].get("package-data", {})
    robots = os.path.join(root, "firmware_py", "model", "robots")
    for name in os.listdir(robots):
        if name.endswith(".urdf"):
            rel = "model/robots/" + name
            assert any(fnmatch.fnmatch(rel, p) for p in data.get("firmware_py", [])), rel
