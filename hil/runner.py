"""The HIL job behind ``nnctl hil``: emulator process + real drivers + the executive.

1. validate everything (bad input: ConfigError before anything is started);
2. start the emulator: a child process (``python -m hil.emulator``, own process group, stdin
   pipe it watches, PR_SET_PDEATHSIG) for socketcand / slcan, or a thread on python-can's
   ``virtual`` bus; read its endpoints from the one JSON line it prints;
3. open the python-can bus and :class:`drivers.can_drives.CanDriveSet` (and the serial F/T
   sensor with ``ft=True``), ``enable()`` the drives;
4. run :class:`firmware_py.executive.Executive` with a lockstep clock (no waiting: the SYNC
   handshake paces the loop) or a real-time clock (sleep + short spin to each release time);
5. close the drives (disable, NMT stop, bus shutdown): the emulator sees the disconnect, writes
   its statistics and the true joint states and exits; it is waited for with a timeout, then
   SIGTERM / SIGKILL to its process group. The same happens after Ctrl-C, SIGTERM, an error
   on our side, or at interpreter exit (atexit), and a crash of the emulator aborts the run.

The result is the ``nnctl simulate`` JSON (:func:`hil.simulation.tracking_result`, scored on
the measured joint states the controller saw) plus ``cycles_true`` (the same metrics on the
emulator's true states: encoder zero offsets show up here), ``loop`` and ``bus`` statistics.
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

from drivers.base import Hardware
from drivers.can_drives import CanDriveSet, DriveCalibration, DriveError
from firmware_py.errors import ConfigError
from firmware_py.executive import Clock, Executive, Recorder
from hil.simulation import RunSetup, tracking_result

HIL_TRANSPORTS = ("socketcand", "slcan", "virtual")
HIL_CLOCKS = ("lockstep", "realtime")
CAN_LOG_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc")


class HilError(RuntimeError):
    """The HIL run could not complete (emulator crashed, stopped answering, ...)."""


class OffsetAmplifier:
    """An amplifier whose measured offset (N m, calibration file) is subtracted from every
    command before it goes to the drives; everything else is the wrapped driver's."""

    def __init__(self, amp, offset):
        self._amp = amp
        self._offset = np.array(offset, float)
        self._buf = np.zeros(3)

    def write(self, tau) -> None:
        np.subtract(tau, self._offset, out=self._buf)
        self._amp.write(self._buf)

    def __getattr__(self, name):
        return getattr(self._amp, name)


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
            sync_offset: float = 0.0) -> dict:
    """Run one scheme on one trajectory against the emulator; the JSON-ready result.

    ``model``: what the model-based controllers know (:class:`hil.simulation.RunSetup`; None:
    the nominal model), e.g. ``CalibrationFile.robot_params()``.

    ``channel`` attaches to a bus that is already there instead of starting the emulator: the
    SLCAN adapter's tty, or ``HOST:PORT`` of a socketcand server (``nnctl emulate``, or the
    robot); ``ft_port`` likewise for the F/T sensor. Without the emulator's report the result
    lacks ``cycles_true`` and the drive-side counters (bus load: None).

    ``faults``: a :class:`hil.faults.Scenario` to inject (emulator side and controller side;
    the result gets ``fault_run``), ``safety``: the executive's SafetyConfig,
    ``telemetry_path``: write the executive's telemetry there (CSV / MCAP).

    ``rt_priority`` (default: 20 with the real-time clock, 0 in lockstep): SCHED_FIFO priority
    of this process (for the loop) and of the emulator; refused permission falls back to normal
    scheduling, and the result says which was in effect. ``busy_poll``: master and emulator
    poll without sleeping (only sensible on otherwise idle CPUs).
    """
    T = check_options(transport=transport, clock=clock, rate=rate, can_log=can_log, cycles=cycles)
    if imperfections not in ("default", "none"):
        raise ConfigError("imperfections", imperfections, "default or none")
    from hil.can_timing import check_bitrate

    check_bitrate(bitrate)
    try:
        # ``setup``: a prepared run (e.g. hil.force_hil.ForceSetup: force scenario, own scoring)
        setup = setup or RunSetup(controller, trajectory, gains=gains, cycles=cycles, T=T,
                                  options=options, model=model)
    except ConfigError as exc:
        if exc.field == "T":
            raise ConfigError("rate", rate, f"a rate whose period divides the trajectory cycle "
                              f"({exc.allowed})") from None
        raise
    table = setup.table
    n_steps = setup.n_steps
    attach = channel is not None
    if attach and transport == "virtual":
        raise ConfigError("channel", channel, "only with --transport socketcand or slcan")
    if attach and transport == "socketcand":
        host, _, port = str(channel).rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError("channel", channel, "HOST:PORT of a socketcand server, e.g. 127.0.0.1:29536")
    if attach and transport == "slcan" and not os.path.exists(channel):
        raise ConfigError("channel", channel, "an existing tty of the SLCAN adapter")
    if ft_port is not None and not os.path.exists(ft_port):
        raise ConfigError("ft-port", ft_port, "an existing tty of the F/T sensor")
    from drivers import ft_protocol as ftp
    from drivers.can_protocol import check_node_id

    if ft_baud not in ftp.BAUD_RATES:
        raise ConfigError("ft-baud", ft_baud, "one of " + ", ".join(map(str, ftp.BAUD_RATES)))
    ft_rate = min(1000, ftp.max_rate_hz(ft_baud))
    node_ids = tuple(node_ids)
    if len(node_ids) != 3 or len(set(node_ids)) != 3:
        raise ConfigError("node-ids", ",".join(map(str, node_ids)), "three different node ids")
    for n in node_ids:
        check_node_id(n)
    ft = bool(ft or ft_port is not None or ft_baud != 921_600)
    if rt_priority is None:
        rt_priority = 20 if clock == "realtime" else 0
    if isinstance(rt_priority, bool) or not isinstance(rt_priority, int) or not 0 <= rt_priority <= 99:
        raise ConfigError("rt-priority", rt_priority, "an integer 0..99 (0: normal scheduling)")
    if read_timeout is None:
        read_timeout = 0.5 if clock == "lockstep" else 0.8 * T
    loop_clock = HilLockstepClock(T, n_steps + 2) if clock == "lockstep" else \
        RealtimeClock(T, n_steps + 2, spin_s=spin_s)

    tmpdir = tempfile.mkdtemp(prefix="nnctl-hil-")
    report_path = os.path.join(tmpdir, "report.json")
    truth_path = os.path.join(tmpdir, "truth.npz")
    proc = thread = logger = ds = sensor = ft_serial = proc_info = sched_before = None
    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    in_main = _is_main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, on_term)
    result: dict = {}
    emu_report: dict = {}
    truth = None
    try:
        # -- emulator ------------------------------------------------------------------------
        if attach:
            endpoints = {"ft": ft_port} if ft_port else {}
            if transport == "socketcand":
                host, _, port = channel.rpartition(":")
                endpoints["socketcand"] = {"host": host, "port": int(port), "channel": "can0"}
            else:
                endpoints["slcan"] = channel
        elif transport == "virtual":
            from hil.emulator import EmulatorThread, make_emulator

            emu, ft_dev = make_emulator(clock=clock, period=T, q0=table.q[0], qd0=table.qd[0],
                                        seed=seed, imperfections=imperfections, bitrate=bitrate,
                                        uncertainty=uncertainty, ft=ft, truth_capacity=n_steps + 64)
            if faults is not None:
                from hil.faults import attach_emulator_faults

                attach_emulator_faults(emu, ft_dev, faults.to_json())
            channel = f"nnctl-hil-{os.getpid()}-{id(emu)}"
            thread = EmulatorThread(emu, channel, ft=ft_dev).start()
            endpoints = {"virtual": channel, **({"ft": ft_dev.path} if ft_dev else {})}
        else:
            argv = ["--transport", transport, "--port", "0", "--clock", clock, "--period", repr(T),
                    "--q0", ",".join(repr(float(v)) for v in getattr(setup, "q0", table.q[0])),
                    "--qd0", ",".join(repr(float(v)) for v in getattr(setup, "qd0", table.qd[0])),
                    "--seed", str(seed), "--imperfections", imperfections,
                    "--bitrate", str(bitrate), "--report", report_path, "--truth", truth_path,
                    "--truth-capacity", str(n_steps + 64),
                    "--exit-on-disconnect", "--exit-on-stdin-eof"]
            argv += [] if ft else ["--no-ft"]
            argv += ["--rt-priority", str(rt_priority)] + (["--busy-poll"] if busy_poll else [])
            if not uncertainty:
                argv.append("--no-uncertainty")
            if faults is not None:
                argv += ["--faults-json", faults.to_json()]
            argv += list(getattr(setup, "emulator_argv", list)())   # e.g. a contact environment
            proc = EmulatorProcess(argv)
            endpoints = proc.info["endpoints"]
            proc_info = proc.info
        # -- drivers ---------------------------------------------------------------------------
        listeners = []
        if can_log is not None:
            import can

            logger = can.Logger(can_log)
            listeners.append(logger)
        common = dict(calibration=calibration, read_timeout=read_timeout, time_fn=loop_clock.now,
                      listeners=listeners, enable_timeout=5.0, probe_timeout=0.2,
                      busy_wait=busy_poll, node_ids=node_ids)
        if transport == "virtual":
            ds = CanDriveSet(interface="virtual", channel=endpoints["virtual"], **common)
        elif transport == "socketcand":
            sc = endpoints["socketcand"]
            ds = CanDriveSet(interface="socketcand", channel=sc["channel"],
                             bus_kwargs={"host": sc["host"], "port": sc["port"]}, **common)
        else:
            ds = CanDriveSet(interface="slcan", channel=endpoints["slcan"], bitrate=bitrate, **common)
        if ft:
            from drivers.serial_ft import SerialForceSensor

            if "ft" not in endpoints:
                raise ConfigError("ft-port", None, "the F/T sensor's tty (--ft-port) when attaching")
            # lockstep: the sensor sends one frame per SYNC, over a pty that may deliver it after
            # the TPDOs: wait for it (bounded). Real time: it free-runs, never wait.
            sensor = SerialForceSensor(endpoints["ft"], baud=ft_baud, rate_hz=ft_rate,
                                       read_timeout=0.2 if clock == "lockstep" else 0.0)
            sensor.tare(50)
            ft_serial = sensor
            if hasattr(setup, "wrap_force_sensor"):     # e.g. sensor frame -> base frame, k_e
                sensor = setup.wrap_force_sensor(sensor, ds)
        hw = Hardware(ds, ds if torque_offset is None else OffsetAmplifier(ds, torque_offset),
                      sensor)
        rec = Recorder(n_steps + 1)
        master_faults = tel = None
        if faults is not None:
            from hil.faults import MasterFaults

            def _kill_emulator():
                if proc is not None:
                    proc.kill()
                elif thread is not None:
                    thread.stop_event.set()

            master_faults = MasterFaults(ds, faults.faults, period=T,
                                         controller=setup.controller, kill=_kill_emulator)
            # no filtering here: the safety layer detects every fault from the data itself
            hw = Hardware(master_faults, hw.amplifier, sensor)
        if sync_offset:     # measurement predicted to the actuation instant (docs/schemes.md)
            from firmware_py.controllers.sync_offset import SyncOffsetEncoder

            hw.encoder = SyncOffsetEncoder(hw.encoder, sync_offset, T)
        if telemetry_path is not None:
            from firmware_py.telemetry import Telemetry, sinks_for

            tel = Telemetry.for_controller(setup.controller, capacity=1 << 16)
            tel.sinks = sinks_for(telemetry_path, tel.columns)
        from firmware_py.safety import SafetyConfig, with_drive_limits

        # the clamp is before the codec: never above the drives' max torque / codec range
        safety = with_drive_limits(safety if safety is not None else SafetyConfig(), ds)
        ex = Executive(setup.controller, hw, table, loop_clock, rec, safety=safety, telemetry=tel)
        if master_faults is not None:
            master_faults.ex = ex
        ex.warmup()      # every kernel now, before enable(): the drives time out without set-points
        import gc

        gc.collect()
        gc.freeze()           # the loop's collections then only scan what it allocates itself
        sched_before = _get_sched()
        sched = _set_sched(rt_priority)
        competitors = _rt_competitors(rt_priority) if rt_priority else []
        cpu0 = _cpu_times()
        if ft_serial is not None and clock == "lockstep":
            # each cycle reads the F/T frame sampled at the SYNC of its encoder data
            drive_stats = ds.stats
            ft_serial.follow_sync(lambda: drive_stats.syncs)
        ds.enable()               # from here on the arm moves (real time): start the loop at once
        stats0 = ds.stats.as_dict()
        health = {"stale": 0, "consecutive": 0}
        max_consecutive = 4 if clock == "lockstep" else max(20, int(0.25 / T))

        def lost(msg):      # fault runs: a safe stop with its reason code, not an exception
            if faults is None:
                raise HilError(msg)
            from firmware_py.safety import Reason

            ex.fault_stop(Reason.EMULATOR_LOST, msg)

        def hook():
            st = ds.stats.stale_reads
            if st != health["stale"]:
                health["stale"] = st
                health["consecutive"] += 1
                if thread is not None and thread.error is not None:
                    return lost(f"emulator thread failed: {thread.error!r}")
                if proc is not None and not proc.alive():
                    return lost(f"emulator exited with code {proc.proc.returncode} during the "
                                f"run{proc._tail()}")
                # while the executive waits to re-arm it bounds the wait itself
                if (health["consecutive"] >= max_consecutive or ds.last_bus_error) and \
                        not getattr(ex, "recovering", False):
                    if proc is not None:
                        try:
                            code = proc.proc.wait(timeout=1.0)
                        except subprocess.TimeoutExpired:
                            code = None
                        if code is not None:
                            return lost(f"emulator exited with code {code} during the "
                                        f"run{proc._tail()}")
                    if health["consecutive"] >= max_consecutive:
                        return lost(f"drives stopped answering: {health['consecutive']} cycles "
                                    f"without TPDOs" + (f" (bus error: {ds.last_bus_error})"
                                                        if ds.last_bus_error else ""))
            else:
                health["consecutive"] = 0
            if ds.fault is not None and getattr(ex, "drive_monitor", None) is None:
                raise StopRun(ds.fault)     # (the executive's DriveMonitor stops it itself)

        loop_clock.hook = hook
        stopped = None
        t_wall = time.perf_counter()
        loop_clock.begin()
        try:
            ex.run(n_steps)
            stopped = ex.stopped_reason
        except StopRun as exc:
            stopped = f"DRIVE_FAULT: {exc}"
            ds.brake()
        except HilError as exc:
            if faults is None:
                raise
            stopped = f"EMULATOR_LOST: {exc}"
            try:
                ds.brake()
            except Exception:  # noqa: BLE001 - the bus is gone
                pass
        finally:
            gc.unfreeze()
            _restore_sched(sched_before)
            sched_before = None
        wall = time.perf_counter() - t_wall
        fault_run = None
        if faults is not None:
            from hil.faults import KINDS, try_rearm

            rearmed, waited = (None, 0)
            # the runner re-arms only where the executive did not try itself (resume off): an
            # executive that tried and gave up has not recovered, whatever the drives do later
            if stopped is not None and not stopped.startswith("EMULATOR_LOST") and \
                    not getattr(ex, "recoveries", None) and \
                    all(KINDS[f.kind].rearm for f in faults.faults):
                rearmed, waited = try_rearm(ds)
            if tel is not None and tel.writer is not None:
                tel.stop_writer()
            recs = [dict(r) for r in getattr(ex, "recoveries", [])]
            if recs and rearmed is None:      # re-armed and resumed by the executive
                rearmed = all(r["recovered"] for r in recs)
            fault_run = {"master_injected": list(master_faults.injected),
                         "recoveries": recs,
                         "rearmed": rearmed, "rearm_cycles": waited,
                         "cycles_run": int(ex.cycles), "k_end": int(ex.k),
                         "t": rec.t[:rec.n].copy(), "q": rec.q[:rec.n].copy(),
                         "q_d": rec.q_d[:rec.n].copy()}
            if tel is not None:
                fault_run["telemetry"] = {"pushed": int(tel.pushed), "dropped": int(tel.dropped),
                                          "path": telemetry_path}
        cpu1 = _cpu_times()
        steal = None
        if cpu0 and cpu1 and cpu1[1] > cpu0[1]:
            steal = 100.0 * (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1])
        if stopped is None and not (fault_run is not None and proc is not None
                                    and not proc.alive()):
            # the state after the last cycle closes the last cycle's sum (as in simulate)
            from firmware_py.controllers import Measurement

            m = Measurement()
            ds.read(m.q, m.qd)
            rec.push(n_steps * T, m, setup.final_reference(), np.zeros(3))
        run_stats = ds.stats.as_dict()
        drive_info = ds.describe()
        ft_stats = sensor.stats() if sensor is not None else None
        ds.close()
        ds = None
        # -- emulator report ----------------------------------------------------------------
        if thread is not None:
            thread.stop()
            emu_report = thread.emu.stats()
            if thread.emu.faults is not None:
                emu_report["fault_injection"] = thread.emu.faults.report()
            truth = thread.emu.truth()
            thread = None
        elif proc is not None:
            code = proc.stop(timeout=5.0)
            if os.path.exists(report_path):
                with open(report_path) as f:
                    emu_report = json.load(f)
            if os.path.exists(truth_path):
                with np.load(truth_path) as z:
                    truth = {k: z[k] for k in z.files}
            emu_report["exit_code"] = code
            proc.close()
            proc = None
        # -- result ---------------------------------------------------------------------------
        extra = None
        if truth is not None and truth["q"].shape[0] >= rec.n:
            extra = [truth["q"][:rec.n], truth["qd"][:rec.n]]
        dense, dense_extra, filled = densify(rec, table, n_steps, T, extra) if stopped is None \
            else (rec, extra, 0)
        if hasattr(setup, "score"):          # a prepared setup scores itself (force scenarios)
            result = setup.score(dense, truth=truth, emu_report=emu_report,
                                 stopped_reason=stopped, uncertainty=uncertainty)
        else:
            result = tracking_result(setup, dense, uncertainty=uncertainty, stopped_reason=stopped)
        if dense_extra is not None and dense.n > table.n and not hasattr(setup, "score"):
            true = tracking_result(setup, dense, uncertainty=uncertainty, q=dense_extra[0],
                                   qd=dense_extra[1])
            result["cycles_true"] = true["cycles"]
        d = {k: run_stats[k] - stats0[k] for k in stats0 if isinstance(stats0[k], int)}
        bus_emu = emu_report.get("bus", {})
        dropped = sum(t.get("frames_dropped", 0) for t in emu_report.get("transports", {}).values())
        frames_lost = d["tpdo_missing"] + int(emu_report.get("rpdo_lost", 0)) + dropped
        n_cycles = int(getattr(ex, "cycles", rec.n))
        loop = loop_clock.summary()
        ex_missed = getattr(ex, "missed", None)
        overruns = int(getattr(ex, "_overruns", loop["overruns"])) if ex_missed is not None \
            else loop["overruns"]
        skipped = int(ex_missed) if ex_missed is not None else loop["overruns"]
        missed = skipped + d["stale_reads"]
        from firmware_py.safety import limits_report

        result["peak_torque"] = ex.safety.peak_torque()
        result["limits"] = limits_report(ex.safety.config)
        result["hil"] = {"transport": transport, "clock": clock, "rate_hz": rate,
                         "bitrate": bitrate, "seed": seed, "imperfections": imperfections,
                         "sync_offset_s": float(sync_offset),
                         "endpoints": endpoints, "wall_s": wall, "sched": sched,
                         "emulator_sched": (proc_info or {}).get("sched", sched),
                         "load_average": _loadavg(), "cpu_steal_pct": steal,
                         "rt_competitors": competitors,
                         "cycles_run": n_cycles}
        result["loop"] = {"missed": int(missed), "miss_rate": missed / max(1, n_cycles + skipped),
                          "overruns": overruns, "cycles_skipped": skipped,
                          "samples_filled": filled, "stale_reads": d["stale_reads"],
                          "latency_us": loop["latency_us"], "wake_us": loop["wake_us"],
                          "read_us_max": run_stats["read_us_max"]}
        summary = getattr(ex, "summary", None)
        if summary is not None:        # the executive's own report (phases, safety), if it has one
            try:
                exs = summary()
                json.dumps(exs, allow_nan=False)
                result["loop"]["executive"] = exs
            except (TypeError, ValueError):
                pass
        result["bus"] = {"load_pct": bus_emu.get("load_pct"), "frames_lost": int(frames_lost),
                         "tpdo_missing": d["tpdo_missing"], "tpdo_late": d["tpdo_late"],
                         "rpdo_lost": emu_report.get("rpdo_lost"),
                         "rpdo_dup": emu_report.get("rpdo_dup"), "transport_dropped": dropped,
                         "frames_tx": d["frames_tx"], "frames_rx": d["frames_rx"],
                         "bitrate": bitrate, "enforce_timing": bus_emu.get("enforce_timing"),
                         "bits": bus_emu.get("bits_running"),
                         "max_queue_delay_us": bus_emu.get("max_queue_delay_us")}
        result["drives"] = {"faults": drive_info["faults"], "emcy": drive_info["emcy"],
                            "emulator_faults": emu_report.get("faults"),
                            "torque_saturated": emu_report.get("torque_saturated"),
                            "calibration": drive_info["calibration"],
                            "imperfections": emu_report.get("imperfections")}
        if ft_stats is not None:
            result["ft"] = ft_stats
        if fault_run is not None:
            fault_run["emulator"] = (emu_report.get("fault_injection") if "fault_injection" in
                                     emu_report else None)
            result["fault_run"] = fault_run
        return result
    except (DriveError, ConfigError) as exc:
        # a drive that does not answer because the emulator died is the emulator's failure,
        # not a configuration error: say so (exit 1), with the emulator's last output
        if proc is not None and _exited(proc.proc, 0.5):
            raise HilError(f"emulator exited with code {proc.proc.returncode} during start-up "
                           f"({exc}){proc._tail()}") from None
        if isinstance(exc, ConfigError):
            raise
        raise HilError(str(exc)) from None
    finally:
        import gc

        gc.unfreeze()
        if sched_before is not None:
            _restore_sched(sched_before)
        if in_main:
            signal.signal(signal.SIGTERM, old_term)
        if sensor is not None:
            sensor.close()
        if ds is not None:
            ds.close()
        if logger is not None:
            logger.stop()
        if thread is not None:
            thread.stop()
        if proc is not None:
            proc.stop(timeout=2.0)
            proc.close()
        for p in (report_path, truth_path):
            try:
                os.remove(p)
            except OSError:
                pass
        try:
            os.rmdir(tmpdir)
        except OSError:
            pass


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


def _is_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
