"""Real-time setup of the loop thread, and the wall-clock pacing of the executive.

:class:`RealtimeConfig` / :class:`RealtimeSession`: when permitted, for the calling thread (the
loop): ``SCHED_FIFO`` at a configurable priority, CPU affinity, ``mlockall(MCL_CURRENT |
MCL_FUTURE)`` through ctypes, timer slack 1 ns (``prctl(PR_SET_TIMERSLACK)``; only matters
outside SCHED_FIFO), a short GIL switch interval (so a non-real-time thread holding the GIL
hands it over within ~0.1 ms when the loop wakes), and the garbage collector frozen
(``gc.freeze()``) and disabled while the loop runs. Each setting the system refuses is a
warning naming it and the error (``require=True``: a :class:`RealtimeError` instead, exit 2 in
the CLI); ``session.report`` records what was requested and what was applied, for the run
summary. ``restore()`` undoes everything that was applied.

:class:`RealtimeClock`: the executive's clock for HIL and the robot: ``time.perf_counter``
(CLOCK_MONOTONIC), absolute deadlines from the executive (t0 + k T: no drift), and a pacing
strategy: ``"sleep"`` (``time.sleep`` of the remaining time; CPython 3.11 sleeps with
``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``) or ``"spin"`` (sleep until ``spin``
seconds before the deadline, then busy-wait on the clock). Neither allocates (floats come from
CPython's float free list).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import math
import os
import sys
import time
from dataclasses import dataclass

from firmware_py.errors import ConfigError
from firmware_py.executive import Clock

log = logging.getLogger("firmware_py.rt")

MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29


class RealtimeError(ConfigError):
    """A real-time setting was refused and ``require`` was set."""


@dataclass(frozen=True)
class RealtimeConfig:
    priority: int | None = 80               # SCHED_FIFO priority 1..99; None: keep the policy
    cpus: tuple | None = None               # CPU affinity of the loop thread; None: keep
    mlock: bool = True                      # mlockall(MCL_CURRENT | MCL_FUTURE)
    gc_freeze: bool = True                  # gc.freeze() + gc.disable() during the loop
    timer_slack_ns: int | None = 1          # prctl(PR_SET_TIMERSLACK)
    switch_interval: float | None = 2e-5    # sys.setswitchinterval while the loop runs (s)
    helper_priority: int | None = 1         # SCHED_FIFO priority of the telemetry writer
    require: bool = False                   # refused setting -> RealtimeError

    def __post_init__(self):
        if self.priority is not None:
            if isinstance(self.priority, bool) or int(self.priority) != self.priority \
                    or not 1 <= self.priority <= 99:
                raise ConfigError("priority", self.priority, "an integer in [1, 99] or None")
        if self.cpus is not None:
            cpus = tuple(self.cpus)
            if not cpus or any(isinstance(c, bool) or int(c) != c or c < 0 for c in cpus):
                raise ConfigError("cpus", self.cpus, "CPU numbers >= 0")
            object.__setattr__(self, "cpus", tuple(int(c) for c in cpus))
        if self.switch_interval is not None and not (0 < self.switch_interval < 1):
            raise ConfigError("switch_interval", self.switch_interval, "a number in (0, 1) s or None")


def parse_cpus(text: str | None):
    """'1' / '0,1' / '2-3' -> tuple of CPU numbers (None for None or '')."""
    if not text:
        return None
    out = []
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = part.split("-")
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise ConfigError("cpu", text, "CPU numbers like 1, 0,1 or 2-3") from None
    return tuple(out)


def _libc():
    name = ctypes.util.find_library("c") or None
    return ctypes.CDLL(name, use_errno=True)


class RealtimeSession:
    """Apply a :class:`RealtimeConfig` to the calling thread; ``restore()`` undoes it.

    ``report``: {setting: {"requested": ..., "applied": bool, "detail": str}}; ``refused``: the
    names of the settings that could not be applied. A context manager.
    """

    def __init__(self, config: RealtimeConfig | None = None):
        self.config = config or RealtimeConfig()
        self.report: dict = {}
        self._undo: list = []
        self.applied = False

    @property
    def refused(self) -> list:
        return [k for k, v in self.report.items() if not v["applied"]]

    def _result(self, name, requested, ok, detail=""):
        self.report[name] = {"requested": requested, "applied": bool(ok), "detail": detail}
        if not ok:
            msg = f"real-time setting refused: {name} = {requested!r}: {detail}"
            if self.config.require:
                self.restore()
                raise RealtimeError(name, requested, f"permission to apply it ({detail}); "
                                    "or run without --require-rt")
            log.warning("%s", msg)

    def apply(self) -> dict:
        cfg = self.config
        self.applied = True
        if cfg.priority is not None:
            self._apply_fifo(cfg.priority)
        if cfg.cpus is not None:
            self._apply_affinity(cfg.cpus)
        if cfg.mlock:
            self._apply_mlock()
        if cfg.timer_slack_ns is not None:
            self._apply_slack(cfg.timer_slack_ns)
        if cfg.switch_interval is not None:
            old = sys.getswitchinterval()
            sys.setswitchinterval(cfg.switch_interval)
            self._undo.append(lambda: sys.setswitchinterval(old))
            self._result("switch_interval", cfg.switch_interval, True, f"was {old}")
        if cfg.gc_freeze:
            was = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()

            def undo_gc():
                gc.unfreeze()
                if was:
                    gc.enable()
            self._undo.append(undo_gc)
            self._result("gc_freeze", True, True, f"{gc.get_freeze_count()} objects frozen")
        return self.report

    def _apply_fifo(self, prio):
        if not hasattr(os, "sched_setscheduler"):
            self._result("sched_fifo", prio, False, "os.sched_setscheduler unavailable")
            return
        try:
            old_pol = os.sched_getscheduler(0)
            old_par = os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(prio)))
        except OSError as e:
            self._result("sched_fifo", prio, False,
                         f"{e.strerror or e} (needs root, CAP_SYS_NICE or an rtprio limit)")
            return

        def undo():
            try:
                os.sched_setscheduler(0, old_pol, old_par)
            except OSError:
                pass
        self._undo.append(undo)
        self._result("sched_fifo", prio, True, "SCHED_FIFO")

    def _apply_affinity(self, cpus):
        try:
            old = os.sched_getaffinity(0)
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError, AttributeError) as e:
            self._result("cpu_affinity", list(cpus), False, str(getattr(e, "strerror", e) or e))
            return
        self._undo.append(lambda: os.sched_setaffinity(0, old))
        self._result("cpu_affinity", list(cpus), True, f"was {sorted(old)}")

    def _apply_mlock(self):
        try:
            libc = _libc()
            r = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
            err = ctypes.get_errno()
        except (OSError, AttributeError) as e:
            self._result("mlockall", "MCL_CURRENT|MCL_FUTURE", False, str(e))
            return
        if r != 0:
            self._result("mlockall", "MCL_CURRENT|MCL_FUTURE", False,
                         f"{os.strerror(err)} (needs CAP_IPC_LOCK or a memlock limit)")
            return
        self._undo.append(lambda: libc.munlockall())
        self._result("mlockall", "MCL_CURRENT|MCL_FUTURE", True, "")

    def _apply_slack(self, ns):
        try:
            libc = _libc()
            r = libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), 0, 0, 0)
            err = ctypes.get_errno()
        except (OSError, AttributeError) as e:
            self._result("timer_slack_ns", ns, False, str(e))
            return
        if r != 0:
            self._result("timer_slack_ns", ns, False, os.strerror(err))
            return
        self._undo.append(lambda: libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(0), 0, 0, 0))
        self._result("timer_slack_ns", ns, True, "")

    def restore(self) -> None:
        while self._undo:
            try:
                self._undo.pop()()
            except Exception as e:   # undo must not mask the run's own outcome
                log.warning("real-time restore step failed: %s", e)
        self.applied = False

    def __enter__(self):
        self.apply()
        return self

    def __exit__(self, *exc):
        self.restore()
        return False


def demote_current_thread() -> None:
    """Put the calling thread back to SCHED_OTHER (threads inherit the creator's policy)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def set_helper_priority(priority: int | None) -> bool:
    """A helper thread (telemetry writer) of a real-time loop: SCHED_FIFO at a low priority,
    else SCHED_OTHER. Why not SCHED_OTHER always: the helper takes the GIL in short bursts, and
    if other processes' threads preempt it while it holds the GIL, the loop (which needs the
    GIL on every wake-up) waits for a whole time slice - a priority inversion through the GIL.
    At SCHED_FIFO 1 it is never preempted by ordinary load and drops the GIL within one switch
    interval. Returns True if the real-time policy was applied."""
    if priority is None:
        demote_current_thread()
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (OSError, AttributeError):
        demote_current_thread()
        return False


class RealtimeClock(Clock):
    """Wall-clock pacing for HIL and the robot (see the module docstring).

    ``pacing``: "sleep" or "spin"; ``spin``: seconds before each deadline at which sleeping
    stops and busy-waiting starts (pacing "spin" only).
    """

    PACINGS = ("sleep", "spin")

    def __init__(self, pacing: str = "sleep", spin: float = 100e-6):
        if pacing not in self.PACINGS:
            raise ConfigError("pacing", pacing, "one of " + ", ".join(self.PACINGS))
        if not (math.isfinite(spin) and 0 <= spin < 0.1):
            raise ConfigError("spin", spin, "a number of seconds in [0, 0.1)")
        self.pacing = pacing
        self.spin = float(spin) if pacing == "spin" else 0.0
        self.now = time.perf_counter        # bound once: no per-call attribute lookups

    def now(self) -> float:  # replaced per instance in __init__ (kept for the ABC)
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        now = time.perf_counter
        dt = t - now() - self.spin
        if dt > 0.0:
            time.sleep(dt)
        if self.spin > 0.0:
            while now() < t:
                pass


def machine_load() -> dict:
    """The machine's load at this moment (for benchmark reports)."""
    out = {"cpus": os.cpu_count()}
    try:
        out["loadavg"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return out


def cpu_times() -> tuple:
    """(busy, total, steal) jiffies over all CPUs from /proc/stat (None if unavailable).
    steal: time the hypervisor ran something else on our virtual CPUs (no in-guest priority
    helps against it)."""
    try:
        with open("/proc/stat") as f:
            parts = f.readline().split()[1:]
        v = [int(x) for x in parts]
        idle = v[3] + (v[4] if len(v) > 4 else 0)
        total = sum(v[:8]) if len(v) >= 8 else sum(v)   # guest time is counted in user
        steal = v[7] if len(v) > 7 else 0
        return total - idle, total, steal
    except (OSError, ValueError, IndexError):
        return None
