"""Seconds numba spends compiling each kernel during one ``nnctl`` command (first run: run it on
an empty cache, ``XDG_CACHE_HOME=$(mktemp -d)``).

    XDG_CACHE_HOME=$(mktemp -d) python benchmarks/compile_times.py hil --controller rct1 \\
        --trajectory circle --cycles 2

A listener on numba's ``numba:compile`` events records each compile's wall time (inclusive: a
kernel's time contains the callees it compiles, shown one level deeper), in this process only
(the emulator and the compile helper are other processes). Printed to stderr after the
command's own output: the total of the outermost compiles, the run's wall time, the slowest 40.
"""
from __future__ import annotations

import sys
import time


def main() -> int:
    from numba.core import event

    rows, stack = [], []

    class Listener(event.Listener):
        def on_start(self, ev):
            stack.append(time.perf_counter())

        def on_end(self, ev):
            t0 = stack.pop()
            f = getattr(ev.data.get("dispatcher"), "py_func", None)
            name = f"{getattr(f, '__module__', '')}.{getattr(f, '__qualname__', f)}"
            rows.append((time.perf_counter() - t0, len(stack), name,
                         str(ev.data.get("args"))[:60]))

    event.register("numba:compile", Listener())
    start = time.perf_counter()
    from nnctl.main import main as nnctl_main

    try:
        return nnctl_main(sys.argv[1:])
    finally:
        top = sum(r[0] for r in rows if r[1] == 0)
        print(f"# compiles (outermost) {top:.2f} s, wall {time.perf_counter() - start:.2f} s",
              file=sys.stderr)
        for sec, depth, name, args in sorted(rows, key=lambda r: -r[0])[:40]:
            print(f"{sec:7.2f}  depth {depth}  {name} {args}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
