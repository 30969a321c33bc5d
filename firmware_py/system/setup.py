"""What a run needs before any hardware exists, and how a run is scored.

:class:`RunSetup` turns (scheme, trajectory, gains, rate, model) into the controller and the
reference table; it is shared by ``nnctl run`` (the robot), ``nnctl hil`` (the emulator) and the
offline simulation, so all three run the same controller with the same settings.
:func:`tracking_result` scores a run's log the way the thesis does (E_p, E_v, E_c per cycle).
"""
from __future__ import annotations

import math

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.errors import ConfigError, check_period, check_steps
from firmware_py.executive import Recorder
from firmware_py.metrics import cycle_errors, ideal_response
from firmware_py.model import RobotModel, RobotParams, nominal


def default_gains(chapter: int) -> str:
    """Ch. 4 schemes: K_P = 100, K_D = 20 (Table 4.1); Ch. 5: the high gains of Table 5.1."""
    return "ch4" if chapter == 4 else "high"


class RunSetup:
    """What a run needs before any hardware exists: scheme, gains, trajectory table, model.

    Shared by the offline simulation (:func:`lab.simulate.simulate`), the HIL job and ``nnctl run`` so both run the same
    controller with the same settings and are scored by :func:`tracking_result`.
    ``model``: what the model-based schemes know (a :class:`RobotParams` or :class:`RobotModel`,
    e.g. ``CalibrationFile.robot_params()``); None is the thesis's nominal model.
    """

    def __init__(self, controller: str, trajectory: str, *, gains=None, cycles: int = 2,
                 T: float = 0.005, options: dict | None = None, model=None,
                 trajectory_obj=None):
        if controller not in ctl.CONTROLLERS:
            raise ConfigError("controller", controller, "one of " + ", ".join(sorted(ctl.CONTROLLERS)))
        if isinstance(cycles, bool) or not isinstance(cycles, (int, float)) or \
                not math.isfinite(cycles) or int(cycles) != cycles or cycles < 1:
            raise ConfigError("cycles", cycles, "an integer >= 1")
        T = check_period("T", T)
        traj = trajectory_obj or trajectories.make(trajectory,
                                                   chapter=ctl.CONTROLLERS[controller][1])
        check_steps("cycles", cycles, traj.cycle / T * cycles)   # before anything is allocated
        self.controller_name = controller
        self.trajectory = trajectory
        self.chapter = ctl.CONTROLLERS[controller][1]
        self.gains = gains or ctl.gains_preset(default_gains(self.chapter))
        self.T = T
        self.table = traj.table(T)
        self.model = _controller_model(model)
        self.controller = ctl.make(controller, self.model, self.gains, T, **(options or {}))
        self.n_steps = self.table.n * int(cycles)

    def final_reference(self):
        return reference_at(self.table, self.n_steps)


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


def reference_at(table, k):
    r = ctl.Reference()
    i = k % table.n
    r.q[:], r.qd[:], r.qdd[:] = table.q[i], table.qd[i], table.qdd[i]
    return r
