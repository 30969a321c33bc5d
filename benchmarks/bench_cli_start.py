"""Start-up time of ``nnctl --help`` and of every ``nnctl X --help`` (issue 18, target 0.3 s).

    python benchmarks/bench_cli_start.py [--runs N] [--json]

Each command runs N times as a fresh ``python -m nnctl ... --help`` process. Prints, per
command, the median and worst wall time and the median CPU time (user + sys of the child, from
``getrusage``), with the machine's load average: on a shared machine the wall time waits for a
core, the CPU time is what the command itself costs.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def commands() -> list[list[str]]:
    sys.path.insert(0, ROOT)
    from nnctl.main import SUBCOMMANDS

    return [["--help"], ["--version"]] + [[name, "--help"] for name in SUBCOMMANDS]


def time_one(argv: list[str]) -> tuple[float, float]:
    """(wall s, user+sys CPU s) of one ``python -m nnctl ARGV`` process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "nnctl", *argv], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    rows = []
    for cmd in commands():
        samples = [time_one(cmd) for _ in range(a.runs)]
        walls, cpus = [s[0] for s in samples], [s[1] for s in samples]
        rows.append({"command": "nnctl " + " ".join(cmd), "runs": a.runs,
                     "wall_median_s": statistics.median(walls), "wall_max_s": max(walls),
                     "cpu_median_s": statistics.median(cpus), "cpu_max_s": max(cpus)})
    load = (load0 + os.getloadavg()[0]) / 2
    if a.json:
        json.dump({"load_average": load, "cpus": os.cpu_count(), "rows": rows}, sys.stdout,
                  indent=2)
        print()
        return 0
    print(f"load average {load:.1f} on {os.cpu_count()} CPUs, {a.runs} runs each")
    print(f"{'command':<28} {'wall median':>12} {'wall max':>9} {'CPU median':>11} {'CPU max':>8}")
    for r in rows:
        print(f"{r['command']:<28} {r['wall_median_s']:>10.3f} s {r['wall_max_s']:>7.3f} s "
              f"{r['cpu_median_s']:>9.3f} s {r['cpu_max_s']:>6.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
