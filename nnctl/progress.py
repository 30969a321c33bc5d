"""Progress bars for the long jobs (hil, scenarios, reproduce, sweep, calibrate): tqdm on stderr.

A bar shows only when stdout is a terminal, ``--quiet`` / ``--json`` is not given and tqdm is
installed (the ``lab`` extra); otherwise every call here is a no-op. The real-time loop never
touches the bar: :func:`watch` samples a counter from its own thread.
"""
from __future__ import annotations

import sys
import threading


def enabled(quiet: bool = False) -> bool:
    if quiet or not sys.stdout.isatty():
        return False
    try:
        import tqdm  # noqa: F401
    except ImportError:
        return False
    return True


class Bar:
    """One tqdm bar. ``bar()`` / ``bar(row)``: one step done (reproduce, sweep);
    ``bar.start(total, reused)``: the sweep's count; ``bar.set(done, total)``: absolute."""

    def __init__(self, desc: str, total: int | None = None, *, on: bool = True, unit: str = "it"):
        self._bar = None
        if on:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
                             dynamic_ncols=True, mininterval=0.2)

    def start(self, total: int, reused: int = 0) -> None:
        if self._bar is not None:
            if reused:
                self._bar.write(f"{reused} points already in the output, {total} to run",
                                file=sys.stderr)
            self._bar.reset(total=total)

    def __call__(self, *_row) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def set(self, done: int, total: int | None = None) -> None:
        b = self._bar
        if b is not None:
            if not getattr(self, "_started", False):   # the rate counts from the loop's start
                self._started = True
                b.reset(total=total if total is not None else b.total)
            elif total is not None and b.total != total:
                b.total = total
            if done > b.n:
                b.update(done - b.n)        # update(): tqdm's rate and ETA stay right
            else:
                b.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class watch:
    """Context manager: every ``interval`` s, ``bar.set(get_done(), total)`` from a daemon
    thread (a busy job without its own callback, e.g. a calibration: ``get_done=None`` just
    keeps the elapsed time ticking)."""

    def __init__(self, bar: Bar, get_done=None, total: int | None = None, interval: float = 0.25):
        self.bar, self.get, self.total, self.interval = bar, get_done, total, interval
        self._stop = threading.Event()
        self._t = None

    def _run(self):
        while not self._stop.wait(self.interval):
            try:
                if self.get is not None:
                    self.bar.set(int(self.get()), self.total)
                elif self.bar._bar is not None:
                    self.bar._bar.refresh()
            except Exception:  # noqa: BLE001 - a bar never breaks the job
                return

    def __enter__(self):
        if self.bar._bar is not None:
            self._t = threading.Thread(target=self._run, name="nnctl-progress", daemon=True)
            self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._t is not None:
            self._t.join(timeout=1.0)
        self.bar.close()
