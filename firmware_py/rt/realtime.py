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
import operator
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError
from firmware_py.rt.clock import Clock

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
        saved = get_scheduler()
        ok, detail = set_fifo(prio)
        if ok:
            self._undo.append(lambda: restore_scheduler(saved))
        self._result("sched_fifo", prio, ok,
                     "SCHED_FIFO" if ok else f"{detail} (needs root, CAP_SYS_NICE or an rtprio limit)")

    def _apply_affinity(self, cpus):
        try:
            old = set_affinity(cpus)
        except (OSError, ValueError, AttributeError) as e:
            self._result("cpu_affinity", list(cpus), False, str(getattr(e, "strerror", e) or e))
            return
        self._undo.append(lambda: set_affinity(old))
        self._result("cpu_affinity", list(cpus), True, f"was {sorted(old)}")

    def _apply_mlock(self):
        ok, detail, undo = lock_memory()
        if ok:
            self._undo.append(undo)
        self._result("mlockall", "MCL_CURRENT|MCL_FUTURE", ok, detail)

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


# -- the one place that sets scheduling, affinity and memory locking ------------------------------
def get_scheduler():
    """(policy, priority) of the calling thread, or None where the OS does not say."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        return None


def set_fifo(priority: int) -> tuple:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread: (applied, detail)."""
    if not hasattr(os, "sched_setscheduler"):
        return False, "os.sched_setscheduler unavailable"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(99, int(priority))))
        return True, f"SCHED_FIFO {int(priority)}"
    except OSError as e:
        return False, str(e.strerror or e)


def restore_scheduler(saved) -> None:
    """Back to a policy saved by :func:`get_scheduler` (None: nothing to do)."""
    if saved is None:
        return
    try:
        os.sched_setscheduler(0, saved[0], os.sched_param(saved[1]))
    except (OSError, AttributeError):
        pass


def fifo_or_other(priority: int) -> str:
    """SCHED_FIFO at ``priority`` if allowed (0: leave SCHED_OTHER); what is in effect, as the
    HIL and emulator reports print it."""
    if priority == 0:
        return "SCHED_OTHER"
    ok, detail = set_fifo(priority)
    return detail if ok else f"SCHED_OTHER (SCHED_FIFO refused: {detail})"


def demote_current_thread() -> None:
    """Put the calling thread back to SCHED_OTHER (threads inherit the creator's policy)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def set_helper_priority(priority: int | None) -> bool:
    """A helper thread (telemetry writer, watchdog) of a real-time loop: SCHED_FIFO at
    ``priority``, else SCHED_OTHER. Why not SCHED_OTHER always: the helper takes the GIL in
    short bursts, and if other processes' threads preempt it while it holds the GIL, the loop
    (which needs the GIL on every wake-up) waits for a whole time slice - a priority inversion
    through the GIL. At SCHED_FIFO 1 it is never preempted by ordinary load and drops the GIL
    within one switch interval. Returns True if the real-time policy was applied."""
    if priority is None:
        demote_current_thread()
        return False
    ok, _ = set_fifo(priority)
    if not ok:
        demote_current_thread()
    return ok


def set_affinity(cpus):
    """Pin the calling thread to ``cpus``; returns the previous set (raises OSError/ValueError)."""
    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    return old


def lock_memory() -> tuple:
    """mlockall(MCL_CURRENT | MCL_FUTURE): (applied, detail, undo)."""
    try:
        libc = _libc()
        r = libc.mlockall(MCL_CURRENT | MCL_FUTURE)
        err = ctypes.get_errno()
    except (OSError, AttributeError) as e:
        return False, str(e), None
    if r != 0:
        return False, f"{os.strerror(err)} (needs CAP_IPC_LOCK or a memlock limit)", None
    return True, "", lambda: libc.munlockall()


# -- the wall clock --------------------------------------------------------------------------------
def percentiles_us(a: np.ndarray) -> dict:
    """n, mean, p50, p90, p99, p99.9, max of seconds ``a``, in us."""
    if a.size == 0:
        return {"n": 0}
    us = a * 1e6
    return {"n": int(a.size), "mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
            "p90": float(np.percentile(us, 90)), "p99": float(np.percentile(us, 99)),
            "p999": float(np.percentile(us, 99.9)), "max": float(us.max())}


class LoopStats:
    """Per-cycle loop statistics a clock keeps for the first ``capacity`` cycles: ``resp``
    (release -> end of the cycle's work, i.e. the call of ``sleep_until``), ``wake`` (scheduled
    release -> actual wake-up), ``overruns`` (``sleep_until`` called with its time already
    past), and ``hook`` (called once per cycle before sleeping, e.g. a health check).
    Allocation-free per cycle: the slot indices are a preallocated list's iterator."""

    def __init__(self, capacity: int = 0):
        capacity = max(0, int(capacity))
        self.resp = np.zeros(capacity)
        self.wake = np.zeros(capacity)
        self._cap = capacity
        self._slots = list(range(capacity))
        self._resp_it = iter(self._slots)
        self._wake_it = iter(self._slots)
        self._over = 0.0
        self.hook = None

    @property
    def n(self) -> int:
        """Response times recorded."""
        return self._cap - operator.length_hint(self._resp_it)

    @property
    def nw(self) -> int:
        """Wake-ups recorded."""
        return self._cap - operator.length_hint(self._wake_it)

    @property
    def overruns(self) -> int:
        return int(self._over)

    def summary(self) -> dict:
        return {"overruns": self.overruns, "latency_us": percentiles_us(self.resp[:self.n]),
                "wake_us": percentiles_us(self.wake[:self.nw])}


class RealtimeClock(Clock, LoopStats):
    """Wall-clock pacing for HIL and the robot (see the module docstring).

    ``pacing``: "sleep" or "spin"; ``spin``: seconds before each deadline at which sleeping
    stops and busy-waiting up to the deadline starts (pacing "spin" only). ``stats``: cycles of
    loop statistics to keep (:class:`LoopStats`; 0: none, and no per-cycle bookkeeping);
    ``hook``: called once per cycle after the work, before the sleep.
    """

    PACINGS = ("sleep", "spin")

    def __init__(self, pacing: str = "sleep", spin: float = 100e-6, *, stats: int = 0,
                 hook=None):
        if pacing not in self.PACINGS:
            raise ConfigError("pacing", pacing, "one of " + ", ".join(self.PACINGS))
        if not (math.isfinite(spin) and 0 <= spin < 0.1):
            raise ConfigError("spin", spin, "a number of seconds in [0, 0.1)")
        LoopStats.__init__(self, stats)
        self.hook = hook
        self.pacing = pacing
        self.spin = float(spin) if pacing == "spin" else 0.0
        self._spins = pacing == "spin"
        self._track = self._cap > 0
        self._release = None
        self.now = time.perf_counter        # bound once: no per-call attribute lookups

    def now(self) -> float:  # replaced per instance in __init__ (kept for the ABC)
        return time.perf_counter()

    def begin(self) -> None:
        """Mark the first release (the response time of cycle 0 counts from here)."""
        self._release = time.perf_counter()

    def sleep_until(self, t: float) -> None:
        now = time.perf_counter
        if self._track or self.hook is not None:
            if self._tracked_wait(t):
                return
        else:
            dt = t - now() - self.spin
            if dt > 0.0:
                time.sleep(dt)
        if self._spins:
            while now() < t:
                pass
        if self._track:
            i = next(self._wake_it, -1)
            if i >= 0:
                self.wake[i] = now() - t

    def _tracked_wait(self, t) -> bool:
        """Record the response time, run the hook, sleep; True on an overrun (t already past:
        no sleep, the next response time counts from now)."""
        now = time.perf_counter()
        if self._track and self._release is not None:
            i = next(self._resp_it, -1)
            if i >= 0:
                self.resp[i] = now - self._release
        self._release = t
        if self.hook is not None:
            self.hook()
            now = time.perf_counter()
        if now > t:
            self._over += 1.0
            self._release = now
            return True
        dt = t - now - self.spin
        if dt > 0.0:
            time.sleep(dt)
        return False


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
