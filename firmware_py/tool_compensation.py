"""Tool-gravity compensation of the wrist F/T sensor: force controllers see the contact only.

The sensor carries the tool, so it reads the tool's weight (and a bias) on top of the contact
wrench; ``nnctl calibrate tool`` measures the tool's mass m and centre of gravity r (sensor
frame: x along link 3, y along the joint-2/3 axis, z = x cross y; see
:func:`firmware_py.model.kinematics.sensor_rotation`). In that frame the weight is

    F_g = m R(q)^T (0, 0, -g) = -m g (sin q23, 0, cos q23),   T_g = r x F_g,

a function of the joint angles only (q1 turns about gravity). :class:`ToolCompensation` wraps
an :class:`~drivers.base.Encoder` and a :class:`~drivers.base.ForceSensor` of any transport:
its :attr:`~ToolCompensation.encoder` passes every read through and keeps q; its
:attr:`~ToolCompensation.force_sensor` returns ``raw - offset - W_g(q)`` with q from the last
encoder read (the executive reads the encoder first every cycle). Per cycle it allocates
nothing (one compiled kernel writing into the caller's buffer).

``offset`` is what else the sensor adds: the calibration file's ``force_sensor.bias`` when the
sensor's own tare is cleared (how the tool procedure measured it), or, after
:meth:`ToolCompensation.tare` at a pose q0, ``-W_g(q0)``: the sensor-side tare then has removed
the bias *and* the tool's weight at q0, so only the change of the weight is left to subtract.

Use (HIL force runs, ``nnctl run``)::

    from firmware_py.tool_compensation import compensate_hardware
    hw = compensate_hardware(Hardware(ds, amp, sensor), calibration_file)   # unchanged if no tool
"""
from __future__ import annotations

import math

import numpy as np

from drivers.base import Encoder, ForceSensor, Hardware
from firmware_py._jit import jit
from firmware_py.errors import ConfigError

# layout of the packed tool vector the kernel reads
T_M, T_RX, T_RY, T_RZ, T_G = range(5)


@jit
def _weight(tool, q):
    """(F_x, F_z) of the tool's weight in the sensor frame (F_y = 0)."""
    m, g = tool[0], tool[4]
    s23 = math.sin(q[1] + q[2])
    c23 = math.cos(q[1] + q[2])
    return -m * g * s23, -m * g * c23


@jit
def tool_gravity_wrench(tool, q, out):
    """out[0:6] <- the tool's gravity wrench in the sensor frame at joint angles q."""
    fx, fz = _weight(tool, q)
    rx, ry, rz = tool[1], tool[2], tool[3]
    out[0] = fx
    out[1] = 0.0
    out[2] = fz
    out[3] = ry * fz              # r x F with F_y = 0
    out[4] = rz * fx - rx * fz
    out[5] = -ry * fx


@jit
def subtract_tool_wrench(tool, offset, q, wrench):
    """wrench <- wrench - offset - W_g(q), in place (no temporaries)."""
    fx, fz = _weight(tool, q)
    rx, ry, rz = tool[1], tool[2], tool[3]
    wrench[0] -= offset[0] + fx
    wrench[1] -= offset[1]
    wrench[2] -= offset[2] + fz
    wrench[3] -= offset[3] + ry * fz
    wrench[4] -= offset[4] + rz * fx - rx * fz
    wrench[5] -= offset[5] - ry * fx


class _PoseEncoder(Encoder):
    """The wrapped encoder; keeps a copy of q for the force sensor (attributes pass through)."""

    def __init__(self, encoder, q_store):
        self._enc = encoder
        self._q = q_store
        self.reads = 0

    def read(self, q_out, qd_out):
        seq = self._enc.read(q_out, qd_out)
        if seq >= 0:
            np.copyto(self._q, q_out)
            self.reads = 1      # a constant: no int allocation per cycle
        return seq

    def close(self):
        self._enc.close()

    def __getattr__(self, name):           # stamp, fault, calibration, ... of the real driver
        if name.startswith("__") or name in ("_enc", "_q"):
            raise AttributeError(name)
        return getattr(self._enc, name)


class _CompensatedSensor(ForceSensor):
    def __init__(self, sensor, owner):
        self._sensor = sensor
        self._owner = owner

    def read(self, wrench_out):
        seq = self._sensor.read(wrench_out)
        if seq >= 0:
            o = self._owner
            subtract_tool_wrench(o.tool, o.offset, o.q, wrench_out)
        return seq

    def tare(self, *args, **kwargs):
        self._owner.tare(*args, **kwargs)

    def close(self):
        self._sensor.close()

    def __getattr__(self, name):           # stats, clear_tare, ... of the real sensor
        if name.startswith("__") or name in ("_sensor", "_owner"):
            raise AttributeError(name)
        return getattr(self._sensor, name)


class ToolCompensation:
    """An encoder and a force sensor whose reading has the tool's gravity wrench (and the
    sensor's bias) taken out. ``mass`` kg, ``cog`` m (sensor frame), ``bias`` (6, N and N m;
    None: zero, e.g. a sensor that is tared with :meth:`tare`). ``q``: the (3,) array a driver
    keeps its latest joint angles in (e.g. ``CanDriveSet.q``), read directly instead of through
    :attr:`encoder` (a runner that builds its own Hardware from the driver)."""

    def __init__(self, encoder, sensor, mass: float, cog, *, g: float = 9.81, bias=None, q=None):
        mass, g = float(mass), float(g)
        if not (math.isfinite(mass) and mass > 0):
            raise ConfigError("tool.mass", mass, "a finite mass > 0 kg")
        cog = tuple(float(x) for x in cog)
        if len(cog) != 3 or not all(math.isfinite(x) and abs(x) < 2.0 for x in cog):
            raise ConfigError("tool.cog", cog, "three finite coordinates within 2 m of the sensor")
        if not (math.isfinite(g) and g >= 0):
            raise ConfigError("g", g, "a finite number >= 0")
        off = np.zeros(6) if bias is None else np.array(bias, float)
        if off.shape != (6,) or not np.all(np.isfinite(off)):
            raise ConfigError("force_sensor.bias", bias, "six finite numbers (N, N m)")
        self.tool = np.array([mass, *cog, g])
        self.offset = off
        if q is not None and (not isinstance(q, np.ndarray) or q.shape != (3,)
                              or q.dtype != np.float64):
            raise ConfigError("q", q, "the driver's (3,) float64 joint-angle array")
        self.q = np.zeros(3) if q is None else q
        self.encoder = _PoseEncoder(encoder, self.q)
        if q is not None:
            self.encoder.reads = 1          # the driver's array always holds a pose
        self.force_sensor = _CompensatedSensor(sensor, self)
        self._raw = sensor

    @property
    def mass(self) -> float:
        return float(self.tool[T_M])

    @property
    def cog(self) -> tuple:
        return tuple(float(x) for x in self.tool[T_RX:T_RZ + 1])

    def tare(self, *args, q=None, **kwargs) -> None:
        """Tare the sensor (its own tare: bias plus the tool's weight at this pose go) at the
        pose ``q`` (default: the last encoder read); from then on only the change of the weight
        is subtracted. A set-up step, not a loop call."""
        if q is None:
            if not self.encoder.reads:
                raise ConfigError("tare", "before any encoder read",
                                  "a tare after the encoder has been read (the pose is needed)")
            q = self.q
        q = np.array(q, float)
        self._raw.tare(*args, **kwargs)
        self.tared_at(q)

    def tared_at(self, q) -> None:
        """The sensor has been tared (its own tare, by someone else) at the pose ``q``: the
        offset becomes ``-W_g(q)``, the weight the tare took out. A set-up step."""
        tool_gravity_wrench(self.tool, np.array(q, float), self.offset)
        np.negative(self.offset, out=self.offset)

    @classmethod
    def from_calibration(cls, cal, encoder, sensor, *, g: float = 9.81, use_bias: bool = True):
        """From a :class:`firmware_py.calibration_file.CalibrationFile` with ``tool.mass`` and ``tool.cog``
        (None if it has none). ``use_bias``: also subtract ``force_sensor.bias`` (for a sensor
        whose own tare is cleared, as in the procedure)."""
        t = cal.tool()
        if t is None:
            return None
        return cls(encoder, sensor, t[0], t[1], g=g,
                   bias=cal.force_bias() if use_bias else None)


def compensate_hardware(hw: Hardware, cal, *, g: float = 9.81, use_bias: bool = True) -> Hardware:
    """``hw`` with its encoder and force sensor wrapped by :class:`ToolCompensation` built from
    the calibration file ``cal`` (a :class:`~firmware_py.calibration_file.CalibrationFile` or a path);
    ``hw`` itself when it has no force sensor or the file has no tool values. The amplifier is
    untouched. For the HIL force runner and ``nnctl run``."""
    if hw.force_sensor is None or cal is None:
        return hw
    if not hasattr(cal, "tool"):
        from firmware_py.calibration_file import load

        cal = load(cal)
    comp = ToolCompensation.from_calibration(cal, hw.encoder, hw.force_sensor, g=g,
                                             use_bias=use_bias)
    if comp is None:
        return hw
    out = Hardware(comp.encoder, hw.amplifier, comp.force_sensor)
    out.tool_compensation = comp
    return out
