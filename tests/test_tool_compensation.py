"""Tool-gravity compensation of the F/T sensor (firmware_py/tool_compensation.py) and the tool
procedure over the emulator process (issue: Calibration)."""
import functools
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import calibration_file as cf
from hil.calibration_campaign import TOL, run
from drivers.base import Hardware
from drivers.memory import MemoryAmplifier, MemoryEncoder, MemoryForceSensor
from firmware_py.tool_compensation import (ToolCompensation, compensate_hardware,
                                       subtract_tool_wrench, tool_gravity_wrench)
from firmware_py.errors import ConfigError
from firmware_py.model.kinematics import sensor_rotation
from hil.imperfections import add_tool_wrench

SEED = 5
ANGLE = st.floats(-math.pi, math.pi, allow_nan=False)
POSE = st.tuples(ANGLE, ANGLE, ANGLE)


@functools.lru_cache(maxsize=1)
def _tool_calibration():
    """``nnctl calibrate tool --transport socketcand``: the real drivers against the emulator
    process with the tool of SEED mounted (``--tool``); (rows, file, hidden imperfections)."""
    from hil.imperfections import Imperfections, draw_tool

    cal = cf.CalibrationFile(robot_id="t")
    rows = run("tool", cal, seed=SEED, transport="socketcand")
    return rows, cal, Imperfections.seeded(SEED, "default", **draw_tool(SEED))


def test_tool_procedure_over_the_emulator_process():
    rows, cal, hid = _tool_calibration()
    by = {r["name"]: r for r in rows}
    assert abs(by["tool_mass"]["estimate"] / hid.tool_mass - 1) <= 0.03          # the 3 %
    for i, ax in enumerate("xyz"):
        assert abs(by[f"tool_cog[{ax}]"]["estimate"] - hid.tool_cog[i]) <= TOL["tool_cog_m"]
    assert all(r["ok"] for r in rows)
    assert cal.tool()[0] == by["tool_mass"]["estimate"]


@settings(max_examples=200, deadline=None)
@given(POSE, st.floats(0.1, 5.0), st.tuples(*[st.floats(-0.1, 0.1)] * 3))
def test_kernel_equals_the_emulators_tool_model_and_its_reference(q, m, r):
    q = np.array(q)
    ref = np.zeros(6)
    add_tool_wrench(q, m, r, 9.81, ref)                  # the emulator's (independent) code
    tool = np.array([m, *r, 9.81])
    w, w_py = np.zeros(6), np.zeros(6)
    tool_gravity_wrench(tool, q, w)
    tool_gravity_wrench.py_func(tool, q, w_py)
    assert np.allclose(w, ref, atol=1e-12) and np.allclose(w_py, ref, atol=1e-12)
    # and it is m R^T g with the sensor's rotation (x along link 3)
    assert np.allclose(w[:3], m * sensor_rotation(q).T @ np.array([0, 0, -9.81]), atol=1e-12)
    a, b = ref.copy(), ref.copy()
    off = np.linspace(-1, 1, 6)
    subtract_tool_wrench(tool, off, q, a)
    subtract_tool_wrench.py_func(tool, off, q, b)
    assert np.allclose(a, -off, atol=1e-12) and np.allclose(b, -off, atol=1e-12)


def _rig(cal, hid, q):
    """Memory drivers at a static pose q; the sensor reads bias + the tool's weight (the
    emulator's model with the *hidden* tool) + a contact wrench the test sets."""
    arm = SimpleNamespace(q=np.array(q, float), qd=np.zeros(3), tau_cmd=np.zeros(3))
    source = np.zeros(6)
    hw = Hardware(MemoryEncoder(arm), MemoryAmplifier(arm), MemoryForceSensor(source))

    def sense(contact):
        source[:] = np.array(hid.ft_bias) + contact
        add_tool_wrench(arm.q, hid.tool_mass, hid.tool_cog, 9.81, source)

    return compensate_hardware(hw, cal), sense


@settings(max_examples=40, deadline=None)
@given(POSE, st.tuples(*[st.floats(-50, 50)] * 3 + [st.floats(-3, 3)] * 3))
def test_compensated_wrench_is_zero_hanging_free_and_the_contact_in_contact(q, contact):
    _, cal, hid = _tool_calibration()
    hw, sense = _rig(cal, hid, q)
    assert hw.tool_compensation is not None
    qb, qdb, w = np.zeros(3), np.zeros(3), np.zeros(6)
    sense(np.zeros(6))
    raw = np.zeros(6)
    hw.tool_compensation._raw.read(raw)
    weight = np.linalg.norm(raw[:3] - np.array(hid.ft_bias[:3]))
    assert weight == pytest.approx(hid.tool_mass * 9.81)                 # the weight is there
    hw.encoder.read(qb, qdb)              # the executive's order: encoder, then force sensor
    hw.force_sensor.read(w)
    # free: what is left is the calibration's error (mass ~1e-4 relative, CoG ~0.1 mm, bias ~mN)
    assert np.all(np.abs(w[:3]) < 0.02) and np.all(np.abs(w[3:]) < 0.002), w
    c = np.array(contact)
    sense(c)
    hw.encoder.read(qb, qdb)
    hw.force_sensor.read(w)
    assert np.allclose(w, c, atol=0.02), (w, c)


def test_tare_at_a_pose_then_only_the_change_of_the_weight_is_subtracted():
    _, cal, hid = _tool_calibration()
    q0, q1 = np.array([0.2, 0.3, -0.4]), np.array([0.2, -0.9, 1.7])
    arm = SimpleNamespace(q=q0.copy(), qd=np.zeros(3))
    source = np.zeros(6)

    class TaringSensor(MemoryForceSensor):           # a sensor-side tare (bias + weight at q0)
        tared = np.zeros(6)

        def read(self, out):
            seq = super().read(out)
            out -= self.tared
            return seq

        def tare(self, samples=50):
            self.tared = self.source.copy()

    sensor = TaringSensor(source)
    comp = ToolCompensation(MemoryEncoder(arm), sensor, *cal.tool())   # no bias: tared instead
    with pytest.raises(ConfigError):
        comp.tare()                                  # no pose known yet
    q, qd, w = np.zeros(3), np.zeros(3), np.zeros(6)
    source[:] = hid.ft_bias
    add_tool_wrench(q0, hid.tool_mass, hid.tool_cog, 9.81, source)
    comp.encoder.read(q, qd)
    comp.force_sensor.tare()
    arm.q[:] = q1                                     # move: the weight turns in the sensor frame
    source[:] = hid.ft_bias
    add_tool_wrench(q1, hid.tool_mass, hid.tool_cog, 9.81, source)
    comp.encoder.read(q, qd)
    comp.force_sensor.read(w)
    assert np.all(np.abs(w) < 0.02), w
    plain = np.zeros(6)
    sensor.read(plain)
    assert np.linalg.norm(plain[:3]) > 0.5 * hid.tool_mass * 9.81  # without: the weight's change


def test_no_tool_values_or_no_sensor_leaves_the_hardware_alone(tmp_path):
    arm = SimpleNamespace(q=np.zeros(3), qd=np.zeros(3), tau_cmd=np.zeros(3))
    hw = Hardware(MemoryEncoder(arm), MemoryAmplifier(arm), MemoryForceSensor())
    c = cf.CalibrationFile(robot_id="t")
    c.set("payload", "mass", 10.0, 0.1, "kg", "payload")
    assert compensate_hardware(hw, c) is hw
    assert compensate_hardware(Hardware(hw.encoder, hw.amplifier), c).force_sensor is None
    c.set("tool", "mass", 1.2, 0.001, "kg", "tool")
    c.set("tool", "cog", [0.0, 0.01, 0.05], [1e-4] * 3, "m", "tool")
    p = tmp_path / "c.toml"
    cf.save(c, p)
    hw2 = compensate_hardware(hw, str(p))          # a path works too
    assert hw2 is not hw and hw2.amplifier is hw.amplifier
    assert hw2.tool_compensation.mass == 1.2
    with pytest.raises(ConfigError):
        ToolCompensation(hw.encoder, hw.force_sensor, 0.0, (0, 0, 0))
    with pytest.raises(ConfigError):
        ToolCompensation(hw.encoder, hw.force_sensor, 1.0, (0, 0, float("nan")))


def test_compensated_read_allocates_nothing():
    from test_ring import _growth

    _, cal, hid = _tool_calibration()
    hw, sense = _rig(cal, hid, (0.1, 0.4, -0.3))
    sense(np.zeros(6))
    q, qd, w = np.zeros(3), np.zeros(3), np.zeros(6)
    enc, fs = hw.encoder, hw.force_sensor

    def cycle():
        enc.read(q, qd)
        fs.read(w)

    assert _growth(cycle, 2000) == _growth(cycle, 0)


def test_compensation_with_the_real_drivers_over_the_emulator():
    """CAN drives and the serial F/T sensor (virtual bus, sensor pty) with the tool on: the
    compensated wrench is the sensor noise only, the raw one carries the weight."""
    from hil.calibration_campaign import open_session

    _, cal, hid = _tool_calibration()
    with open_session(seed=SEED, ft=True, tool=True, calibration=cal.drive_calibration()) as s:
        raw_sensor = s.sensor
        comp = ToolCompensation.from_calibration(cal, s.ds, s.sensor)
        s.ds, s.sensor = comp.encoder, comp.force_sensor   # the session reads ds, then sensor
        for q in ((0.0, 0.4, 0.2), (0.3, -0.7, 1.1)):
            s.move(q, 0.8, settle=0.5)
            w = np.zeros((40, 6))
            raw = np.zeros(6)
            for k in range(40):
                s.hold(s.T)
                w[k] = s.wrench
            raw_sensor.read(raw)
            m = w.mean(0)
            assert np.all(np.abs(m[:3]) < 0.05) and np.all(np.abs(m[3:]) < 0.005), m
            assert np.linalg.norm(raw[:3] - np.array(hid.ft_bias[:3])) > 0.9 * hid.tool_mass * 9.81


def test_emulator_tool_option_is_validated():
    from hil.emulator import _tool_from_args

    assert _tool_from_args(SimpleNamespace(tool=None)) == {}
    assert _tool_from_args(SimpleNamespace(tool="1.5,0,0.01,0.05")) == {
        "tool_mass": 1.5, "tool_cog": (0.0, 0.01, 0.05)}
    for bad in ("1.5,0,0", "0,0,0,0", "x,0,0,0", "1,nan,0,0"):
        with pytest.raises(ConfigError) as e:
            _tool_from_args(SimpleNamespace(tool=bad))
        assert e.value.field == "tool"
