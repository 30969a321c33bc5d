"""Per-step compute time of each controller and of one plant step (median and p99, microseconds).

    python benchmarks/bench_controllers.py [--steps N]

Times ``controller.update`` on the circle's samples (compiled kernels, warmed up) and
``Plant.advance`` for one 5 ms period. Wall-clock on a shared machine: compare ratios within
one run, not across machines.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from firmware_py import trajectories
from firmware_py.controllers import CONTROLLERS, Measurement, Reference, gains_preset, make
from firmware_py.model import RobotModel, nominal, true_robot
from hil.plant import Plant


def percentiles(ns):
    a = np.asarray(ns, float) / 1000.0
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_controller(name, steps, tb, model):
    c = make(name, model, gains_preset("ch4"), tb.T)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    ns = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    meas.q[:], meas.qd[:] = tb.q[0], tb.qd[0]
    c.reset(meas, ref)
    for k in range(steps + 200):
        i = k % tb.n
        meas.q[:], meas.qd[:] = tb.q[i], tb.qd[i]
        ref.q[:], ref.qd[:], ref.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
        t0 = clock()
        c.update(k * tb.T, tb.T, meas, ref, tau)
        t1 = clock()
        if k >= 200:
            ns[k - 200] = t1 - t0
    return percentiles(ns)


def bench_plant(steps, T):
    plant = Plant(true_robot(), T, q0=[0.1, 0.5, -0.8])
    plant.command(RobotModel(true_robot()).gravity(plant.q))
    ns = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(steps + 50):
        t0 = clock()
        plant.advance()
        t1 = clock()
        if k >= 50:
            ns[k - 50] = t1 - t0
    # adaptive sub-steps: report the mean actually taken (plant.substeps is the finest count)
    return percentiles(ns), plant.substeps_taken / (steps + 50)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    tb = trajectories.make("circle").table(0.005)
    model = RobotModel(nominal())
    print(f"{'what':<24}{'median us':>12}{'p99 us':>12}")
    for name in sorted(CONTROLLERS):
        med, p99 = bench_controller(name, args.steps, tb, model)
        print(f"{'controller ' + name:<24}{med:>12.2f}{p99:>12.2f}")
    (med, p99), nsub = bench_plant(max(1000, args.steps // 10), 0.005)
    print(f"{'plant step (5 ms)':<24}{med:>12.2f}{p99:>12.2f}   "
          f"(at rest: {nsub:.1f} RK4 sub-steps per period on average; "
          f"{5000 / med:.0f}x real time at the median)")


if __name__ == "__main__":
    main()
