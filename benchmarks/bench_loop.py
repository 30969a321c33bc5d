"""The real-time loop, controller and plant benchmarks: the same code as ``nnctl bench``.

    python benchmarks/bench_loop.py [--json] [--duration 10] [--rates 1000,200] [...]

Targets (the executive issue): RCT I step median <= 2 us, p99 <= 5 us, 0 allocations; plant
step >= 1000x real time; 1 kHz with SCHED_FIFO: missed deadlines <= 0.1 % over 60 s and p99
wake-up latency <= 300 us (``--rates 1000 --duration 60``); 200 Hz: no missed deadline over
10 minutes (``--rates 200 --duration 600``). See docs/executive.md for measured values.
"""
from __future__ import annotations

import sys

from nnctl.main import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
