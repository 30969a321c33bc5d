"""The n-joint model and controllers: error against Pinocchio, allocator calls, step time.

    python benchmarks/bench_chain.py [--states 200] [--steps 5000] [--robots puma3,puma560,panda]

1. Model check: worst relative error (max |ours - Pinocchio| / max |Pinocchio|) of RNEA, CRBA,
   forward dynamics (Cholesky vs ABA), FK (position, rotation), Jacobian and J-dot
   (LOCAL_WORLD_ALIGNED, tip frame) over random states q in [-pi, pi], qd in [-3, 3],
   qdd in [-10, 10], tau in [-50, 50] (seed 19).
2. Allocator calls per cycle (firmware_py/rt/alloccount.py: the CPython allocator hooked) of
   one controller cycle (controllers.make on the ChainModel: the n-joint law, one compiled call
   on its address table) for every n-joint scheme, and of one plant period (hil/plant_n.py,
   adaptive RK4), at the arm's home pose.
3. Median and p99 wall time of the controller cycle and the plant period (shared machine:
   compare within one run).

Needs pinocchio and numba. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np


def model_check(name, states):
    import pinocchio as pin

    from firmware_py.model import chain, robots, urdf

    arm = robots.arm(name)
    n = arm.n
    model = urdf.pinocchio_model(arm)
    data = model.createData()
    fid = model.getFrameId(arm.tip)
    W, M, h = np.zeros((n, chain.WCOLS)), np.zeros((n, n)), np.zeros(n)
    out, R, p, J = np.zeros(n), np.zeros((3, 3)), np.zeros(3), np.zeros((6, n))
    rng = np.random.default_rng(19)
    worst = {}

    def rel(a, b):
        return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))

    def put(k, v):
        worst[k] = max(worst.get(k, 0.0), v)

    for _ in range(states):
        q, qd = rng.uniform(-math.pi, math.pi, n), rng.uniform(-3, 3, n)
        qdd, tau = rng.uniform(-10, 10, n), rng.uniform(-50, 50, n)
        chain.rnea(arm.P, q, qd, qdd, W, out)
        put("rnea", rel(out, pin.rnea(model, data, q, qd, qdd)))
        Mk = np.zeros((n, n))
        chain.mass_matrix(arm.P, q, W, Mk)
        Mp = pin.crba(model, data, q)
        put("crba", rel(Mk, np.triu(Mp) + np.triu(Mp, 1).T))
        chain.forward_dynamics(arm.P, q, qd, tau, W, M, h, out)
        put("forward_dynamics", rel(out, pin.aba(model, data, q, qd, tau)))
        pin.computeJointJacobiansTimeVariation(model, data, q, qd)
        pin.updateFramePlacements(model, data)
        chain.forward_kinematics(arm.P, q, W, R, p)
        put("fk_position", rel(p, data.oMf[fid].translation))
        put("fk_rotation", rel(R, data.oMf[fid].rotation))
        chain.jacobian(arm.P, q, W, J)
        put("jacobian", rel(J, pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)))
        chain.jacobian_dot(arm.P, q, qd, W, J)
        put("jacobian_dot", rel(J, pin.getFrameJacobianTimeVariation(
            model, data, fid, pin.LOCAL_WORLD_ALIGNED)))
    return {"states": states, "worst_relative": worst, "max": max(worst.values())}


def home(name, n):
    from firmware_py.trajectories_n import HOME

    return np.array(HOME.get(name, (0.3,) * n), float)


def cycles(name, steps):
    from firmware_py import controllers as ctl
    from firmware_py.controllers import Measurement, Reference, nlink
    from firmware_py.model import robots
    from firmware_py.model.chain import ChainModel
    from firmware_py.rt import alloccount
    from hil.plant_n import PlantN, friction_table

    arm = robots.arm(name)
    n, T = arm.n, 0.001
    model = ChainModel(arm.P, arm)
    q0 = home(name, n)
    res = {}
    for scheme in nlink.NAMES:
        gains, scale = nlink.scaled_setup(model, q0, name=scheme)
        opts = {"signal_scale": scale, "eta": 1e-4} if scheme in nlink.NEURAL else {}
        c = ctl.make(scheme, model, gains, T, **opts)
        m, r, tau = Measurement(n), Reference(n), np.zeros(n)
        m.q[:], r.q[:] = q0, q0 + 0.01
        c.reset(m, r)

        def step(c=c, m=m, r=r, tau=tau):
            c.update(0.0, T, m, r, tau)
        a = alloccount.measure(step, steps) if alloccount.available() else None
        ns = np.empty(steps, np.int64)
        for k in range(steps):
            t0 = time.perf_counter_ns()
            step()
            ns[k] = time.perf_counter_ns() - t0
        res[scheme] = {"allocator_calls_per_cycle": None if a is None else a["per_call"],
                       "median_us": float(np.median(ns)) / 1e3,
                       "p99_us": float(np.percentile(ns, 99)) / 1e3}
    plant = PlantN(arm.P, friction_table(n), T, q0=q0)
    plant.tau_cmd[:] = 0.0
    a = alloccount.measure(plant.advance, min(steps, 2000)) if alloccount.available() else None
    ns = np.empty(min(steps, 2000), np.int64)
    for k in range(len(ns)):
        t0 = time.perf_counter_ns()
        plant.advance()
        ns[k] = time.perf_counter_ns() - t0
    res["plant_period"] = {"allocator_calls_per_cycle": None if a is None else a["per_call"],
                           "median_us": float(np.median(ns)) / 1e3,
                           "real_time_factor": T / (float(np.median(ns)) / 1e9)}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=200)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--robots", default="puma3,puma560,panda")
    a = p.parse_args(argv)
    out = {}
    for name in a.robots.split(","):
        out[name] = {"model_check": model_check(name, a.states), "cycles": cycles(name, a.steps)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
