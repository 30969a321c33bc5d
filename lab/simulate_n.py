"""Offline simulation of an n-joint arm from a URDF: an n-joint controller
(firmware_py/controllers/nlink.py) on the true plant (hil/plant_n.py), lockstep, in-memory.

The loop is the executive's read -> update -> write at a fixed period with ideal in-memory
sensors, without the executive's safety layer and telemetry (those are sized for 3 joints
today). Scored like ``nnctl simulate``: E_p, E_v, E_c per cycle (the thesis's second-cycle
figures), against q_d (Ch. 5 schemes) or the ideal computed-torque response q_f (Ch. 4).
"""
from __future__ import annotations

import time

import numpy as np

from firmware_py import controllers as _controllers
from firmware_py.controllers import CONTROLLERS, Measurement, Reference, nlink
from firmware_py.controllers.base import GAIN_PRESETS
from firmware_py.errors import ConfigError
from firmware_py.system.setup import default_gains
from firmware_py.metrics import cycle_errors, ideal_response
from firmware_py.model import robots, urdf
from firmware_py.model.chain import ChainModel
from firmware_py.trajectories_n import CIRCLES, ETA_FACTOR, HOME, TipCircle
from hil.plant_n import PlantN, friction_table, with_payload


class ArmSetup:
    """Arm, nominal model, true plant parameters, trajectory table, gains, controller."""

    def __init__(self, robot: str, controller: str, *, T: float | None = None, cycles: int = 2,
                 urdf_path=None, home=None, uncertainty: bool = True, payload=None,
                 gains=None, options: dict | None = None, radius: float | None = None,
                 kp: float | None = None, kd: float | None = None):
        if controller not in nlink.NAMES:
            raise ConfigError("controller", controller,
                              "one of " + ", ".join(nlink.NAMES) + " for an n-joint arm")
        if int(cycles) != cycles or cycles < 1:
            raise ConfigError("cycles", cycles, "an integer >= 1")
        if urdf_path is not None:
            self.arm = urdf.from_file(urdf_path)
            unc = robots.default_uncertainty(self.arm)
            if home is None:     # the middle of the joint ranges (0 for an unbounded joint)
                lo, hi = self.arm.lower, self.arm.upper
                home = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
        else:
            self.arm = robots.arm(robot)
            unc = robots.uncertainty(robot, self.arm)
            home = HOME.get(robot) if home is None else home
            if home is None:
                raise ConfigError("robot", robot, "puma560 or panda (puma3 runs the 3-link "
                                  "path: nnctl simulate)")
        self.robot = robot if urdf_path is None else str(urdf_path)
        self.model = ChainModel(self.arm.P, self.arm)
        circle = dict(CIRCLES.get(robot, {"radius": 0.2, "T": 0.005})) if urdf_path is None \
            else {"radius": 0.2, "T": 0.005}
        T_default = circle.pop("T")
        T = T_default if T is None else T
        if radius is not None:
            circle["radius"] = radius
        self.controller_name, self.T, self.cycles = controller, float(T), int(cycles)
        self.chapter = CONTROLLERS[controller][1]
        self.uncertainty = bool(uncertainty)
        self.unc = unc
        self.payload = unc.payload if payload is None else float(payload)
        try:
            self.traj = TipCircle(self.model, home, **circle)
            self.table = self.traj.table(T)
        except ConfigError as exc:
            if urdf_path is None:
                raise
            raise ConfigError(exc.field, exc.value, exc.allowed + " (choose the circle with "
                              "--home q1,...,qn and --radius)") from None
        if kp is None or kd is None:       # the 3-link defaults: ch4 (Ch. 4 schemes), high (Ch. 5)
            dkp, dkd = GAIN_PRESETS[default_gains(self.chapter)]
            kp, kd = dkp if kp is None else kp, dkd if kd is None else kd
        g, scale = nlink.scaled_setup(self.model, self.table.q[0], kp, kd, controller)
        self.gains = gains or g
        options = dict(options or {})
        if controller in nlink.NEURAL and gains is None:
            options.setdefault("signal_scale", scale)
        if controller in nlink.NEURAL and "eta" not in options:
            options["eta"] = nlink.SCHEMES[controller].eta * ETA_FACTOR.get(robot, 1.0)
        self.controller = _controllers.make(controller, self.model, self.gains, T, **options)
        self.n_steps = self.table.n * self.cycles

    def plant(self) -> PlantN:
        n = self.arm.n
        if self.uncertainty:
            P = with_payload(self.arm.P, self.payload)
            F = friction_table(n, self.unc.coulomb, self.unc.viscous, self.unc.width,
                               self.unc.offset)
        else:
            P, F = self.arm.P, friction_table(n)
        return PlantN(P, F, self.T, q0=self.table.q[0], qd0=self.table.qd[0])


def run(setup: ArmSetup, *, keep_log: bool = False) -> dict:
    """One lockstep run; the ``nnctl simulate --robot`` JSON."""
    n, T, tb = setup.arm.n, setup.T, setup.table
    plant = setup.plant()
    ctl = setup.controller
    meas, ref, tau = Measurement(n), Reference(n), np.zeros(n)
    K = setup.n_steps
    log_q, log_qd = np.zeros((K + 1, n)), np.zeros((K + 1, n))
    log_r = np.zeros((3, K + 1, n))
    t0 = time.perf_counter()
    t_plant = 0.0
    for k in range(K + 1):
        np.copyto(meas.q, plant.q)
        np.copyto(meas.qd, plant.qd)
        i = k % tb.n
        np.copyto(ref.q, tb.q[i])
        np.copyto(ref.qd, tb.qd[i])
        np.copyto(ref.qdd, tb.qdd[i])
        log_q[k], log_qd[k] = meas.q, meas.qd
        log_r[0, k], log_r[1, k], log_r[2, k] = ref.q, ref.qd, ref.qdd
        if k == K:
            break
        if k == 0:
            ctl.reset(meas, ref)
        ctl.update(k * T, T, meas, ref, tau)
        if not np.all(np.isfinite(tau)):
            raise ConfigError("run", f"non-finite torque at cycle {k}", "a stable controller")
        plant.command(tau)
        tp = time.process_time()
        plant.advance()
        t_plant += time.process_time() - tp
    wall = time.perf_counter() - t0
    gains = setup.gains
    if setup.chapter == 4:
        q_ref, qd_ref = ideal_response(log_r[0], log_r[1], log_r[2], gains.kp, gains.kd, T)
    else:
        q_ref, qd_ref = log_r[0], log_r[1]
    errs = cycle_errors(log_q, log_qd, q_ref, qd_ref, tb.n, setup.model, None)
    out = {"robot": setup.robot, "joints": n, "controller": setup.controller_name,
           "trajectory": "circle", "T": T, "uncertainty": setup.uncertainty,
           "payload": setup.payload if setup.uncertainty else 0.0,
           "gains": {"kp": gains.kp.tolist(), "kd": gains.kd.tolist()},
           "reference": "q_f (4.30)" if setup.chapter == 4 else "q_d", "cycles": errs,
           "plant_real_time_factor_cpu": K * T / t_plant if t_plant > 0 else None,
           "plant_substeps_per_period": plant.substeps_taken / K,
           "wall_s": wall}
    diag = ctl.diagnostics()
    if diag:
        out["diagnostics"] = diag
    if keep_log:
        out["_log"] = {"t": np.arange(K + 1) * T, "q": log_q, "q_ref": q_ref, "q_d": log_r[0],
                       "model": setup.model}
    return out


def simulate(robot: str, controller: str, **kw) -> dict:
    keep = kw.pop("keep_log", False)
    return run(ArmSetup(robot, controller, **kw), keep_log=keep)


def simulate_arm(robot: str, controller: str, *, T=None, urdf_path=None, **kw) -> dict:
    """``nnctl simulate --robot/--urdf``: :func:`simulate` with the arm's default period."""
    return simulate(robot, controller, T=T, urdf_path=urdf_path, **kw)
