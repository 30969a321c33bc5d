"""Offline simulation: the executive with in-memory drivers and a lockstep clock on the plant.

This is the same executive and controller code the HIL run and the robot use; only the drivers
(memory) and the clock (lockstep: each sleep advances the physics) differ.
"""
from __future__ import annotations

import numpy as np

from drivers.base import Hardware
from drivers.memory import MemoryAmplifier, MemoryEncoder
from firmware_py import controllers as ctl
from firmware_py.executive import Clock, Executive, Recorder
from firmware_py.model import nominal, true_robot
from firmware_py.system.setup import RunSetup, reference_at, tracking_result
from firmware_py.system.verdict import torque_summary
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


def simulate(controller: str, trajectory: str, *, gains=None, cycles: int = 2, T: float = 0.005,
             uncertainty: bool = True, friction=(5.0, 8.0), payload: float = 10.0,
             options: dict | None = None, keep_log: bool = False, model=None,
             payload_model: str = "tip", trajectory_obj=None, safety=None) -> dict:
    """Run one scheme on one trajectory; return the JSON-ready result of ``nnctl simulate``.
    ``model``: the controllers' model (:class:`RunSetup`); the plant is ``true_robot`` with the
    given ``payload_model`` ("tip" or "rod", :func:`firmware_py.model.params.true_robot`).
    ``trajectory_obj``: a :class:`firmware_py.trajectories.Trajectory` to run instead of the
    published one named ``trajectory`` (the thesis-condition variants of lab/reproduce).
    ``safety``: the executive's SafetyConfig (None: unlimited, the thesis's simulation; the
    result then has no ``peak_torque``); ``nnctl simulate`` passes the robot's limits."""
    setup = RunSetup(controller, trajectory, gains=gains, cycles=cycles, T=T, options=options,
                     model=model, trajectory_obj=trajectory_obj)
    table, n_steps = setup.table, setup.n_steps
    true_params = (true_robot(payload, *friction, payload_model=payload_model) if uncertainty
                   else nominal())
    plant = Plant(true_params, T, q0=table.q[0], qd0=table.qd[0])
    hw = Hardware(MemoryEncoder(plant), MemoryAmplifier(plant))
    rec = Recorder(n_steps + 1)
    ex = Executive(setup.controller, hw, table, LockstepClock(plant), rec, safety=safety)
    ex.run(n_steps)
    # The state after the last cycle closes the last cycle's sum (sample k = cycles * N).
    rec.push(n_steps * T, _final_meas(plant), reference_at(table, n_steps), np.zeros(3))
    result = tracking_result(setup, rec, uncertainty=uncertainty,
                             stopped_reason=ex.stopped_reason, keep_log=keep_log)
    result["torque"] = torque_summary(rec.tau[:rec.n], ex.safety.config.tau_max,
                                      "offline: no actuator limit modelled")
    if safety is not None:
        s = ex.safety.summary()
        result["peak_torque"] = s["peak_torque"]
        result["safety"] = {"counts": s["counts"], "margins": s["margins"],
                            "fallback": s["fallback"]}
    if keep_log:       # the controller as the run left it (its learned state, for diagnosis)
        result["_log"]["controller"] = setup.controller
    return result


def _final_meas(plant):
    m = ctl.Measurement()
    m.q[:] = plant.q
    m.qd[:] = plant.qd
    return m


