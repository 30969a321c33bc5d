"""HIL timing figures: lockstep cycle cost per transport, real-time misses / latency / bus load.

    python benchmarks/bench_hil.py                      # lockstep per transport + short real-time runs
    python benchmarks/bench_hil.py --realtime-s 60      # the 60 s figures of docs/hil.md
    python benchmarks/bench_hil.py --only realtime --rates 1000

Real-time figures depend on the machine and on what else runs on it: the load average is
printed with each line (and SCHED_FIFO is used when permitted, see docs/hil.md).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hil.runner import run_hil  # noqa: E402


def lockstep(controller: str, cycles: int) -> None:
    print(f"lockstep, {controller} on circle, {cycles} cycle(s) at 200 Hz")
    print(f"{'transport':>11} {'cycles':>7} {'wall s':>7} {'us/cycle':>9} {'p50 us':>7} "
          f"{'p99 us':>7} {'E_p(2)':>10} {'lost':>5}")
    for tr in ("virtual", "socketcand", "slcan"):
        r = run_hil(controller, "circle", cycles=cycles, transport=tr)
        h, lat = r["hil"], r["loop"]["latency_us"]
        print(f"{tr:>11} {h['cycles_run']:>7} {h['wall_s']:>7.2f} "
              f"{1e6 * h['wall_s'] / h['cycles_run']:>9.0f} {lat['p50']:>7.0f} {lat['p99']:>7.0f} "
              f"{r['cycles'][-1]['E_p']:>10.3g} {r['bus']['frames_lost']:>5}")


def realtime(controller: str, rates, seconds: float, transport: str, as_json: bool) -> None:
    print(f"real time, {controller} on circle over {transport}, ~{seconds:g} s per rate")
    print(f"{'rate':>6} {'cycles':>7} {'missed':>6} {'rate %':>7} {'p50 us':>7} {'p99 us':>7} "
          f"{'p99.9':>7} {'max us':>7} {'wake p99':>8} {'bus %':>6} {'lost':>5}  sched / load")
    for rate in rates:
        cycles = max(1, math.ceil(seconds / 4.0))
        r = run_hil(controller, "circle", cycles=cycles, rate=rate, clock="realtime",
                    transport=transport)
        loop, bus, h = r["loop"], r["bus"], r["hil"]
        lat, wake = loop["latency_us"], loop["wake_us"]
        print(f"{rate:>6g} {h['cycles_run']:>7} {loop['missed']:>6} {100 * loop['miss_rate']:>7.3f} "
              f"{lat['p50']:>7.0f} {lat['p99']:>7.0f} {lat['p999']:>7.0f} {lat['max']:>7.0f} "
              f"{wake.get('p99', 0):>8.0f} {bus['load_pct']:>6.1f} {bus['frames_lost']:>5}  "
              f"{h['sched']} / {', '.join(f'{x:.1f}' for x in h['load_average'] or [])}")
        if as_json:
            print(json.dumps({"rate": rate, "loop": loop, "bus": bus, "hil": h}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=["lockstep", "realtime"], default=None)
    ap.add_argument("--controller", default="pd")
    ap.add_argument("--lockstep-controller", default="rct1")
    ap.add_argument("--cycles", type=int, default=2)
    ap.add_argument("--rates", default="200,1000", help="comma-separated control rates, Hz")
    ap.add_argument("--realtime-s", type=float, default=8.0, help="seconds per real-time run")
    ap.add_argument("--transport", default="socketcand")
    ap.add_argument("--json", action="store_true", help="also print the loop/bus JSON")
    a = ap.parse_args()
    if a.only in (None, "lockstep"):
        lockstep(a.lockstep_controller, a.cycles)
    if a.only in (None, "realtime"):
        realtime(a.controller, [float(x) for x in a.rates.split(",")], a.realtime_s, a.transport,
                 a.json)


if __name__ == "__main__":
    main()
