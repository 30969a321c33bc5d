"""The HIL job behind ``nnctl hil``: :func:`run_hil` and the emulator process it starts.

:func:`run_hil` turns its settings into a deployment config (:func:`hil_config`: ``--config``
with the flags laid over it) and hands it to :func:`hil.harness.run`, which starts the emulator,
points the config's bus at it, builds the system with the same builder as ``nnctl run``
(firmware_py.system.builder), runs it and scores it against the emulator's truth. Also here:
:class:`EmulatorProcess` (``python -m hil.emulator`` in its own process group, watching its
stdin, PR_SET_PDEATHSIG; stopped with a timeout, then SIGTERM / SIGKILL, also after Ctrl-C,
SIGTERM, an error on our side or at interpreter exit), the HIL clocks (lockstep: the SYNC
handshake paces the loop; real time: sleep + a short spin to each release) and :func:`densify`.

The result is the ``nnctl simulate`` JSON (:func:`firmware_py.system.setup.tracking_result`,
scored on the measured joint states the controller saw) plus ``cycles_true`` (the same metrics
on the emulator's true states: encoder zero offsets show up here), ``loop`` and ``bus``.
"""
from __future__ import annotations

import atexit
import json
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from drivers.can_drives import DriveCalibration
from firmware_py.errors import ConfigError
from firmware_py.executive import Clock, Recorder

HIL_TRANSPORTS = ("socketcand", "slcan", "virtual")
HIL_CLOCKS = ("lockstep", "realtime")
CAN_LOG_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc")


class HilError(RuntimeError):
    """The HIL run could not complete (emulator crashed, stopped answering, ...)."""


class StopRun(Exception):
    """Raised inside the loop to end it early with a reason (drive fault)."""


# ====================================================================================== clocks
def _percentiles(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0}
    us = a * 1e6
    return {"n": int(a.size), "mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
            "p90": float(np.percentile(us, 90)), "p99": float(np.percentile(us, 99)),
            "p999": float(np.percentile(us, 99.9)), "max": float(us.max())}


class _LoopStats:
    def __init__(self, capacity: int):
        self.resp = np.zeros(capacity)   # release -> end of the cycle's work (write done)
        self.wake = np.zeros(capacity)   # scheduled release -> actual wake-up
        self.n = 0
        self.nw = 0
        self.overruns = 0
        self.hook = None

    def summary(self) -> dict:
        return {"overruns": self.overruns, "latency_us": _percentiles(self.resp[:self.n]),
                "wake_us": _percentiles(self.wake[:self.nw])}


class HilLockstepClock(Clock, _LoopStats):
    """Simulated time for the executive: never waits (the emulator advances per SYNC)."""

    def __init__(self, period: float, capacity: int):
        _LoopStats.__init__(self, capacity)
        self.period = period
        self.t = 0.0
        self._cycle_start = None

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        w = time.perf_counter()
        if self._cycle_start is not None and self.n < self.resp.shape[0]:
            self.resp[self.n] = w - self._cycle_start
            self.n += 1
        self.t = t
        if self.hook is not None:
            self.hook()
        self._cycle_start = time.perf_counter()

    def begin(self) -> None:
        self._cycle_start = time.perf_counter()


class RealtimeClock(Clock, _LoopStats):
    """Wall-clock pacing: sleep to ``spin_s`` before each release, then spin to it.

    Records per cycle the response time (scheduled release -> the end of the cycle's work, i.e.
    the call of ``sleep_until``) and the wake-up lateness. A call with ``t`` already past is an
    overrun; the executive normally skips ahead to a future deadline itself (and counts it).
    """

    def __init__(self, period: float, capacity: int, spin_s: float = 0.0002):
        _LoopStats.__init__(self, capacity)
        self.period = period
        self.spin_s = spin_s
        self.origin = time.perf_counter()
        self._release = None

    def now(self) -> float:
        return time.perf_counter() - self.origin

    def begin(self) -> None:
        self._release = self.now()

    def sleep_until(self, t: float) -> None:
        now = self.now()
        if self._release is not None and self.n < self.resp.shape[0]:
            self.resp[self.n] = now - self._release
            self.n += 1
        self._release = t
        if self.hook is not None:
            self.hook()
            now = self.now()
        if now > t:
            self.overruns += 1
            self._release = now
            return
        left = t - now - self.spin_s
        if left > 0:
            time.sleep(left)
        while self.now() < t:
            pass
        if self.nw < self.wake.shape[0]:
            self.wake[self.nw] = self.now() - t
            self.nw += 1


def densify(rec: Recorder, table, n_steps: int, T: float, extra=None):
    """A contiguous log k = 0..n_steps from one with skipped cycles (overrun skip-ahead).

    A skipped sample keeps the last measurement (what the controller held) and takes the
    reference of its own index. ``extra``: arrays (q, qd) parallel to the log, densified the
    same way. Returns (dense recorder, [dense extras], number of samples filled in).
    """
    n = rec.n
    idx = np.rint(rec.t[:n] / T).astype(np.int64)
    if n == n_steps + 1 and np.array_equal(idx, np.arange(n)):
        return rec, extra, 0
    out = Recorder(n_steps + 1)
    m = n_steps + 1
    src = np.full(m, -1, np.int64)
    ok = (idx >= 0) & (idx < m)
    src[idx[ok]] = np.nonzero(ok)[0]
    last = 0
    for k in range(m):
        if src[k] < 0:
            src[k] = last
        else:
            last = src[k]
    filled = int(m - ok.sum())
    ii = np.arange(m) % table.n
    out.t[:] = np.arange(m) * T
    out.q[:] = rec.q[src]
    out.qd[:] = rec.qd[src]
    out.tau[:] = rec.tau[src]
    out.q_d[:], out.qd_d[:], out.qdd_d[:] = table.q[ii], table.qd[ii], table.qdd[ii]
    out.n = m
    dense_extra = None
    if extra is not None:
        dense_extra = [a[np.minimum(src, a.shape[0] - 1)] for a in extra]
    return out, dense_extra, filled


# ================================================================================ processes
_LIVE: set = set()


def _kill_all_at_exit():
    for p in list(_LIVE):
        p.kill()


atexit.register(_kill_all_at_exit)


class EmulatorProcess:
    """``python -m hil.emulator`` as a child in its own process group, never left behind."""

    def __init__(self, argv: list[str], ready_timeout: float = 60.0):
        self.stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.emulator", *argv],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.stderr, start_new_session=True, env=env,
                                     close_fds=True)
        _LIVE.add(self)
        self.info = None
        try:
            self.info = self._ready(ready_timeout)
        except BaseException:
            self.kill()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _ready(self, timeout: float) -> dict:
        t_end = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        buf = b""
        while b"\n" not in buf:
            left = t_end - time.monotonic()
            if left <= 0:
                raise HilError(f"emulator not ready after {timeout:g} s{self._tail()}")
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 4096)
                if not chunk:
                    code = self.proc.wait(timeout=5)
                    err = self._tail()
                    if code == 2:
                        raise ConfigError("emulator", " ".join(self.proc.args[3:]), err.strip() or
                                          "valid emulator options")
                    raise HilError(f"emulator exited with code {code} before it was ready{err}")
                buf += chunk
        return json.loads(buf.split(b"\n", 1)[0])

    def _tail(self, n: int = 2000) -> str:
        try:
            self.stderr.seek(0)
            text = self.stderr.read().decode("utf-8", "replace")[-n:]
        except (OSError, ValueError):
            return ""
        return (": " + text.strip()) if text.strip() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        """Ask it to exit (stdin EOF), wait, then SIGTERM and SIGKILL its group. Returns its code."""
        p = self.proc
        try:
            if p.stdin and not p.stdin.closed:
                p.stdin.close()
        except OSError:
            pass
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        for sig, wait in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(p.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                return p.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        return p.wait()

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self.close()

    def close(self) -> None:
        _LIVE.discard(self)
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                if f:
                    f.close()
            except OSError:
                pass
        try:
            self.stderr.close()
        except OSError:
            pass


# ================================================================================ the job
def check_options(*, transport: str, clock: str, rate: float, can_log: str | None,
                  cycles: int) -> float:
    """Validate the HIL-specific options; returns the period T."""
    if transport not in HIL_TRANSPORTS:
        raise ConfigError("transport", transport, "one of " + ", ".join(HIL_TRANSPORTS))
    if clock not in HIL_CLOCKS:
        raise ConfigError("clock", clock, "one of " + ", ".join(HIL_CLOCKS))
    if not isinstance(rate, (int, float)) or not math.isfinite(rate) or not 1 <= rate <= 10_000:
        raise ConfigError("rate", rate, "a control rate in 1..10000 Hz")
    if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 1:
        raise ConfigError("cycles", cycles, "an integer >= 1")
    if can_log is not None:
        suffix = os.path.splitext(can_log)[1].lower()
        if suffix not in CAN_LOG_SUFFIXES:
            raise ConfigError("can-log", can_log, "a file name ending in " + ", ".join(CAN_LOG_SUFFIXES))
        d = os.path.dirname(os.path.abspath(can_log))
        if not os.path.isdir(d):
            raise ConfigError("can-log", can_log, "a file in an existing directory")
    return 1.0 / rate


def hil_config(controller: str, trajectory: str | None, *, cycles: int = 2, rate: float = 200.0,
               transport: str = "socketcand", bitrate: int = 1_000_000, node_ids=(1, 2, 3),
               ft: bool = False, ft_baud: int = 921_600, telemetry_path: str | None = None,
               uncertainty: bool = True, sync_offset: float = 0.0, base=None):
    """The deployment config of a HIL run: ``base`` (``--config``; None: the defaults of
    firmware_py.config, robot id ``emulator``) with these settings laid over it. The bus
    endpoints are filled in once the emulator runs (:meth:`hil.harness.HilRun.point_bus`)."""
    from drivers import ft_protocol as ftp
    from firmware_py.config import validate

    doc = {"robot": {"uncertainty": bool(uncertainty)},
           "controller": {"name": controller, "cycles": cycles, "rate_hz": rate,
                          "sync_offset": float(sync_offset)},
           "drivers.can": {"interface": transport, "bitrate": bitrate,
                           "node_ids": list(node_ids)},
           "drivers.ft": {"enabled": bool(ft), "baud": ft_baud,
                          "rate_hz": min(1000, ftp.max_rate_hz(ft_baud))}}
    if trajectory is not None:
        doc["controller"]["trajectory"] = trajectory
    if telemetry_path is not None:
        doc["telemetry"] = {"path": telemetry_path}
    if base is None:
        doc["robot"]["id"] = "emulator"
        return validate(doc, "nnctl hil")
    return base.override(doc, source=f"{base.source} (+ nnctl hil flags)")


def run_hil(controller: str, trajectory: str, *, cycles: int = 2, rate: float = 200.0,
            transport: str = "socketcand", clock: str = "lockstep", can_log: str | None = None,
            gains=None, options: dict | None = None, seed: int = 0,
            imperfections: str = "default", uncertainty: bool = True, bitrate: int = 1_000_000,
            ft: bool = False, calibration: DriveCalibration | None = None, torque_offset=None,
            read_timeout: float | None = None, spin_s: float = 0.0002,
            rt_priority: int | None = None, busy_poll: bool = False,
            node_ids=(1, 2, 3), channel: str | None = None, ft_port: str | None = None,
            ft_baud: int = 921_600, faults=None, safety=None,
            telemetry_path: str | None = None, model=None, setup=None,
            sync_offset: float = 0.0, config=None) -> dict:
    """Run one scheme on one trajectory against the emulator; the JSON-ready result.

    The run's deployment config is ``config`` (a DeploymentConfig, e.g. ``--config``; None: the
    defaults) with the keyword settings laid over it (:func:`hil_config`); it goes through the
    same builder as ``nnctl run`` (:mod:`hil.harness`). ``safety`` (default: the config's
    [limits] and [recovery], the watchdog off in lockstep), ``gains``, ``options``, ``model``,
    ``calibration``/``torque_offset`` and a prepared ``setup`` (e.g. a force scenario's) override
    the config's values.

    ``channel`` attaches to a bus that is already there instead of starting the emulator: the
    SLCAN adapter's tty, or ``HOST:PORT`` of a socketcand server (``nnctl emulate``, or the
    robot); ``ft_port`` likewise for the F/T sensor. Without the emulator's report the result
    lacks ``cycles_true`` and the drive-side counters (bus load: None).

    ``faults``: a :class:`hil.faults.Scenario` to inject (emulator side and controller side;
    the result gets ``fault_run``). ``rt_priority`` (default: 20 with the real-time clock, 0 in
    lockstep): SCHED_FIFO priority of this process and of the emulator; refused permission
    falls back to normal scheduling, and the result says which was in effect. ``busy_poll``:
    master and emulator poll without sleeping (only sensible on otherwise idle CPUs).
    """
    from firmware_py.safety import SafetyConfig
    from hil import harness

    check_options(transport=transport, clock=clock, rate=rate, can_log=can_log, cycles=cycles)
    opts = _hil_options(transport=transport, clock=clock, channel=channel, ft_port=ft_port,
                        seed=seed, imperfections=imperfections, can_log=can_log, faults=faults,
                        read_timeout=read_timeout, spin_s=spin_s, rt_priority=rt_priority,
                        busy_poll=busy_poll)
    ft = bool(ft or ft_port is not None or ft_baud != 921_600)
    if setup is not None:
        controller, trajectory = getattr(setup, "controller_name", controller), None
    try:
        cfg = hil_config(controller, trajectory, cycles=cycles, rate=rate, transport=transport,
                         bitrate=bitrate, node_ids=node_ids, ft=ft, ft_baud=ft_baud,
                         telemetry_path=telemetry_path, uncertainty=uncertainty,
                         sync_offset=sync_offset, base=config)
    except ConfigError as exc:      # name the flag, not the config key
        raise ConfigError(_FLAG_OF.get(exc.field, exc.field), exc.value, exc.allowed) from None
    if safety is None:
        # only a --config brings its [limits] for now; without one the HIL keeps the offline
        # defaults (the zero-weight NN start transient of rct1 trips the deployment limits)
        safety = cfg.safety_config() if config is not None else SafetyConfig()
    if clock == "lockstep":         # simulated time: no wall-clock watchdog
        safety = safety.with_(watchdog_timeout=None)
    overrides = {"safety": safety}
    for k, v in (("gains", gains), ("options", options), ("model", model),
                 ("calibration", calibration), ("torque_offset", torque_offset)):
        if v is not None:
            overrides[k] = v
    try:
        return harness.run(cfg, opts, setup=setup, **overrides)
    except ConfigError as exc:
        if exc.field == "T":
            raise ConfigError("rate", rate, f"a rate whose period divides the trajectory cycle "
                              f"({exc.allowed})") from None
        raise


#: config keys -> the nnctl hil flag that sets them (for error messages)
_FLAG_OF = {"drivers.can.node_ids": "node-ids", "drivers.can.bitrate": "bitrate",
            "drivers.can.interface": "transport", "controller.rate_hz": "rate",
            "controller.cycles": "cycles", "controller.name": "controller",
            "controller.trajectory": "trajectory", "drivers.ft.baud": "ft-baud",
            "telemetry.path": "telemetry", "controller.sync_offset": "sync-offset"}


def _hil_options(*, transport, clock, channel, ft_port, seed, imperfections, can_log, faults,
                 read_timeout, spin_s, rt_priority, busy_poll):
    """Validate the HIL-only settings into :class:`hil.harness.HilOptions`."""
    from hil.harness import HilOptions

    if imperfections not in ("default", "none"):
        raise ConfigError("imperfections", imperfections, "default or none")
    attach = channel
    if attach is not None and transport == "virtual":
        raise ConfigError("channel", channel, "only with --transport socketcand or slcan")
    if attach is not None and transport == "socketcand":
        host, _, port = str(channel).rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError("channel", channel, "HOST:PORT of a socketcand server, e.g. 127.0.0.1:29536")
    if attach is not None and transport == "slcan" and not os.path.exists(channel):
        raise ConfigError("channel", channel, "an existing tty of the SLCAN adapter")
    if ft_port is not None and not os.path.exists(ft_port):
        raise ConfigError("ft-port", ft_port, "an existing tty of the F/T sensor")
    if rt_priority is None:
        rt_priority = 20 if clock == "realtime" else 0
    if isinstance(rt_priority, bool) or not isinstance(rt_priority, int) or not 0 <= rt_priority <= 99:
        raise ConfigError("rt-priority", rt_priority, "an integer 0..99 (0: normal scheduling)")
    return HilOptions(clock=clock, transport=transport, attach=attach, ft_port=ft_port,
                      seed=seed, imperfections=imperfections, can_log=can_log, faults=faults,
                      read_timeout=read_timeout, spin_s=spin_s, rt_priority=rt_priority,
                      busy_poll=busy_poll)


def _exited(popen, wait_s: float) -> bool:
    """True if the process has exited (waiting up to ``wait_s`` for a kill to land)."""
    try:
        popen.wait(timeout=wait_s)
        return True
    except subprocess.TimeoutExpired:
        return False


def _get_sched():
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        return None


def _set_sched(priority: int) -> str:
    if priority == 0:
        return "SCHED_OTHER"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (OSError, AttributeError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc})"


def _restore_sched(before) -> None:
    if before is None:
        return
    try:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
    except (OSError, AttributeError):
        pass


def _cpu_times():
    """(steal, total) jiffies from /proc/stat (None where unavailable)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[7] if len(v) > 7 else 0, sum(v[:8])
    except (OSError, ValueError, IndexError):
        return None


def _rt_competitors(own_priority: int) -> list:
    """Other user processes under SCHED_FIFO / SCHED_RR at >= our priority (they preempt us)."""
    out = []
    me = {os.getpid()}
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return out
    for pid in pids:
        if pid in me:
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode("utf-8", "replace").strip()
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        if not cmd or "hil.emulator" in cmd:
            continue                     # kernel threads have no command line
        best = 0
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    rest = f.read().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(rest[38]) in (1, 2):
                best = max(best, int(rest[37]))
        if best >= max(1, own_priority):
            out.append({"pid": pid, "rtprio": best, "cmd": cmd[:120]})
    return out


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None


