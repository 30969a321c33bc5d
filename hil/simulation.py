"""Offline simulation: the executive with in-memory drivers and a lockstep clock on the plant.

This is the same executive and controller code the HIL run and the robot use; only the drivers
(memory) and the clock (lockstep: each sleep advances the physics) differ.
"""
from __future__ import annotations

import numpy as np

from drivers.base import Hardware
from drivers.memory import MemoryAmplifier, MemoryEncoder
from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.errors import ConfigError
from firmware_py.executive import Clock, Executive, Recorder
from firmware_py.metrics import cycle_errors, ideal_response
from firmware_py.model import RobotModel, RobotParams, nominal, true_robot
from hil.plant import Plant


class LockstepClock(Clock):
    """Simulated time: sleeping until t integrates the plant up to t."""

    def __init__(self, plant: Plant):
        self.plant = plant

    def now(self) -> float:
        return self.plant.t

    def sleep_until(self, t: float) -> None:
        dt = t - self.plant.t
        if dt > 1e-12:
            self.plant.advance(dt)


def default_gains(chapter: int) -> str:
    """Ch. 4 schemes: K_P = 100, K_D = 20 (Table 4.1); Ch. 5: the high gains of Table 5.1."""
    return "ch4" if chapter == 4 else "high"


class RunSetup:
    """What a run needs before any hardware exists: scheme, gains, trajectory table, model.

    Shared by :func:`simulate` and the HIL job (:mod:`hil.runner`) so both run the same
    controller with the same settings and are scored by :func:`tracking_result`.
    ``model``: what the model-based schemes know (a :class:`RobotParams` or :class:`RobotModel`,
    e.g. ``CalibrationFile.robot_params()``); None is the thesis's nominal model.
    """

    def __init__(self, controller: str, trajectory: str, *, gains=None, cycles: int = 2,
                 T: float = 0.005, options: dict | None = None, model=None):
        if controller not in ctl.CONTROLLERS:
            raise ConfigError("controller", controller, "one of " + ", ".join(sorted(ctl.CONTROLLERS)))
        if int(cycles) != cycles or cycles < 1:
            raise ConfigError("cycles", cycles, "an integer >= 1")
        self.controller_name = controller
        self.trajectory = trajectory
        self.chapter = ctl.CONTROLLERS[controller][1]
        self.gains = gains or ctl.gains_preset(default_gains(self.chapter))
        self.T = T
        self.table = trajectories.make(trajectory, chapter=self.chapter).table(T)
        self.model = _controller_model(model)
        self.controller = ctl.make(controller, self.model, self.gains, T, **(options or {}))
        self.n_steps = self.table.n * int(cycles)

    def final_reference(self):
        return _ref_at(self.table, self.n_steps)


def _controller_model(model) -> RobotModel:
    if model is None:
        return RobotModel(nominal())
    if isinstance(model, RobotModel):
        return model
    if isinstance(model, RobotParams):
        return RobotModel(model)
    raise ConfigError("model", type(model).__name__, "RobotParams, RobotModel or None")


def model_summary(model: RobotModel) -> dict:
    """The JSON ``model`` entry of a run on a non-nominal model (what the controllers knew)."""
    p = model.params
    return {"name": p.name, "payload": p.payload, "coulomb": list(p.coulomb),
            "viscous": list(p.viscous)}


def tracking_result(setup: RunSetup, rec: Recorder, *, uncertainty: bool,
                    stopped_reason: str | None = None, keep_log: bool = False,
                    q=None, qd=None) -> dict:
    """The ``nnctl simulate`` JSON from a run's log: E_p, E_v, E_c per cycle (and diagnostics).

    ``q``/``qd`` (optional, same length as the log) score another state than the recorded
    measurement, e.g. the emulator's true joint state in HIL.
    """
    gains, T, table, chapter = setup.gains, setup.T, setup.table, setup.chapter
    n = rec.n
    q_d, qd_d, qdd_d = rec.q_d[:n], rec.qd_d[:n], rec.qdd_d[:n]
    if chapter == 4:
        q_ref, qd_ref = ideal_response(q_d, qd_d, qdd_d, gains.kp, gains.kd, T)
    else:
        q_ref, qd_ref = q_d, qd_d
    q_m = rec.q[:n] if q is None else q[:n]
    qd_m = rec.qd[:n] if qd is None else qd[:n]
    errs = cycle_errors(q_m, qd_m, q_ref, qd_ref, table.n, setup.model, None)
    result = {
        "controller": setup.controller_name,
        "trajectory": setup.trajectory,
        "T": T,
        "uncertainty": bool(uncertainty),
        "gains": {"kp": gains.kp.tolist(), "kd": gains.kd.tolist()},
        "reference": "q_f (4.30)" if chapter == 4 else "q_d",
        "cycles": errs,
    }
    if setup.model.params != nominal():     # extra key only off the default (JSON stays as it was)
        result["model"] = model_summary(setup.model)
    if stopped_reason:
        result["safe_stop"] = stopped_reason
    diag = setup.controller.diagnostics()
    if diag:
        result["diagnostics"] = diag
    if keep_log:
        result["_log"] = {"t": rec.t[:n], "q": rec.q[:n], "q_ref": q_ref, "q_d": q_d,
                          "tau": rec.tau[:n], "model": setup.model}
    return result


def simulate(controller: str, trajectory: str, *, gains=None, cycles: int = 2, T: float = 0.005,
             uncertainty: bool = True, friction=(5.0, 8.0), payload: float = 10.0,
             options: dict | None = None, keep_log: bool = False, model=None,
             safety=None) -> dict:
    """Run one scheme on one trajectory; return the JSON-ready result of ``nnctl simulate``.
    ``model``: the controllers' model (:class:`RunSetup`); the plant is ``true_robot`` as ever.
    ``safety``: the executive's SafetyConfig (None: unlimited, the thesis's simulation; the
    result then has no ``peak_torque``); ``nnctl simulate`` passes the robot's limits."""
    setup = RunSetup(controller, trajectory, gains=gains, cycles=cycles, T=T, options=options,
                     model=model)
    table, n_steps = setup.table, setup.n_steps
    true_params = true_robot(payload, *friction) if uncertainty else nominal()
    plant = Plant(true_params, T, q0=table.q[0], qd0=table.qd[0])
    hw = Hardware(MemoryEncoder(plant), MemoryAmplifier(plant))
    rec = Recorder(n_steps + 1)
    ex = Executive(setup.controller, hw, table, LockstepClock(plant), rec, safety=safety)
    ex.run(n_steps)
    # The state after the last cycle closes the last cycle's sum (sample k = cycles * N).
    rec.push(n_steps * T, _final_meas(plant), _ref_at(table, n_steps), np.zeros(3))
    out = tracking_result(setup, rec, uncertainty=uncertainty, stopped_reason=ex.stopped_reason,
                          keep_log=keep_log)
    if safety is not None:
        s = ex.safety.summary()
        out["peak_torque"] = s["peak_torque"]
        out["safety"] = {"counts": s["counts"], "margins": s["margins"],
                         "fallback": s["fallback"]}
    return out


def _final_meas(plant):
    m = ctl.Measurement()
    m.q[:] = plant.q
    m.qd[:] = plant.qd
    return m


def _ref_at(table, k):
    r = ctl.Reference()
    i = k % table.n
    r.q[:], r.qd[:], r.qdd[:] = table.q[i], table.qd[i], table.qdd[i]
    return r
