"""The HIL harness: the deployed wiring (firmware_py.system.builder) against the emulator.

A HIL run adds exactly three things to what ``nnctl run`` does on the robot:

1. **start the emulator** (:meth:`HilRun.start_emulator`): a child process speaking socketcand
   or SLCAN (``python -m hil.emulator``), or a thread on python-can's ``virtual`` bus; or attach
   to a bus that is already there (``nnctl emulate``, the robot);
2. **point the bus settings at it** (:meth:`HilRun.point_bus`): ``[drivers.can]`` and
   ``[drivers.ft]`` of the deployment config get the emulator's endpoints; then the same
   :func:`firmware_py.system.builder.build` the robot runs builds the system;
3. **score against the emulator's truth** (:meth:`HilRun.score`): the tracking metrics on the
   states the controller measured, and again on the emulator's true joint states, plus loop and
   bus statistics.

Fault injection (``faults``) wraps the encoder driver and installs the emulator-side injector;
a force scenario brings its own prepared setup, force-sensor wrapper and scoring.
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from drivers.can_drives import DriveError
from firmware_py.errors import ConfigError
from firmware_py.executive import Recorder
from hil.clocks import HilLockstepClock, realtime_clock
from hil.emulator_process import HilError, _exited, take_started
from firmware_py.rt.realtime import fifo_or_other, get_scheduler, restore_scheduler
from hil.host import _cpu_times, _loadavg, _rt_competitors


@dataclass
class HilOptions:
    """What only a HIL run has (the rest is the deployment config)."""

    clock: str = "lockstep"          # lockstep (the SYNC handshake paces the loop) or realtime
    transport: str = "socketcand"    # socketcand, slcan or virtual
    attach: str | None = None        # HOST:PORT / tty of a running bus instead of an emulator
    ft_port: str | None = None       # the F/T sensor's tty when attaching
    seed: int = 0
    imperfections: str = "default"
    can_log: str | None = None
    faults: object = None            # hil.faults.Scenario
    read_timeout: float | None = None
    spin_s: float = 0.0002
    rt_priority: int = 0
    busy_poll: bool = False
    progress: object = None          # progress(done, total), from a thread of its own, or None


class StopRun(Exception):
    """Raised inside the loop to end it early with a reason (drive fault)."""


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
    out = Recorder(n_steps + 1, rec.q.shape[1])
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


class HilRun:
    """One HIL run: :meth:`start_emulator`, :meth:`point_bus`, :meth:`build`, :meth:`loop`,
    :meth:`score`, then :meth:`close` (also on every error path)."""

    def __init__(self, cfg, opts: HilOptions, setup=None):
        self.cfg, self.opts, self.setup = cfg, opts, setup
        self.T = 1.0 / cfg.controller.rate_hz
        self.n_steps = setup.n_steps
        self.clock = None
        self._clock_types = (HilLockstepClock, realtime_clock)
        self.tmpdir = tempfile.mkdtemp(prefix="nnctl-hil-")
        self.report_path = os.path.join(self.tmpdir, "report.json")
        self.truth_path = os.path.join(self.tmpdir, "truth.npz")
        self.proc = self.thread = self.logger = self.system = None
        self.sync_at = self.read_timeout_s = None
        self.can_log_status = None
        self.proc_info = None
        self.endpoints: dict = {}
        self.master_faults = None
        self.stopped = None
        self.wall = 0.0
        self.sched = "SCHED_OTHER"
        self.competitors: list = []
        self.steal = None
        self.fault_run = None
        self.emu_report: dict = {}
        self.truth = None

    # -- 1. the emulator -----------------------------------------------------------------------
    def start_emulator(self, q0, qd0, emulator_argv=()):
        """Start the emulator at (q0, qd0) (or take the endpoints of the bus we attach to)."""
        o, cfg = self.opts, self.cfg
        can, ft = cfg.sections["drivers.can"], cfg.sections["drivers.ft"]
        truth_capacity = self.n_steps + 64
        if o.attach is not None:
            self.endpoints = {"ft": o.ft_port} if o.ft_port else {}
            if o.transport == "socketcand":
                host, _, port = o.attach.rpartition(":")
                self.endpoints["socketcand"] = {"host": host, "port": int(port), "channel": "can0"}
            else:
                self.endpoints["slcan"] = o.attach
        elif o.transport == "virtual":
            from hil.emulator import EmulatorThread, make_emulator

            emu, ft_dev = make_emulator(clock=o.clock, period=self.T, q0=q0, qd0=qd0,
                                        seed=o.seed, imperfections=o.imperfections,
                                        bitrate=can.bitrate,
                                        uncertainty=cfg.robot.uncertainty, ft=ft.enabled,
                                        truth_capacity=truth_capacity, **self._arm_kwargs())
            if o.faults is not None:
                from hil.faults import attach_emulator_faults

                attach_emulator_faults(emu, ft_dev, o.faults.to_json())
            channel = f"nnctl-hil-{os.getpid()}-{id(emu)}"
            self.thread = EmulatorThread(emu, channel, ft=ft_dev).start()
            self.endpoints = {"virtual": channel, **({"ft": ft_dev.path} if ft_dev else {})}
        else:
            argv = ["--transport", o.transport, "--port", "0", "--clock", o.clock,
                    "--period", repr(self.T),
                    # "--q0=...": a first value below zero is not an option
                    "--q0=" + ",".join(repr(float(v)) for v in q0),
                    "--qd0=" + ",".join(repr(float(v)) for v in qd0),
                    "--seed", str(o.seed), "--imperfections", o.imperfections,
                    "--bitrate", str(can.bitrate), "--report", self.report_path,
                    "--truth", self.truth_path, "--truth-capacity", str(truth_capacity),
                    "--exit-on-disconnect", "--exit-on-stdin-eof"]
            argv += [] if ft.enabled else ["--no-ft"]
            argv += ["--rt-priority", str(o.rt_priority)] + (["--busy-poll"] if o.busy_poll else [])
            if not cfg.robot.uncertainty:
                argv.append("--no-uncertainty")
            for k, v in self._arm_kwargs().items():      # an n-joint arm: its world and drives
                argv += [f"--{k.replace('_', '-')}",
                         ",".join(map(str, v)) if k == "node_ids" else str(v)]
            if o.faults is not None:
                argv += ["--faults-json", o.faults.to_json()]
            argv += list(emulator_argv)       # e.g. a contact environment
            # started early by run() (its imports and kernels load while we plan), or now
            proc, self.proc = self.proc or take_started(), None
            try:
                proc.send_argv(argv, wait=False)
                load_controller_kernels(self.setup)   # while the emulator gets ready
            except BaseException:
                proc.kill()
                raise
            proc.wait_ready()                 # ready, or killed and raised
            self.proc = proc
            self.endpoints = self.proc.info["endpoints"]
            self.proc_info = self.proc.info

    def _arm_kwargs(self) -> dict:
        """The emulator's arm for an n-joint setup (ArmRunSetup): ``robot`` (a shipped arm: its
        payload and friction, as nnctl simulate --robot) or ``urdf``, and the node ids; {} for
        the 3-link arm (the emulator's default, unchanged)."""
        arm = getattr(self.setup, "arm", None)
        if arm is None:
            return {}
        robot = getattr(self.setup, "robot", None)
        out = {"robot": robot} if robot else {"urdf": self.cfg.robot.urdf}
        ids = tuple(self.cfg.node_ids())
        if ids != tuple(range(1, arm.n + 1)):
            out["node_ids"] = ids
        return out

    # -- 2. the bus settings, then the deployed wiring ------------------------------------------
    def point_bus(self):
        """The deployment config with ``[drivers.can]`` / ``[drivers.ft]`` on the emulator."""
        ep, can = self.endpoints, {}
        if "virtual" in ep:
            can = {"interface": "virtual", "channel": ep["virtual"]}
        elif "socketcand" in ep:
            sc = ep["socketcand"]
            can = {"interface": "socketcand", "channel": sc["channel"], "host": sc["host"],
                   "port": int(sc["port"])}
        else:
            can = {"interface": "slcan", "channel": ep["slcan"]}
        over = {"drivers.can": can}
        if self.cfg.sections["drivers.ft"].enabled:
            if "ft" not in ep:
                raise ConfigError("ft-port", None, "the F/T sensor's tty (--ft-port) when attaching")
            over["drivers.ft"] = {"port": ep["ft"]}
        self.cfg = self.cfg.override(over)
        return self.cfg

    def build(self, **overrides):
        """:func:`firmware_py.system.builder.build` on the emulator's bus, plus the HIL's own
        wrappers: a CAN log, fault injection on the encoder driver."""
        from firmware_py.system import builder

        o = self.opts
        lockstep, realtime = self._clock_types
        n_steps = self.n_steps
        self.clock = lockstep(self.T, n_steps + 2) if o.clock == "lockstep" else \
            realtime(self.T, n_steps + 2, spin_s=o.spin_s)
        listeners = []
        if o.can_log is not None:
            from drivers.can_bus import CanLogWriter

            self.logger = CanLogWriter(o.can_log)   # timestamp order, off the loop, never raises
            listeners.append(self.logger)
        read_timeout = o.read_timeout
        if read_timeout is None:
            read_timeout = 0.5 if o.clock == "lockstep" else None   # real time: builder.open_drives
        wrap_encoder = None
        if o.faults is not None:
            wrap_encoder = self._wrap_faults
        setup = self.setup
        self.system = builder.build(
            self.cfg, clock=self.clock, setup=setup, listeners=listeners,
            read_timeout=read_timeout, busy_wait=o.busy_poll, wrap_encoder=wrap_encoder,
            wrap_force_sensor=getattr(setup, "wrap_force_sensor", None),
            # lockstep: the sensor sends one frame per SYNC over a pty that may deliver it after
            # the TPDOs: wait for it (bounded). Real time: it free-runs, never wait.
            ft_read_timeout=0.2 if o.clock == "lockstep" else 0.0, **overrides)
        if self.master_faults is not None:
            self.master_faults.ex = self.system.executive
        # what the drive set runs with (reported after close(), which releases it)
        self.sync_at = getattr(self.system.drives, "sync_at", None)
        self.read_timeout_s = getattr(self.system.drives, "read_timeout", None)
        return self.system

    def _wrap_faults(self, hw):
        from drivers.base import Hardware
        from hil.faults import MasterFaults

        def kill_emulator():
            if self.proc is not None:
                self.proc.kill()
            elif self.thread is not None:
                self.thread.stop_event.set()

        self.master_faults = MasterFaults(hw.encoder, self.opts.faults.faults, period=self.T,
                                          controller=self.setup.controller, kill=kill_emulator)
        # no filtering here: the safety layer detects every fault from the data itself
        return Hardware(self.master_faults, hw.amplifier, hw.force_sensor)

    # -- run --------------------------------------------------------------------------------------
    def loop(self):
        """Warm up, enable the drives, run the executive for the configured cycles."""
        import gc

        s, o = self.system, self.opts
        ds, ex = s.drives, s.executive
        ds.configure()   # SDO start-up now: the drives' own max torque (0x6072 x 0x6076) ...
        ex.safety.apply_drive_limits(ds)        # ... and the clamp never above it
        if o.attach is not None:      # a bus we did not start (the robot): the start pose first
            self._check_start_pose(ds, s.setup.table.q[0])
        ex.warmup()      # every kernel now, before enable(): the drives time out without set-points
        gc.collect()
        gc.freeze()           # the loop's collections then only scan what it allocates itself
        before = get_scheduler()
        self.sched = fifo_or_other(o.rt_priority)
        self.competitors = _rt_competitors(o.rt_priority) if o.rt_priority else []
        cpu0 = _cpu_times()
        if s.force_sensor is not None and o.clock == "lockstep":
            # each cycle reads the F/T frame sampled at the SYNC of its encoder data
            stats = ds.stats
            s.force_sensor.follow_sync(lambda: stats.syncs)
        ds.enable()               # from here on the arm moves (real time): start the loop at once
        self.stats0 = ds.stats.as_dict()
        self.clock.hook = self._health_hook(ds, ex)
        t_wall = time.perf_counter()
        stop_progress = _progress_thread(o.progress, ex, s.n_steps)
        self.clock.begin()
        try:
            ex.run(s.n_steps)
            self.stopped = ex.stopped_reason
            self._emulator_died(o)
        except StopRun as exc:
            self.stopped = f"DRIVE_FAULT: {exc}"
            ds.brake()
        except HilError as exc:
            if o.faults is None:
                raise
            self.stopped = f"EMULATOR_LOST: {exc}"
            try:
                ds.brake()
            except Exception:  # noqa: BLE001 - the bus is gone
                pass
        finally:
            stop_progress()
            gc.unfreeze()
            restore_scheduler(before)
        self.wall = time.perf_counter() - t_wall
        if o.faults is not None:
            self._fault_run()
        cpu1 = _cpu_times()
        if cpu0 and cpu1 and cpu1[1] > cpu0[1]:
            self.steal = 100.0 * (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1])
        if self.stopped is None and not (self.fault_run is not None and self.proc is not None
                                         and not self.proc.alive()):
            # the state after the last cycle closes the last cycle's sum (as in simulate)
            from firmware_py.controllers import Measurement

            m = Measurement(ds.n)
            ds.read(m.q, m.qd)
            s.recorder.push(s.n_steps * self.T, m, s.setup.final_reference(), np.zeros(ds.n))
        self.run_stats = ds.stats.as_dict()
        self.drive_info = ds.describe()
        self.ft_stats = s.hardware.force_sensor.stats() if s.hardware.force_sensor is not None \
            else None
        tel = s.telemetry
        s.close()                          # stops the telemetry writer: its status is final
        self.telemetry_status = tel.status() if tel is not None else None
        if self.logger is not None:      # the whole log written: its status goes in the JSON
            self.logger.stop()
            self.can_log_status = self.logger.status()
        self._stop_emulator()

    def _check_start_pose(self, ds, q_start):
        """As nnctl run's pre-flight: the arm must rest near the trajectory's first sample
        before the drives are enabled (named error, exit 2; nothing armed)."""
        from firmware_py.system.deploy import START_TOLERANCE

        answered = ds.probe(attempts=10)      # SYNCs until every drive has sent its TPDOs
        if not all(answered):
            silent = [n for n, a in zip(ds.node_ids, answered) if not a]
            raise ConfigError("channel", self.opts.attach, f"a bus whose drives answer (silent: "
                              f"{', '.join(map(str, silent))})")
        q, qd = np.zeros(ds.n), np.zeros(ds.n)
        ds.read(q, qd)
        dev = float(np.max(np.abs(q - np.asarray(q_start, float))))
        if not dev <= START_TOLERANCE:
            raise ConfigError("channel", self.opts.attach,
                              f"an arm resting within {START_TOLERANCE} rad of the trajectory's "
                              f"start (max |q - q_d(0)| = {dev:.4f} rad: move it there first)")

    def _emulator_died(self, o) -> None:
        """Outside a fault campaign, an emulator that died during the run is the HIL set-up
        failing (exit 1, "emulator exited ..."), even when the safety layer saw the link go
        first (EMULATOR_LOST): the stop is real, but it was not the robot's."""
        proc = self.proc
        if o.faults is not None or proc is None or not str(self.stopped or "").startswith(
                "EMULATOR_LOST"):
            return
        try:
            code = proc.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            return
        if code != 0:                    # 0: it left after our disconnect, as told
            raise HilError(f"emulator exited with code {code} during the run{proc._tail()}")

    def _health_hook(self, ds, ex):
        """Per-cycle check between the executive's cycles: a dead emulator ends the run."""
        health = {"stale": 0, "consecutive": 0}
        max_consecutive = 4 if self.opts.clock == "lockstep" else max(20, int(0.25 / self.T))
        faults = self.opts.faults

        def lost(msg):      # fault runs: a safe stop with its reason code, not an exception
            if faults is None:
                raise HilError(msg)
            from firmware_py.safety import Reason

            ex.fault_stop(Reason.EMULATOR_LOST, msg)

        def hook():
            proc, thread = self.proc, self.thread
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

        return hook

    def _fault_run(self):
        from hil.faults import KINDS, try_rearm

        s, faults = self.system, self.opts.faults
        ds, ex, rec, tel = s.drives, s.executive, s.recorder, s.telemetry
        mf = self.master_faults
        late_end = mf.late_tpdos()            # before any re-arm below reads the bus again
        rearmed, waited = (None, 0)
        # the runner re-arms only where the executive did not try itself (resume off): an
        # executive that tried and gave up has not recovered, whatever the drives do later
        if self.stopped is not None and not self.stopped.startswith("EMULATOR_LOST") and \
                not getattr(ex, "recoveries", None) and \
                all(KINDS[f.kind].rearm for f in faults.faults):
            rearmed, waited = try_rearm(ds)
        if tel is not None and tel.writer is not None:
            tel.stop_writer()
        recs = [dict(r) for r in getattr(ex, "recoveries", [])]
        if recs and rearmed is None:      # re-armed and resumed by the executive
            rearmed = all(r["recovered"] for r in recs)
        self.fault_run = {"master_injected": list(mf.injected),
                          "recoveries": recs, "rearmed": rearmed, "rearm_cycles": waited,
                          "cycles_run": int(ex.cycles), "k_end": int(ex.k),
                          "n_steps": int(s.n_steps), "final_stop": self.stopped,
                          "late_after": [None if mf.late_at.get(i) is None or late_end is None
                                         else late_end - mf.late_at[i]
                                         for i in range(len(mf.all_faults))],
                          "t": rec.t[:rec.n].copy(), "q": rec.q[:rec.n].copy(),
                          "q_d": rec.q_d[:rec.n].copy()}
        if tel is not None:
            self.fault_run["telemetry"] = {"pushed": int(tel.pushed), "dropped": int(tel.dropped),
                                           "path": self.cfg.sections["telemetry"].path}

    def _stop_emulator(self):
        """Stop the emulator; its report and the true joint states (thread or process)."""
        if self.thread is not None:
            self.thread.stop()
            self.emu_report = self.thread.emu.stats()
            if self.thread.emu.faults is not None:
                self.emu_report["fault_injection"] = self.thread.emu.faults.report()
            self.truth = self.thread.emu.truth()
            self.thread = None
        elif self.proc is not None:
            code = self.proc.stop(timeout=5.0)
            if os.path.exists(self.report_path):
                with open(self.report_path) as f:
                    self.emu_report = json.load(f)
            if os.path.exists(self.truth_path):
                with np.load(self.truth_path) as z:
                    self.truth = {k: z[k] for k in z.files}
            self.emu_report["exit_code"] = code
            self.proc.close()
            self.proc = None

    # -- 3. score -----------------------------------------------------------------------------
    def score(self) -> dict:
        """The ``nnctl simulate`` JSON on the measured states, ``cycles_true`` on the emulator's
        true states, and the ``hil``, ``loop``, ``bus``, ``drives`` blocks."""
        from firmware_py.system.setup import tracking_result

        s, o = self.system, self.opts
        setup, rec, table, ex = s.setup, s.recorder, s.setup.table, s.executive
        uncertainty = self.cfg.robot.uncertainty
        extra = None
        if self.truth is not None and self.truth["q"].shape[0] >= rec.n:
            extra = [self.truth["q"][:rec.n], self.truth["qd"][:rec.n]]
        dense, dense_extra, filled = densify(rec, table, s.n_steps, self.T, extra) \
            if self.stopped is None else (rec, extra, 0)
        if hasattr(setup, "score"):          # a prepared setup scores itself (force scenarios)
            result = setup.score(dense, truth=self.truth, emu_report=self.emu_report,
                                 stopped_reason=self.stopped, uncertainty=uncertainty)
        else:
            result = tracking_result(setup, dense, uncertainty=uncertainty,
                                     stopped_reason=self.stopped)
        if dense_extra is not None and dense.n > table.n and not hasattr(setup, "score"):
            true = tracking_result(setup, dense, uncertainty=uncertainty, q=dense_extra[0],
                                   qd=dense_extra[1])
            result["cycles_true"] = true["cycles"]
        rs, st0, emu = self.run_stats, self.stats0, self.emu_report
        d = {k: rs[k] - st0[k] for k in st0 if isinstance(st0[k], int)}
        bus_emu = emu.get("bus", {})
        dropped = sum(t.get("frames_dropped", 0) for t in emu.get("transports", {}).values())
        frames_lost = d["tpdo_missing"] + int(emu.get("rpdo_lost", 0)) + dropped
        n_cycles = int(getattr(ex, "cycles", rec.n))
        loop = self.clock.summary()
        ex_missed = getattr(ex, "missed", None)
        overruns = int(getattr(ex, "_overruns", loop["overruns"])) if ex_missed is not None \
            else loop["overruns"]
        skipped = int(ex_missed) if ex_missed is not None else loop["overruns"]
        missed = skipped + d["stale_reads"]
        can = self.cfg.sections["drivers.can"]
        from firmware_py.safety import limits_report

        result["peak_torque"] = ex.safety.peak_torque()
        result["limits"] = limits_report(ex.safety.config)
        result["hil"] = {"transport": o.transport, "clock": o.clock,
                         "rate_hz": self.cfg.controller.rate_hz, "bitrate": can.bitrate,
                         "seed": o.seed, "imperfections": o.imperfections,
                         "sync_offset_s": float(self.cfg.controller.sync_offset),
                         "sync_at": self.sync_at, "read_timeout_s": self.read_timeout_s,
                         "endpoints": self.endpoints, "wall_s": self.wall, "sched": self.sched,
                         "emulator_sched": (self.proc_info or {}).get("sched", self.sched),
                         "load_average": _loadavg(), "cpu_steal_pct": self.steal,
                         "rt_competitors": self.competitors, "cycles_run": n_cycles,
                         "wiring": "firmware_py.system.builder.build",
                         "config": self.cfg.source}
        result["loop"] = {"missed": int(missed), "miss_rate": missed / max(1, n_cycles + skipped),
                          "overruns": overruns, "cycles_skipped": skipped,
                          "samples_filled": filled, "stale_reads": d["stale_reads"],
                          "latency_us": loop["latency_us"], "wake_us": loop["wake_us"],
                          "read_us_max": rs["read_us_max"]}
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
                         "rpdo_lost": emu.get("rpdo_lost"),
                         "rpdo_dup": emu.get("rpdo_dup"), "transport_dropped": dropped,
                         "frames_tx": d["frames_tx"], "frames_rx": d["frames_rx"],
                         "bitrate": can.bitrate, "enforce_timing": bus_emu.get("enforce_timing"),
                         "bits": bus_emu.get("bits_running"),
                         "max_queue_delay_us": bus_emu.get("max_queue_delay_us")}
        over = self.clock.resp[:self.clock.n] > self.T
        result["loop"]["over_period"] = int(np.count_nonzero(over))
        result["torque"] = self._torque(rec)
        di = self.drive_info
        result["drives"] = {"faults": di["faults"], "emcy": di["emcy"],
                            "emulator_faults": emu.get("faults"),
                            "torque_saturated": emu.get("torque_saturated"),
                            "calibration": di["calibration"],
                            "imperfections": emu.get("imperfections")}
        if getattr(s.setup, "arm", None) is not None:     # an n-joint arm: n nodes both sides
            result["drives"]["node_ids"] = list(di["node_ids"])
            result["hil"]["emulator_node_ids"] = (self.proc_info or {}).get("node_ids")
        if self.ft_stats is not None:
            result["ft"] = self.ft_stats
        ts = getattr(self, "telemetry_status", None)      # None: no telemetry configured
        result["telemetry_complete"] = None if ts is None else ts["telemetry_complete"]
        result["telemetry_error"] = None if ts is None else ts["telemetry_error"]
        if ts is not None:
            result["telemetry"] = ts
        if self.can_log_status is not None:   # can_log_complete: false + can_log_error if not
            result.update(self.can_log_status)
        if self.fault_run is not None:
            self.fault_run["emulator"] = emu.get("fault_injection")
            result["fault_run"] = self.fault_run
        return result

    def _torque(self, rec) -> dict:
        """Peak |tau| commanded against the lower of the drives' max torque (0x6072) and the
        safety layer's tau_max."""
        from firmware_py.system.verdict import torque_summary

        drive = [math.inf if v is None else float(v) for v in self.drive_info["max_torque"]]
        safety = getattr(getattr(self.system, "executive", None), "safety", None)
        tmax = safety.config.tau_max if safety is not None else (math.inf,) * 3
        lim = [min(a, b) for a, b in zip(drive, tmax)]
        src = "drive 0x6072" if all(a <= b for a, b in zip(drive, tmax)) else \
            "min of drive 0x6072 and [limits] tau_max"
        return torque_summary(rec.tau[:rec.n], lim, src,
                              saturated=self.emu_report.get("torque_saturated"))

    # -- teardown -------------------------------------------------------------------------------
    def close(self):
        if self.system is not None:
            self.system.close()
            self.system = None
        if self.logger is not None:
            self.logger.stop()
            self.logger = None
        if self.thread is not None:
            self.thread.stop()
            self.thread = None
        if self.proc is not None:
            self.proc.stop(timeout=2.0)
            self.proc.close()
            self.proc = None
        for p in (self.report_path, self.truth_path):
            try:
                os.remove(p)
            except OSError:
                pass
        try:
            os.rmdir(self.tmpdir)
        except OSError:
            pass


def run(cfg, opts: HilOptions, *, setup=None, **overrides) -> dict:
    """The HIL job: start the emulator, point the bus at it, build the deployed system, run it,
    score it against the emulator's truth. Always tears everything down."""
    from firmware_py.system import builder

    old_term = signal.getsignal(signal.SIGTERM)
    in_main = _in_main_thread()

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    if in_main:
        signal.signal(signal.SIGTERM, on_term)
    h = None
    # the emulator process first: its imports and kernel loading overlap with planning here
    early = take_started() if opts.attach is None and opts.transport != "virtual" else None
    try:
        if setup is None:     # the controller, its reference and the start pose of the emulator
            setup = builder.plan(cfg, cal_file=builder.load_calibration(cfg),
                                 **{k: overrides.pop(k) for k in ("model", "gains", "options")
                                    if k in overrides})
        q0 = getattr(setup, "q0", setup.table.q[0])
        qd0 = getattr(setup, "qd0", setup.table.qd[0])
        h = HilRun(cfg, opts, setup=setup)
        h.proc, early = early, None
        h.start_emulator(q0, qd0, getattr(setup, "emulator_argv", list)())
        h.point_bus()
        h.build(**overrides)
        h.loop()
        return h.score()
    except HilError:
        raise
    except Exception as exc:
        # anything that fails because the emulator died (a drive that does not answer, an SDO
        # or a send on a closed link) is the emulator's failure, not a configuration error or
        # a traceback: say so (exit 1), with the emulator's last output
        if h is not None and h.proc is not None and _exited(h.proc.proc, 0.5) and h.proc.proc.returncode != 0:
            raise HilError(f"emulator exited with code {h.proc.proc.returncode} during start-up "
                           f"({type(exc).__name__}: {exc}){h.proc._tail()}") from None
        if isinstance(exc, DriveError):
            raise HilError(str(exc)) from None
        raise
    finally:
        import gc

        gc.unfreeze()
        if in_main:
            signal.signal(signal.SIGTERM, old_term)
        if early is not None:        # planning failed before the emulator got its arguments
            early.stop(timeout=2.0)
            early.close()
        if h is not None:
            h.close()


def load_controller_kernels(setup) -> None:
    """Compile (or load from the cache) the kernel of the run's fused controller step now, on a
    copy (the step binds its own arrays), so that the executive's warm-up finds it loaded: the
    same kernel and signature, earlier, overlapped with the emulator's start-up."""
    c = getattr(setup, "controller", None)
    if getattr(c, "_fast", None) is None or not hasattr(c._fast, "prepare"):
        return
    import copy

    from firmware_py.controllers.base import Measurement, Reference

    n = setup.table.q.shape[1]
    cc = copy.deepcopy(c)
    cc._fast.prepare(Measurement(n), Reference(n), np.zeros(n))


def _progress_thread(progress, ex, total: int, interval: float = 0.25):
    """Call ``progress(ex.k, total)`` every ``interval`` s from a daemon thread while the loop
    runs (the loop itself never calls it); returns the function that stops it."""
    if progress is None:
        return lambda: None
    import threading

    stop = threading.Event()

    def run():
        while not stop.wait(interval):
            try:
                progress(int(ex.k), total)
            except Exception:  # noqa: BLE001 - a progress display never stops the run
                return

    t = threading.Thread(target=run, name="hil-progress", daemon=True)
    t.start()

    def halt():
        stop.set()
        t.join(timeout=1.0)
        try:
            progress(int(ex.k), total)
        except Exception:  # noqa: BLE001
            pass

    return halt


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
