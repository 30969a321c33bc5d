"""Per-step cost of the 9-6-3 network (4.5.2): forward, update, fused forward_update, for the
feed-forward and the diagonal recurrent net, compiled and pure-Python reference.

Each call is timed on its own with time.perf_counter_ns, so the figure includes the Python method
call and the numba dispatch (~1 us of the ~1.3 us fused step), i.e. what a controller step pays;
median and p99 in microseconds, garbage collector off during the timed loops.

    python benchmarks/bench_network.py [--steps 20000] [--ref-steps 20000] [--ff-only]
"""
from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from firmware_py.nn.network import Network


def _time(fn, n: int) -> np.ndarray:
    ns = np.empty(n, np.int64)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn(i)
        ns[i] = clock() - t0
    return ns


def bench(recurrent: bool, use_jit: bool, steps: int, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    net = Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=seed, use_jit=use_jit)
    rng = np.random.default_rng(seed)
    xs = list(rng.normal(size=(steps, 9)))           # row views made up front, not in the loop
    vs = list(rng.normal(scale=0.1, size=(steps, 3)))
    out = np.empty(3)
    eta, alpha = 0.01, 0.9
    warm = min(steps, 200)
    for i in range(warm):  # compile (first run) and settle caches
        net.forward_update(xs[i], vs[i], eta, alpha, out)
    results = []
    gc.disable()  # keep collector pauses out of the percentiles
    try:
        results.append(("forward", _time(lambda i: net.forward(xs[i], out), steps)))
        results.append(("update", _time(lambda i: net.update(vs[i], eta, alpha), steps)))
        results.append(("forward_update",
                        _time(lambda i: net.forward_update(xs[i], vs[i], eta, alpha, out), steps)))
    finally:
        gc.enable()
    return results


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="timed calls per operation (jit)")
    ap.add_argument("--ref-steps", type=int, default=20_000, help="timed calls per operation (reference)")
    ap.add_argument("--ff-only", action="store_true", help="skip the diagonal recurrent net")
    args = ap.parse_args(argv)
    print(f"{'net':6} {'impl':9} {'operation':15} {'steps':>7} {'median us':>10} {'p99 us':>10}")
    for recurrent in ((False,) if args.ff_only else (False, True)):
        for use_jit, steps in ((True, args.steps), (False, args.ref_steps)):
            for name, ns in bench(recurrent, use_jit, steps):
                us = ns / 1e3
                print(f"{'DRNN' if recurrent else 'FF':6} {'jit' if use_jit else 'reference':9} "
                      f"{name:15} {steps:7d} {np.median(us):10.2f} {np.percentile(us, 99):10.2f}")


if __name__ == "__main__":
    main()
