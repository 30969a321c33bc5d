"""The force tasks (docs/force.md): paths along a surface, desired forces, task frames.

The thesis's figures are lost; these are ours, fixed once published. Base frame: the robot
base at the origin, shoulder at z = 0.673 m. The controller is told the nominal surface
shifted by ``xe_error`` along the normal (x'_e = x_e + dx_e, positive = inside the surface).

* ``polish``: Ch. 7 Task 1 (Fig. 7.6): the wall x = 0.55 m, pushed along +x; the tool moves up
  and down, z_d = 0.50 - 0.05 cos(2 pi t / 4 s) (at rest at t = 0), y = 0, force along x.
* ``circle``: Ch. 7 Task 2 (Fig. 7.7): the thesis's 45-degree circle (trajectories.Circle) on
  the tilted plane through its centre, pushed along n = (1, 0, -1)/sqrt 2.
* ``slide``: Ch. 7.10 / 8.2: along the wall x = 0.55 m (flat, crack or sine) at z = 0.50 m,
  y_d from y0 with speed ``speed`` (ramped up over the first 0.5 s); the crack / sine are
  centred at y = 0, which the tool passes at t = 3.5 s (speed 0.1 m/s, y0 = -0.325 m).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.cartesian.table import make_table
from firmware_py.errors import ConfigError, check_positive
from firmware_py.trajectories import Circle

WALL_X = 0.55                       # m: the flat wall / crack wall / sine wall plane x = WALL_X
WALL_Z = 0.50                       # m: height of the tool path along the wall
TASKS = ("polish", "circle", "slide")


def _fd_samples(fd, t):
    if callable(fd):
        f = np.array([float(fd(tk)) for tk in t])
    else:
        f = np.full(len(t), float(fd))
    return f


def fd_7_86(t):
    """(7.86) f_d = 20 + 4 sin(pi t / 4) N."""
    return 20.0 + 4.0 * math.sin(math.pi * t / 4.0)


def fd_7_94(t):
    """(7.94) f_d = 10 + 2 sin(pi t / 4) N."""
    return 10.0 + 2.0 * math.sin(math.pi * t / 4.0)


FORCE_PROFILES = {"7.86": fd_7_86, "7.94": fd_7_94}


def wall_frame():
    return np.eye(3)   # n = +x, t1 = +y, t2 = +z


def tilted_frame():
    n = np.array([1.0, 0.0, -1.0]) / math.sqrt(2.0)
    t1 = np.array([0.0, 1.0, 0.0])
    return np.array([n, t1, np.cross(n, t1)])


def make_task(task: str, T: float, duration: float, fd, xe_error: float = 0.0, *,
              speed: float = 0.1, y0: float = -0.325, amplitude: float = 0.05,
              period: float = 4.0, standoff: float = 0.05, wall_x: float = WALL_X,
              wall_z: float = WALL_Z):
    """(table, start point) of one force task. ``fd``: N or a profile name / callable."""
    if task not in TASKS:
        raise ConfigError("task", task, "one of " + ", ".join(TASKS))
    T = check_positive("T", T)
    duration = check_positive("duration", duration)
    if isinstance(fd, str):
        if fd not in FORCE_PROFILES:
            raise ConfigError("fd", fd, "a force > 0 N or a profile: " + ", ".join(FORCE_PROFILES))
        fd = FORCE_PROFILES[fd]
    n = int(round(duration / T)) + 1
    t = np.arange(n) * T
    f = _fd_samples(fd, t)
    if not np.all(np.isfinite(f)):
        raise ConfigError("fd", fd, "a finite force (N)")
    if task == "circle":
        c = Circle()
        x, xd, xdd = c.cartesian(t)
        R = tilted_frame()
        xe = float(R[0] @ c.centre)
    else:
        R = wall_frame()
        x, xd, xdd = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        x[:, 0] = wall_x
        if task == "polish":
            w = 2.0 * math.pi / period
            x[:, 2] = wall_z - amplitude * np.cos(w * t)
            xd[:, 2] = amplitude * w * np.sin(w * t)
            xdd[:, 2] = amplitude * w * w * np.cos(w * t)
        else:
            tb = 0.5
            ramp = t < tb
            x[:, 2] = wall_z
            y = np.where(ramp, speed * (t / 2 - tb / (2 * math.pi) * np.sin(math.pi * t / tb)),
                         speed * (tb / 2 + (t - tb)))
            yd = np.where(ramp, speed * (1 - np.cos(math.pi * t / tb)) / 2, speed)
            ydd = np.where(ramp, speed * math.pi / tb * np.sin(math.pi * t / tb) / 2, 0.0)
            x[:, 1], xd[:, 1], xdd[:, 1] = y0 + y, yd, ydd
        xe = wall_x
    xe_hat = xe + float(xe_error)
    table = make_table(task, T, x, xd, xdd, f, R, xe_hat, field="environment")
    start = x[0] - standoff * R[0]
    return table, start


def default_contact_points() -> np.ndarray:
    """The 8.2.6 wall experiment's contact path ('slide', at the wall): the points the
    deployment config's [force] section is checked on (firmware_py.stability.loop)."""
    y = np.linspace(-0.325, 0.275, 13)
    return np.column_stack([np.full_like(y, WALL_X), y, np.full_like(y, WALL_Z)])
