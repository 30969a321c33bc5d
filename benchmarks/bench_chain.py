"""The n-joint model and controllers: error against Pinocchio, allocator calls, step time.

    python benchmarks/bench_chain.py [--states 200] [--steps 5000] [--robots puma3,puma560,panda]

1. Model check: worst relative error (max |ours - Pinocchio| / max |Pinocchio|) of RNEA, CRBA,
   forward dynamics (Cholesky vs ABA), FK (position, rotation), Jacobian and J-dot
   (LOCAL_WORLD_ALIGNED, tip frame) over random states q in [-pi, pi], qd in [-3, 3],
   qdd in [-10, 10], tau in [-50, 50] (seed 19).
2. Allocator calls per cycle, median / p99 step time of every n-joint scheme and of the plant:
   lab/bench_arm.py (also ``nnctl bench --robot NAME``).

Needs pinocchio and numba. Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from lab.bench_arm import bench_arm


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


def python_calls(name, n=2000):
    """Allocator calls and median us of one inverse-dynamics call made from Python: Pinocchio's
    ``pin.rnea`` (returns a new array) and our kernel through numba's dispatcher (one MemInfo
    per array argument); the controllers call the kernel inside one compiled step instead."""
    import pinocchio as pin

    from firmware_py.model import chain, robots, urdf
    from firmware_py.rt import alloccount

    arm = robots.arm(name)
    model = urdf.pinocchio_model(arm)
    data = model.createData()
    q, qd, qdd = np.full(arm.n, 0.3), np.full(arm.n, 0.2), np.full(arm.n, 0.1)
    W, out = np.zeros((arm.n, chain.WCOLS)), np.zeros(arm.n)
    res = {}
    for key, f in (("pinocchio_rnea", lambda: pin.rnea(model, data, q, qd, qdd)),
                   ("chain_rnea_from_python", lambda: chain.rnea(arm.P, q, qd, qdd, W, out))):
        a = alloccount.measure(f, n) if alloccount.available() else None
        ns = np.empty(n, np.int64)
        for k in range(n):
            t0 = time.perf_counter_ns()
            f()
            ns[k] = time.perf_counter_ns() - t0
        res[key] = {"allocs_per_call": None if a is None else a["per_call"],
                    "median_us": float(np.median(ns)) / 1e3}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=200)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--robots", default="puma3,puma560,panda")
    a = p.parse_args(argv)
    out = {}
    for name in a.robots.split(","):
        out[name] = {"model_check": model_check(name, a.states),
                     "python_calls": python_calls(name),
                     "cycles": bench_arm(name, a.steps, min(a.steps, 2000))}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
