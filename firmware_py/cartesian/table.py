"""Cartesian task tables: X_d, Xd_d, Xdd_d (and a desired normal force f_d) per sample.

:class:`CartesianTable` extends :class:`firmware_py.trajectories.TrajectoryTable` (the joint
arrays q, qd, qdd are the IK of X_d, so the executive and its recorder work unchanged) with the
Cartesian rows, the desired force and the task frame of a force task: ``frame`` rows are the
force direction n (into the environment) and two tangents; ``xe`` is the environment position
along n the controller is told (the estimate x'_e = x_e + dx_e). Controllers read row
``k = round(t / T)`` (clamped to the last row: force runs are one-shot, not periodic).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal
from firmware_py.model.kinematics import ELBOW_UP
from firmware_py.trajectories import Circle, TrajectoryTable


@dataclass(frozen=True)
class CartesianTable(TrajectoryTable):
    x: np.ndarray = None
    xd: np.ndarray = None
    xdd: np.ndarray = None
    f: np.ndarray = None          # desired force along n (N), one per sample
    frame: np.ndarray = None      # 3x3, rows n, t1, t2
    xe: float = 0.0               # estimated environment position along n (m)
    periodic: bool = False

    def row(self, t: float) -> int:
        k = int(round(t / self.T))
        if self.periodic:
            return k % self.n
        return min(max(k, 0), self.n - 1)

    def load(self, t: float, ref) -> int:
        """Copy row ``row(t)`` into ref.x, ref.xd, ref.xdd and ref.f[0] (f along n)."""
        k = self.row(t)
        ref.x[:] = self.x[k]
        ref.xd[:] = self.xd[k]
        ref.xdd[:] = self.xdd[k]
        ref.f[0] = self.f[k]
        ref.f[1] = 0.0
        ref.f[2] = 0.0
        return k


def make_table(name, T, x, xd, xdd, f=None, frame=None, xe=0.0, periodic=False,
               model: RobotModel | None = None, elbow=ELBOW_UP, field="task") -> CartesianTable:
    """Build a table from Cartesian samples; joint rows by IK (elbow up), qd = J^-1 xd,
    qdd = J^-1 (xdd - Jdot qd). A sample out of reach raises ConfigError(``field``)."""
    model = model or RobotModel(nominal())
    n = x.shape[0]
    q, qd, qdd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    J, Jd = np.empty((3, 3)), np.empty((3, 3))
    for k in range(n):
        try:
            model.ik(x[k], elbow, out=q[k], margin=0.01)
        except ConfigError:
            raise ConfigError(field, f"point {tuple(round(float(v), 3) for v in x[k])} at "
                              f"t = {k * T:g} s", "a path the arm can reach (0.0-0.855 m from "
                              "the shoulder (0, 0, 0.673), off axis 1)") from None
        model.jacobian(q[k], out=J)
        qd[k] = np.linalg.solve(J, xd[k])
        model.jacobian_dot(q[k], qd[k], out=Jd)
        qdd[k] = np.linalg.solve(J, xdd[k] - Jd @ qd[k])
    f = np.zeros(n) if f is None else np.asarray(f, float)
    frame = np.eye(3) if frame is None else np.asarray(frame, float)
    arrays = [q, qd, qdd, x, xd, xdd, f, frame]
    for a in arrays:
        a.flags.writeable = False
    return CartesianTable(name, T, q, qd, qdd, "foh", x.copy(), xd.copy(), xdd.copy(), f,
                          frame, float(xe), periodic)


def circle_table(T: float = 0.005, cycles: int = 1, start_deg: float = 0.0) -> CartesianTable:
    """The thesis's 45-degree circle (trajectories.Circle) as a periodic Cartesian table, its
    cycles starting ``start_deg`` on (Circle's start_deg)."""
    c = Circle(start_deg=start_deg)
    n = int(round(c.cycle / T))
    t = np.arange(n) * T
    x, xd, xdd = c.cartesian(t)
    return make_table("circle", T, x, xd, xdd, periodic=True)
