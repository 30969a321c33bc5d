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


class ArmRunSetup:
    """:class:`RunSetup` of an n-joint arm from a URDF (issue 19): the n-joint law of
    :mod:`firmware_py.controllers.nlink` on the arm's :class:`~firmware_py.model.chain.ChainModel`
    along the tip circle (:class:`firmware_py.trajectories_n.TipCircle`), with the gains, eta
    and circle ``nnctl simulate --robot`` uses (lab/simulate_n.py: the same controller with the
    same settings offline, in HIL and on the robot).

    ``robot``: a shipped arm (puma560, panda: its home pose, circle and eta factor) or None with
    ``urdf`` (a user's arm: ``home`` default the middle of the joint ranges). ``T``: the control
    period (default the arm's: PUMA 560 5 ms, Panda 1 ms, a URDF 5 ms)."""

    trajectory = "circle"

    def __init__(self, controller: str, *, robot: str | None = None, urdf=None, gains=None,
                 cycles: int = 2, T: float | None = None, options: dict | None = None,
                 home=None, radius: float | None = None, kp=None, kd=None):
        from firmware_py.controllers import nlink
        from firmware_py.controllers.base import GAIN_PRESETS
        from firmware_py.model import robots
        from firmware_py.model import urdf as _urdf
        from firmware_py.model.chain import ChainModel
        from firmware_py.trajectories_n import CIRCLES, ETA_FACTOR, HOME, TipCircle

        if controller not in nlink.NAMES:
            raise ConfigError("controller", controller,
                              "one of " + ", ".join(nlink.NAMES) + " for an n-joint arm")
        if isinstance(cycles, bool) or int(cycles) != cycles or cycles < 1:
            raise ConfigError("cycles", cycles, "an integer >= 1")
        if urdf is not None:
            self.arm = _urdf.from_file(urdf)
            self.robot = None
            if home is None:
                home = self.arm.mid_range()
            circle = {"radius": 0.2, "T": 0.005}
        else:
            if robot not in HOME:
                raise ConfigError("robot", robot, "puma560 or panda (puma3 is the 3-link arm)")
            self.arm, self.robot = robots.arm(robot), robot
            home = HOME[robot] if home is None else home
            circle = dict(CIRCLES[robot])
        self.name = self.robot or str(urdf)
        self.model = ChainModel(self.arm.P, self.arm)
        self.n = self.arm.n
        T_default = circle.pop("T")
        self.T = check_period("T", T_default if T is None else T)
        if radius is not None:
            circle["radius"] = radius
        self.controller_name = controller
        self.chapter = ctl.CONTROLLERS[controller][1]
        self.traj = TipCircle(self.model, home, **circle)
        check_steps("cycles", cycles, self.traj.cycle / self.T * cycles)
        self.table = self.traj.table(self.T)
        dkp, dkd = GAIN_PRESETS[default_gains(self.chapter)]
        g, scale = nlink.scaled_setup(self.model, self.table.q[0], dkp if kp is None else kp,
                                      dkd if kd is None else kd, controller)
        self.gains = gains or g
        options = dict(options or {})
        if controller in nlink.NEURAL and gains is None:
            options.setdefault("signal_scale", scale)
        if controller in nlink.NEURAL and "eta" not in options:
            options["eta"] = nlink.SCHEMES[controller].eta * ETA_FACTOR.get(self.robot, 1.0)
        self.controller = ctl.make(controller, self.model, self.gains, self.T, **options)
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
    arm = getattr(setup, "arm", None)
    if arm is not None:                     # an arm from a URDF (ArmRunSetup)
        result.update(robot=setup.name, joints=arm.n)
    elif setup.model.params != nominal():   # extra key only off the default (JSON stays as it was)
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
    r = ctl.Reference(table.q.shape[1])
    i = k % table.n
    r.q[:], r.qd[:], r.qdd[:] = table.q[i], table.qd[i], table.qdd[i]
    return r
