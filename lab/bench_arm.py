"""Step cost of the n-joint controllers and plant of a shipped arm (``nnctl bench --robot``).

Every n-joint scheme (controllers.make on the arm's ChainModel: the general law of
firmware_py/controllers/nlink.py, one compiled call on its address table) is timed with the
measurement 0.01 rad off the home pose (learning schemes keep learning): median / p99 us, and
allocator calls per cycle (firmware_py/rt/alloccount.py, every CPython allocator domain). The
plant (hil/plant_n.py, adaptive RK4 with the arm's payload and friction) is timed for one period
closed loop under PD holding the home pose; real-time factor = period / median period.
Wall-clock figures on a shared machine: compare within one run.
"""
from __future__ import annotations

import gc
import time

import numpy as np


def _stats(ns) -> dict:
    us = np.asarray(ns, float) / 1000.0
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}


def bench_arm(robot: str, steps: int = 5000, alloc_steps: int = 2000, T: float | None = None):
    from firmware_py import controllers as ctl
    from firmware_py.controllers import Measurement, Reference, nlink
    from firmware_py.model import robots
    from firmware_py.model.chain import ChainModel
    from firmware_py.rt import alloccount
    from firmware_py.trajectories_n import CIRCLES, ETA_FACTOR, HOME
    from hil.plant_n import PlantN, friction_table

    arm = robots.arm(robot)
    n = arm.n
    T = CIRCLES.get(robot, {}).get("T", 0.005) if T is None else T
    model = ChainModel(arm.P, arm)
    q0 = np.array(HOME.get(robot, np.clip(np.zeros(n), arm.lower, arm.upper)), float)
    out = {"robot": robot, "joints": n, "T": T, "controllers": {}}
    gc.collect()
    gc.disable()
    try:
        for scheme in nlink.NAMES:
            gains, scale = nlink.scaled_setup(model, q0, name=scheme)
            opts = {}
            if scheme in nlink.NEURAL:
                opts = {"signal_scale": scale,
                        "eta": nlink.SCHEMES[scheme].eta * ETA_FACTOR.get(robot, 1.0)}
            c = ctl.make(scheme, model, gains, T, **opts)
            m, r, tau = Measurement(n), Reference(n), np.zeros(n)
            m.q[:], r.q[:] = q0 + 0.01, q0
            c.reset(m, r)

            def step(c=c, m=m, r=r, tau=tau):
                c.update(0.0, T, m, r, tau)
            a = alloccount.measure(step, alloc_steps) if alloccount.available() else None
            ns = np.empty(steps, np.int64)
            clock = time.perf_counter_ns
            for k in range(steps):
                t0 = clock()
                step()
                ns[k] = clock() - t0
            out["controllers"][scheme] = dict(_stats(ns), allocs_per_step=(
                None if a is None else a["per_call"]))
        u = robots.uncertainty(robot, arm)
        from hil.plant_n import with_payload

        plant = PlantN(with_payload(arm.P, u.payload),
                       friction_table(n, u.coulomb, u.viscous, u.width, u.offset), T, q0=q0)
        g, _ = nlink.scaled_setup(model, q0)
        pd = ctl.make("pd", model, g, T)
        m, r, tau = Measurement(n), Reference(n), np.zeros(n)
        r.q[:] = q0

        def period():
            np.copyto(m.q, plant.q)
            np.copyto(m.qd, plant.qd)
            pd.update(0.0, T, m, r, tau)
            np.copyto(plant.tau_cmd, tau)
            plant.advance()
        for _ in range(200):
            period()
        a = alloccount.measure(period, min(alloc_steps, 2000)) if alloccount.available() else None
        ns = np.empty(min(steps, 2000), np.int64)
        for k in range(len(ns)):
            t0 = time.perf_counter_ns()
            plant.advance()
            ns[k] = time.perf_counter_ns() - t0
            np.copyto(m.q, plant.q)
            np.copyto(m.qd, plant.qd)
            pd.update(0.0, T, m, r, tau)
            np.copyto(plant.tau_cmd, tau)
        st = _stats(ns)
        out["plant"] = dict(st, allocs_per_period_with_pd=None if a is None else a["per_call"],
                            realtime_factor=T / (st["median_us"] * 1e-6))
    finally:
        gc.enable()
    return out
