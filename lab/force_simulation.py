"""Offline force simulation: plant + contact environment + force-sensor model + the executive.

The same :class:`firmware_py.executive.Executive` runs the force controller; the pieces differ
only in the hardware: the plant integrates the contact force inside its RK4 sub-steps
(``Plant(contact=env)``), a :class:`ForceSensorModel` samples the true contact force (bias,
noise) into a :class:`drivers.memory.MemoryForceSensor` after every period (:class:`ContactClock`),
and the executive reads that sensor (``Hardware.force_sensor``) into ``meas.wrench`` each cycle.

``simulate_force`` returns a JSON-ready dict with the force metrics (:func:`firmware_py.metrics.force_metrics`).
"""
from __future__ import annotations

import math

import numpy as np

from drivers.base import Hardware
from drivers.memory import MemoryAmplifier, MemoryEncoder, MemoryForceSensor
from firmware_py import force as force_pkg
from firmware_py.controllers.base import Gains
from firmware_py.errors import ConfigError, check_positive
from firmware_py.executive import Executive
from firmware_py.force.tasks import make_task
from firmware_py.metrics import force_metrics
from firmware_py.model import RobotModel, nominal, true_robot
from hil.environment import SURFACES, Environment
from hil.force_sensor_model import ForceSensorModel
from hil.plant import Plant
from lab.simulate import LockstepClock

FORCE_CONTROLLERS = force_pkg.FORCE_CONTROLLERS
ENVIRONMENTS = SURFACES
DEFAULT_TASK = {"flat": "polish", "tilted": "circle", "crack": "slide", "sine": "slide"}


class ContactClock(LockstepClock):
    """Lockstep clock that samples the force sensor after each period of physics."""

    def __init__(self, plant, sensor_model, sensor_source):
        super().__init__(plant)
        self.sensor_model = sensor_model
        self.source = sensor_source

    def sample(self):
        self.sensor_model.sample(self.plant.f_contact, self.source)

    def sleep_until(self, t):
        super().sleep_until(t)
        self.sample()


def simulate_force(controller: str, environment: str = "flat", ke=1000.0, xe_error: float = 0.0,
                   fd=5.0, *, task: str | None = None, T: float = 0.005, duration: float = 4.0,
                   gains=None, uncertainty: bool = True, friction=(5.0, 8.0),
                   payload: float = 10.0, noise_pct: float = 0.0, noise_abs: float = 0.0,
                   bias=(0.0, 0.0, 0.0), seed: int = 0, be: float = 0.0, standoff: float = 0.05,
                   env_options: dict | None = None,
                   task_options: dict | None = None, keep_log: bool = False,
                   **options) -> dict:
    """Run one force controller on one environment; return the JSON-ready result.

    ``ke``: N/m or a profile name ("7.43", "7.85", "7.93", "8.45"); ``xe_error``: dx_e (m, the
    controller's surface estimate x'_e = x_e + dx_e, positive inside); ``fd``: N or "7.86" /
    "7.94"; ``gains``: (kp, kd) per task-frame axis or a Gains; remaining ``options`` go to the
    controller (eta, m, kp_contact, kd_contact, reference, ke_hat, inner, law, ...).
    """
    if controller not in FORCE_CONTROLLERS:
        raise ConfigError("controller", controller,
                          "one of " + ", ".join(sorted(FORCE_CONTROLLERS)))
    if environment not in ENVIRONMENTS:
        raise ConfigError("environment", environment, "one of " + ", ".join(ENVIRONMENTS))
    if not isinstance(ke, str) and not callable(ke):
        check_positive("ke", ke)
    if not isinstance(fd, str) and not callable(fd):
        check_positive("fd", fd)
    try:
        xe_error = float(xe_error)
    except (TypeError, ValueError):
        raise ConfigError("xe_error", xe_error, "a finite number (m)") from None
    if not math.isfinite(xe_error) or abs(xe_error) > 0.5:
        raise ConfigError("xe_error", xe_error, "a finite number in [-0.5, 0.5] m")
    T = check_positive("T", T)
    task = task or DEFAULT_TASK[environment]
    env = Environment(environment, ke, be, **(env_options or {}))
    topts = dict(task_options or {})
    if task != "circle":   # the wall tasks follow the environment's plane
        topts.setdefault("wall_x", float(env.p0[0]))
        topts.setdefault("wall_z", float(env.p0[2]))
    table, start = make_task(task, T, duration, fd, xe_error, standoff=standoff, **topts)
    env.check_reachable(points=[table.x[0], table.x[-1], start])
    nominal_model = RobotModel(nominal())
    true_params = true_robot(payload, *friction) if uncertainty else nominal()
    q0 = nominal_model.ik(start)
    qd0 = np.linalg.solve(nominal_model.jacobian(q0), table.xd[0])
    plant = Plant(true_params, T, q0=q0, qd0=qd0, contact=env)
    sensor_model = ForceSensorModel(noise_pct, noise_abs, bias, seed)
    fs = MemoryForceSensor()
    hw = Hardware(MemoryEncoder(plant), MemoryAmplifier(plant), fs)
    if gains is not None and not isinstance(gains, Gains):
        gains = Gains.of(*gains)
    if controller == "raic":        # its stability gate checks the loop with this arm in it
        options.setdefault("plant", true_params)
    ctl = force_pkg.make(controller, nominal_model, T, table, gains, **options)
    clock = ContactClock(plant, sensor_model, fs.source)
    clock.sample()
    ex = Executive(ctl, hw, table, clock)
    n = table.n
    log = {k: np.zeros((n, 3)) for k in ("x", "x_d", "f")}
    log.update({k: np.zeros(n) for k in ("t", "fe", "fd", "fe_meas")})
    R = table.frame
    ex.start()
    x = np.zeros(3)
    k_done = 0
    for k in range(n):
        nominal_model.fk(plant.q, out=x)
        log["t"][k] = plant.t
        log["x"][k] = x
        log["x_d"][k] = table.x[k]
        log["f"][k] = plant.f_contact
        log["fe"][k] = plant.fe
        log["fd"][k] = table.f[k]
        log["fe_meas"][k] = R[0] @ fs.source[0:3]
        k_done = k + 1
        if k == n - 1 or not ex.step():
            break
    for key in log:
        log[key] = log[key][:k_done]
    tan_err = (log["x_d"] - log["x"]) @ R[1:].T
    metrics = force_metrics(log["t"], log["fe"], log["fd"], tan_err)
    normal_pos = log["x"] @ R[0]
    result = {
        "controller": controller,
        "title": FORCE_CONTROLLERS[controller][4],
        "environment": env.describe(),
        "task": task,
        "T": T,
        "duration": duration,
        "xe_error": xe_error,
        "fd": fd if not callable(fd) else getattr(fd, "__name__", "profile"),
        "uncertainty": bool(uncertainty),
        "friction": list(friction) if uncertainty else [0.0, 0.0],
        "noise_pct": noise_pct,
        "gains": {"kp": ctl.gains.kp.tolist(), "kd": ctl.gains.kd.tolist()},
        "metrics": metrics,
        "max_penetration_mm": float(max(0.0, np.max(normal_pos - R[0] @ env.p0)) * 1e3)
        if environment in ("flat", "tilted") else None,
    }
    if ex.stopped_reason:
        result["safe_stop"] = ex.stopped_reason
    result["diagnostics"] = ctl.diagnostics()
    if keep_log:
        log["tan_err"] = tan_err
        log["normal_pos"] = normal_pos
        log["xe_true"] = np.array([R[0] @ env.p0 + env.offset((xk - env.p0) @ env.tangent)
                                   for xk in log["x"]])
        log["xe_hat"] = table.xe
        result["_log"] = log
    return result


def force_figure(runs, path, title="", position="normal"):
    """Force (top) and position (bottom) against time for one or more runs, like the thesis's
    force-tracking figures. ``runs``: list of (label, result-with-_log). ``position``:
    "normal" (tool and surface along n) or "tangent" (path error along the surface)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lab.plots import _atomic_savefig, zoom_inset

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    ax = axes[0]
    first = True
    zoom = []
    for label, r in runs:
        log = r["_log"]
        ax.plot(log["t"], log["fe"], label=f"f_e {label}", lw=1.2)
        zoom.append((log["t"], log["fe"], {"lw": 1.0}))
        if first:
            ax.plot(log["t"], log["fd"], "k--", lw=1.0, zorder=3, label="f_d (dashed)")
            first = False
    ax.set_ylabel("contact force (N)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title)
    touches, span = [], 0.0        # the contact transients: from the first touch of any run
    for _, r in runs:
        t_r, fe_r = np.asarray(r["_log"]["t"]), np.asarray(r["_log"]["fe"])
        hit = np.nonzero(np.abs(fe_r) > 1e-6)[0]
        if len(hit):
            touches.append(float(t_r[hit[0]]))
        span = max(span, float(t_r[-1] - t_r[0]) if len(t_r) else 0.0)
    if touches and span > 3.0:
        log0 = runs[0][1]["_log"]
        zoom.append((log0["t"], log0["fd"], {"color": "k", "ls": "--", "lw": 0.8}))
        width = min(0.6, max(0.3, max(touches) - min(touches) + 0.25), 0.1 * span)
        zoom_inset(ax, zoom, max(0.0, min(touches) - 0.05), width)
    ax = axes[1]
    first = True
    for label, r in runs:
        log = r["_log"]
        if position == "normal":
            ax.plot(log["t"], log["normal_pos"] * 1e3, lw=1.2, label=f"x {label}")
            if first:
                ax.plot(log["t"], log["xe_true"] * 1e3, "k--", lw=1.0, label="surface x_e")
                first = False
            ax.set_ylabel("position along n (mm)")
        else:
            ax.plot(log["t"], np.linalg.norm(log["tan_err"], axis=1) * 1e3, lw=1.2, label=label)
            ax.set_ylabel("path error along the surface (mm)")
    ax.set_xlabel("t (s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def simulate_cartesian(scheme: str = "none", *, cycles: int = 2, T: float = 0.005, gains=None,
                       uncertainty: bool = True, friction=(5.0, 8.0), payload: float = 10.0,
                       robot=None, keep_log: bool = False, circle_start_deg: float = 0.0,
                       **options) -> dict:
    """Ch. 6: one Cartesian scheme (:mod:`firmware_py.cartesian.schemes`) on the 45-degree
    circle, through the executive; per cycle E_p = sum ||X_d - X||^2, E_v = sum ||Xd_d - Xd||^2
    (6.25) over samples k = cN+1 .. (c+1)N, and the NN output range during the cycle.
    ``robot``: the true plant's RobotParams (overrides uncertainty / friction / payload, e.g.
    the payload spread along link 3 of the thesis condition). ``circle_start_deg``: where the
    circle's cycles start (trajectories.Circle; the thesis condition's 270)."""
    from firmware_py.cartesian.schemes import CartesianScheme
    from firmware_py.cartesian.table import circle_table

    if int(cycles) != cycles or cycles < 1:
        raise ConfigError("cycles", cycles, "an integer >= 1")
    table = circle_table(T, start_deg=circle_start_deg)
    model = RobotModel(nominal())
    if gains is None:
        gains = (Gains.of(100.0, 20.0) if scheme not in ("fel", "rct", "pd")
                 else Gains.of(1e4, 500.0))
    elif not isinstance(gains, Gains):
        gains = Gains.of(*gains)
    if robot is not None:
        true_params = robot
    else:
        true_params = true_robot(payload, *friction) if uncertainty else nominal()
    plant = Plant(true_params, T, q0=table.q[0], qd0=table.qd[0])
    hw = Hardware(MemoryEncoder(plant), MemoryAmplifier(plant))
    ctl = CartesianScheme(model, gains, T, task=table, scheme=scheme, **options)
    ex = Executive(ctl, hw, table, LockstepClock(plant))
    n = table.n
    steps = n * int(cycles)
    X = np.zeros((steps + 1, 3))
    Xd = np.zeros((steps + 1, 3))
    phi = np.zeros((steps + 1, 3))
    J = np.zeros((3, 3))
    ex.start()
    done = steps
    for k in range(steps + 1):
        model.fk(plant.q, out=X[k])
        model.jacobian(plant.q, out=J)
        Xd[k] = J @ plant.qd
        if k > 0:
            phi[k] = ctl.phi
        if k == steps:
            break
        if not ex.step():
            done = k + 1
            break
    idx = np.arange(steps + 1) % n
    ex_, exd = table.x[idx] - X, table.xd[idx] - Xd
    cyc = []
    for c in range(int(cycles)):
        s = slice(c * n + 1, min((c + 1) * n + 1, done + 1))
        if s.start >= s.stop:
            break
        cyc.append({"E_p": float(np.sum(ex_[s] ** 2)), "E_v": float(np.sum(exd[s] ** 2)),
                    "E_c": float(np.sum(ex_[s] ** 2)),
                    "phi_min": float(phi[s].min()), "phi_max": float(phi[s].max())})
    result = {"scheme": scheme, "name": ctl.name, "T": T, "gains": {"kp": gains.kp.tolist(),
                                                                   "kd": gains.kd.tolist()},
              "cycles": cyc, "diagnostics": ctl.diagnostics()}
    if ex.stopped_reason:
        result["safe_stop"] = ex.stopped_reason
    if keep_log:
        result["_log"] = {"t": np.arange(steps + 1) * T, "err": np.linalg.norm(ex_, axis=1),
                          "phi": phi}
    return result


BENCH_TASK_CONTROLLERS = tuple(sorted(FORCE_CONTROLLERS)) + tuple(
    "cart-" + s for s in ("none", "s1", "s2", "s3", "s4", "fel", "rct"))


def bench_rig(name: str, T: float = 0.005):
    """(controller, step) for ``nnctl bench``: a force controller on the tilted-plane circle
    (or "cart-<scheme>" on the 45-degree circle) run 300 cycles closed loop into contact, then
    ``step()`` = one ``update`` on the last measurement (the learning laws keep learning)."""
    from firmware_py.controllers.base import Measurement, Reference

    model = RobotModel(nominal())
    if name.startswith("cart-"):
        from firmware_py.cartesian.schemes import CartesianScheme
        from firmware_py.cartesian.table import circle_table

        scheme = name[5:]
        table = circle_table(T)
        eta = {"s4": 1e-5, "fel": 1e-6, "rct": 8e-7}.get(scheme, 0.01)
        g = Gains.of(1e4, 500.0) if scheme in ("fel", "rct") else Gains.of(100.0, 20.0)
        c = CartesianScheme(model, g, T, task=table, scheme=scheme, eta=eta)
        plant = Plant(true_robot(10.0, 5.0, 8.0), T, q0=table.q[0], qd0=table.qd[0])
    else:
        env = Environment("tilted", 1000.0, 0.0)
        table, start = make_task("circle", T, 4.0, 5.0, 0.0)
        c = force_pkg.make(name, model, T, table)
        plant = Plant(true_robot(10.0, 5.0, 8.0), T, q0=model.ik(start), contact=env)
    m, r, tau = Measurement(), Reference(), np.zeros(3)
    np.copyto(m.q, plant.q)
    np.copyto(m.qd, plant.qd)
    c.reset(m, r)
    for k in range(300):
        np.copyto(m.q, plant.q)
        np.copyto(m.qd, plant.qd)
        if plant.contact is not None:
            m.wrench[:3] = plant.f_contact
        c.update(k * T, T, m, r, tau)
        plant.command(tau)
        plant.advance()
    t = 300 * T
    return c, lambda: c.update(t, T, m, r, tau)
