"""Offline simulation of an n-joint arm from a URDF: the n-joint controller
(firmware_py/controllers/nlink.py) on the true plant (hil/plant_n.py) through the executive
with in-memory drivers and the arm's limits (the same loop, safety layer and setup,
:class:`firmware_py.system.setup.ArmRunSetup`, that ``nnctl hil --robot`` and ``nnctl run``
use). Scored like ``nnctl simulate``: E_p, E_v, E_c per cycle (the thesis's second-cycle
figures), against q_d (Ch. 5 schemes) or the ideal computed-torque response q_f (Ch. 4).
"""
from __future__ import annotations

import dataclasses
import time

from drivers.memory import memory_hardware
from firmware_py.errors import ConfigError
from firmware_py.executive import Executive, Recorder
from firmware_py.metrics import cycle_errors, ideal_response
from firmware_py.model import robots
from firmware_py.rt.clock import DeadlineClock
from firmware_py.system.setup import ArmRunSetup
from hil.plant_n import PlantN, true_arm


class ArmSetup:
    """The firmware's :class:`ArmRunSetup` (arm, nominal model, tip circle, gains, controller)
    plus the lab's world: the true plant's payload and friction uncertainty."""

    def __init__(self, robot: str, controller: str, *, T: float | None = None, cycles: int = 2,
                 urdf_path=None, home=None, uncertainty: bool = True, payload=None,
                 gains=None, options: dict | None = None, radius: float | None = None,
                 kp: float | None = None, kd: float | None = None):
        try:
            rs = ArmRunSetup(controller, robot=None if urdf_path is not None else robot,
                             urdf=urdf_path, gains=gains, cycles=cycles, T=T, options=options,
                             home=home, radius=radius, kp=kp, kd=kd)
        except ConfigError as exc:
            if urdf_path is None or not (exc.field in ("trajectory", "circle plane")
                                         or exc.field.startswith("home")):
                raise
            raise ConfigError(exc.field, exc.value, exc.allowed + " (choose the circle with "
                              "--home q1,...,qn and --radius)") from None
        self.run_setup = rs
        self.arm, self.model, self.traj, self.table = rs.arm, rs.model, rs.traj, rs.table
        self.controller, self.gains, self.chapter = rs.controller, rs.gains, rs.chapter
        self.controller_name, self.T, self.n_steps = controller, rs.T, rs.n_steps
        self.cycles = int(cycles)
        self.robot = robot if urdf_path is None else str(urdf_path)
        self.unc = (robots.default_uncertainty(self.arm) if urdf_path is not None
                    else robots.uncertainty(robot, self.arm))
        self.uncertainty = bool(uncertainty)
        self.payload = self.unc.payload if payload is None else float(payload)

    def plant(self) -> PlantN:
        unc = dataclasses.replace(self.unc, payload=self.payload)
        P, F = true_arm(self.arm, unc, self.uncertainty)
        return PlantN(P, F, self.T, q0=self.table.q[0], qd0=self.table.qd[0])


class _TimedPlant:
    """The plant with the CPU time of its periods summed (the JSON's real-time factor)."""

    def __init__(self, plant):
        self._p, self.cpu = plant, 0.0

    def __getattr__(self, name):
        return getattr(self._p, name)

    def advance(self, *a):
        t = time.process_time()
        self._p.advance(*a)
        self.cpu += time.process_time() - t


def run(setup: ArmSetup, *, keep_log: bool = False, safety=None) -> dict:
    """One lockstep run through the executive; the ``nnctl simulate --robot`` JSON. ``safety``:
    the executive's SafetyConfig (None: unlimited, the thesis's simulation; the result then
    has no ``peak_torque``)."""
    n, T, tb = setup.arm.n, setup.T, setup.table
    plant = _TimedPlant(setup.plant())
    K = setup.n_steps
    rec = Recorder(K + 1, n)
    ex = Executive(setup.controller, memory_hardware(plant, step_plant=True), tb,
                   DeadlineClock(), rec, safety=safety)
    t0 = time.perf_counter()
    ex.run(K + 1)     # sample K closes the last cycle's sum (its torque is never applied)
    wall = time.perf_counter() - t0
    m = rec.n
    q, qd = rec.q[:m], rec.qd[:m]
    gains = setup.gains
    if setup.chapter == 4:
        q_ref, qd_ref = ideal_response(rec.q_d[:m], rec.qd_d[:m], rec.qdd_d[:m], gains.kp,
                                       gains.kd, T)
    else:
        q_ref, qd_ref = rec.q_d[:m], rec.qd_d[:m]
    errs = cycle_errors(q, qd, q_ref, qd_ref, tb.n, setup.model, None)
    steps = max(m - 1, 1)
    out = {"robot": setup.robot, "joints": n, "controller": setup.controller_name,
           "trajectory": "circle", "T": T, "uncertainty": setup.uncertainty,
           "payload": setup.payload if setup.uncertainty else 0.0,
           "gains": {"kp": gains.kp.tolist(), "kd": gains.kd.tolist()},
           "reference": "q_f (4.30)" if setup.chapter == 4 else "q_d", "cycles": errs,
           "plant_real_time_factor_cpu": steps * T / plant.cpu if plant.cpu > 0 else None,
           "plant_substeps_per_period": plant.substeps_taken / steps,
           "wall_s": wall}
    if ex.stopped_reason:
        out["safe_stop"] = ex.stopped_reason
    diag = setup.controller.diagnostics()
    if diag:
        out["diagnostics"] = diag
    if safety is not None:
        s = ex.safety.summary()
        out["peak_torque"] = s["peak_torque"]
        out["safety"] = {"counts": s["counts"], "margins": s["margins"],
                         "fallback": s["fallback"]}
    if keep_log:
        out["_log"] = {"t": rec.t[:m], "q": q, "q_ref": q_ref, "q_d": rec.q_d[:m],
                       "model": setup.model}
    return out


def simulate(robot: str, controller: str, **kw) -> dict:
    keep = kw.pop("keep_log", False)
    safety = kw.pop("safety", None)
    return run(ArmSetup(robot, controller, **kw), keep_log=keep, safety=safety)


def simulate_arm(robot: str, controller: str, *, T=None, urdf_path=None, **kw) -> dict:
    """``nnctl simulate --robot/--urdf``: :func:`simulate` with the arm's default period."""
    return simulate(robot, controller, T=T, urdf_path=urdf_path, **kw)
