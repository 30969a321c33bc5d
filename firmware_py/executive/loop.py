"""The control executive's loop: read -> update -> write at a fixed period.

One loop for every deployment: the offline simulation runs it with in-memory drivers and a
lockstep clock that advances the plant; the HIL run and the robot use the same loop with CAN and
serial drivers and :class:`firmware_py.rt.realtime.RealtimeClock`. Per cycle k (deadline
t0 + k T, absolute: no drift):

    wake -> read (encoder [+ force sensor], reference row k) -> safety input checks ->
    update (controller; NN divergence guard) -> safety filter (NaN/Inf, limits, rate) ->
    write -> record (timing ring, telemetry ring, recorder) -> overrun check -> sleep

* Overrun policy (as ros2_control's controller manager): when a cycle ends after the next
  deadline, the missed deadlines are counted (``missed``), a DEADLINE_MISSED event is queued
  for the log, and the loop skips ahead to the first deadline still in the future: the cycle
  index (and with it t and the reference sample) jumps by 1 + missed. Never a catch-up burst.
  The controller's ``period`` argument is then the elapsed nominal time (1 + missed) T.
* Per-phase timing (read / update / write / whole cycle, and the wake-up latency, in us) goes
  into a preallocated :class:`~firmware_py.rt.ring.RingBuffer` (``timing``), the last
  ``timing_capacity`` cycles; :meth:`Executive.summary` reports percentiles.
* Watchdog: a cycle whose work exceeds ``watchdog_budget`` (default: the period) raises
  WATCHDOG_CYCLE; ``watchdog_cycles`` consecutive ones are a safe stop. With
  ``watchdog_timeout`` a :class:`Watchdog` thread stops the robot (zero torque, brake) when no
  cycle completes for that long (a driver call hanging with the GIL released).
* Safety (:mod:`firmware_py.safety`) between controller and drivers; every reaction counted,
  logged (after the loop, or by the telemetry thread) and flagged in the telemetry.
* Allocation-free: after the first cycles nothing here creates a Python object per cycle
  (cycle counters are floats, kernels return small ints or floats, all arrays preallocated;
  see tests/test_alloc_loop.py for the proof and docs/executive.md for what numba's own
  argument handling costs).

The parts: this module (state, the cycle, ``run``), :mod:`.paths` (per-cycle bookkeeping, the
compiled and the reference implementation), :mod:`.stopping` (safe stop, recovery),
:mod:`.report` (summary), :mod:`.warmup`, :mod:`.watchdog`, :mod:`.recorder`, :mod:`.blend`.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

import firmware_py.executive.cycle as C
from firmware_py.controllers.base import Controller, Measurement, Reference
from firmware_py.executive.cycle import load_reference
from firmware_py.executive.paths import FastPath, ReferencePath
from firmware_py.executive.recorder import Recorder
from firmware_py.executive.report import TIMING_COLUMNS, Report
from firmware_py.executive.stopping import Stopping
from firmware_py.executive.watchdog import Watchdog
from firmware_py.rt import ptr
from firmware_py.rt.clock import Clock
from firmware_py.rt.ring import RingBuffer
from firmware_py.errors import ConfigError
from firmware_py.safety import (
    _FCODE,
    check_joints,
    DriveMonitor,
    Reason,
    SafetyConfig,
    SafetyLayer,
    bus_error_source,
    fallback_for,
    force_status_source,
)
from firmware_py.trajectories import TrajectoryTable

log = logging.getLogger("firmware_py.executive")


def _joints(controller, table) -> int:
    """n: the trajectory table's joints, which must be the controller's model's."""
    n = int(np.asarray(table.q).shape[1])
    m = getattr(getattr(controller, "model", None), "n", n)
    if m != n:
        raise ConfigError("trajectory", f"{n} joints", f"the controller's {m}-joint model")
    return check_joints(n, "joints")


def _can_hold_position(controller) -> bool:
    """The force controller's degrade hook (firmware_py/force: enter/leave_position_hold)."""
    return callable(getattr(controller, "enter_position_hold", None)) and \
        callable(getattr(controller, "leave_position_hold", None))


class Executive(Stopping, Report):
    """Runs ``controller`` against ``hardware`` along a trajectory table at its period.

    ``safety``: a :class:`SafetyConfig` or :class:`SafetyLayer` (default: ``SafetyConfig()``,
    the simulation defaults); ``telemetry``: a :class:`firmware_py.telemetry.Telemetry` (or
    None); ``realtime``: a :class:`firmware_py.rt.realtime.RealtimeConfig` applied around
    ``run`` (or None); ``timing_capacity``: cycles of per-phase timing kept; ``fast``: use the
    compiled pointer kernels of :mod:`firmware_py.executive.cycle` (default when numba is
    there) or the array-kernel reference path (same results; what ``FIRMWARE_PY_NOJIT=1`` runs).

    Do not rebind ``meas``/``ref`` arrays (or the recorder's/telemetry's) after construction:
    the fast path holds their addresses.
    """

    def __init__(self, controller: Controller, hardware, table: TrajectoryTable, clock: Clock,
                 recorder: Recorder | None = None, *, safety=None, telemetry=None,
                 realtime=None, timing_capacity: int = 1 << 17, fast: bool = True,
                 drive_monitor="auto"):
        self.controller = controller
        self.hw = hardware
        self.table = table
        self.clock = clock
        self.period = float(table.T)
        self.recorder = recorder
        self.n = n = _joints(controller, table)     # every joint vector below has n entries
        self.meas = Measurement(n)
        self.ref = Reference(n)
        self.tau = np.zeros(n)          # command sent
        self.tau_raw = np.zeros(n)      # controller output
        self._tab = np.ascontiguousarray(np.hstack([table.q, table.qd, table.qdd]), float)
        if isinstance(safety, SafetyLayer):
            self.safety = safety
        else:
            self.safety = SafetyLayer(safety if safety is not None else SafetyConfig(joints=n),
                                      self.period)
        cfg = self.safety.config
        if cfg.joints != n:
            raise ConfigError("limits", f"{cfg.joints} joints",
                              f"one value per joint of the {n}-joint arm")
        self.fallback = fallback_for(controller) if cfg.nn_guard else None
        self._net = getattr(controller, "net", None)
        self.safety.set_position_hold_capable(_can_hold_position(controller))
        self._mon = DriveMonitor.for_amplifier(hardware.amplifier) if drive_monitor == "auto" \
            else drive_monitor
        self._bs = np.zeros(3 + n)          # blend state [k0, n_b, T, q0]
        self._bs[2] = self.period
        self.recoveries: list = []
        self._recovering = self._blending = self._wd_pause = False
        self._rec_fresh = self._rec_wait = self._rearm_fail = 0
        self.telemetry = telemetry
        self.realtime = realtime
        self.timing = RingBuffer(int(timing_capacity), len(TIMING_COLUMNS))
        self._tm = np.zeros(len(TIMING_COLUMNS))
        self.ls = np.zeros(C.L_SIZE)
        self._now = clock.now               # bound once
        self._timer = time.perf_counter
        self._fs = getattr(hardware, "force_sensor", None)
        self._fstat_src = force_status_source(self._fs)     # F/T frame status (or None)
        self._be_src = bus_error_source(hardware.encoder)   # transport errors (or None)
        self._be0 = 0                       # its count when the loop started
        self._stamped = cfg.max_sample_age is not None
        self._c_now = self._c_w0 = 0.0      # the read block's now, start stamp, sequence
        self._c_seq = 0
        self.stopped_reason: str | None = None
        self.rt_report: dict | None = None
        self._stop_request = 0
        self._stop_lock = threading.Lock()
        self._running = False
        self._heartbeat = time.perf_counter()
        self.fast = bool(fast and ptr.AVAILABLE)
        self._reset_counters()
        self._path = FastPath(self) if self.fast else ReferencePath(self)

    # -- state -------------------------------------------------------------------------------------
    def _reset_counters(self):
        ls, cfg = self.ls, self.safety.config
        ls[:] = 0.0
        ls[C.L_T] = self.period
        ls[C.L_DT] = self.period
        ls[C.L_BUDGET] = self.period if cfg.watchdog_budget is None else cfg.watchdog_budget
        ls[C.L_WDLIM] = math.inf if cfg.watchdog_cycles is None else cfg.watchdog_cycles
        ls[C.L_NNOB] = cfg.nn_output_bound
        ls[C.L_NNWB] = cfg.nn_weight_bound
        ls[C.L_HASTEL] = 1.0 if self.telemetry is not None else 0.0
        ls[C.L_HASREC] = 1.0 if self.recorder is not None else 0.0
        ls[C.L_DEC] = self.telemetry.decimation if self.telemetry is not None else 1.0
        self.t0 = 0.0
        self.active = self.controller
        self._nn_armed = bool(cfg.nn_guard and self._net is not None and self.fallback is not None)

    @property
    def k(self) -> int:
        """Index of the next cycle (deadline t0 + k T)."""
        return int(self.ls[C.L_K])

    @property
    def cycles(self) -> int:
        return int(self.ls[C.L_CYC])

    @property
    def missed(self) -> int:
        return int(self.ls[C.L_MISSED])

    @property
    def drive_monitor(self):
        """The :class:`~firmware_py.safety.DriveMonitor` polled each cycle (None: the amplifier
        driver reports no faults)."""
        return self._mon

    def _reference(self, k):
        load_reference(self._tab, float(k), self.ref.q, self.ref.qd, self.ref.qdd)

    # -- the loop ----------------------------------------------------------------------------------
    def start(self):
        self._reset_counters()
        self.stopped_reason = None
        self._stop_request = 0
        self.recoveries = []
        self._recovering = self._blending = False
        self.safety.set_position_hold_capable(_can_hold_position(self.active))
        self.safety.reset()
        if self._mon is not None:
            self._mon.rearmed()
        if self._path.stale(self):   # someone rebound an array: rebuild (not per cycle)
            self._path = FastPath(self)
        self.meas.seq = self.hw.encoder.read(self.meas.q, self.meas.qd)
        if self._be_src is not None:       # earlier transport errors are history
            self._be0 = self._be_src.bus_errors
        if self._fs is not None:
            self._fs.read(self.meas.wrench)
        self._reference(0)
        self.controller.reset(self.meas, self.ref)
        self.rebase()

    def rebase(self):
        """Re-stamp t0 = now (after a warm-up or real-time setup between start() and step())."""
        ls = self.ls
        self.t0 = self._now()
        ls[C.L_T0] = self.t0
        ls[C.L_DL] = self.t0 + ls[C.L_K] * self.period
        self._heartbeat = self._timer()

    def _read(self) -> int:
        """The read block every cycle starts with (running or recovering): stamp, encoder
        (+ force sensor), sample age, then the path's pre step (reference row, latency, input
        checks). Leaves now / start stamp / sequence in ``_c_now``, ``_c_w0``, ``_c_seq`` and
        returns the input checks' action."""
        now = self._now()
        w0 = self._timer()
        self._heartbeat = w0
        meas, hw = self.meas, self.hw
        seq = hw.encoder.read(meas.q, meas.qd)
        meas.seq = seq
        fseq = -2
        fstat = 0
        if self._fs is not None:
            fseq = self._fs.read(meas.wrench)
            if self._fstat_src is not None:
                fstat = self._fstat_src.status
        age = -1.0
        if self._stamped:
            stamp = getattr(hw.encoder, "stamp", None)
            if stamp is not None:
                age = now - stamp
        self._c_now = now
        self._c_w0 = w0
        self._c_seq = seq
        return self._path.pre(seq, fseq, age, now, fstat)

    def step(self) -> bool:
        """One cycle; False once the loop has stopped (then the drivers are not touched)."""
        if self._stop_request:
            return self._requested_stop()
        if self.stopped_reason is not None:
            return self._recovery_step() if self._recovering else False
        path, timer = self._path, self._timer
        # -- read
        action = self._read()
        now, w0, seq = self._c_now, self._c_w0, self._c_seq
        be = self._be_src
        if be is not None and be.bus_errors != self._be0:     # a transport error in this read
            return self._bus_error_stop(now, w0, seq)
        if self._blending and not path.blend(self.ls.item(C.L_K)):
            self._blending = False
        if self._mon is not None:
            code = self._mon.poll()        # statusword fault / EMCY / heartbeat lost
            if code:
                return self._drive_stop(code, now, w0, seq)
        w1 = timer()
        # -- update
        if action == 0 or action > 2:
            if action > 2:
                self._position_hold(action)
            ls = self.ls
            self.active.update(ls.item(C.L_TNOW), ls.item(C.L_DT), self.meas, self.ref,
                               self.tau_raw)
            if self._nn_armed and path.nn():
                self._fall_back()
            if path.filt():
                self._stop_from_safety()
                return self._stopped_cycle(now, w0, w1, seq)
        elif action == 2:
            self._stop_from_safety()
            return self._stopped_cycle(now, w0, w1, seq)
        # action 1: hold the last command (tau unchanged, controller not run)
        w2 = timer()
        if self._stop_request:
            return self._requested_stop()
        # -- write
        self.hw.amplifier.write(self.tau)
        w3 = timer()
        # -- account, record, pace
        if path.post(now, w0, w1, w2, w3, seq):
            return self._watchdog_stop()
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    # -- degraded modes (rare: may allocate) -------------------------------------------------------
    def _fall_back(self):
        """NN divergence: the base controller takes over from this cycle on."""
        self._nn_armed = False
        fb, ls = self.fallback, self.ls
        fb.reset(self.meas, self.ref)
        fb.update(ls.item(C.L_TNOW), ls.item(C.L_DT), self.meas, self.ref, self.tau_raw)
        self.active = fb
        self.safety.set_position_hold_capable(_can_hold_position(fb))
        self.safety.fallback_reason = (f"NN_DIVERGED at cycle {self.k}: "
                                       f"dropped to the {fb.name} base controller")

    def _position_hold(self, action) -> None:
        """Force data bad beyond stale_hold (enter) / fresh again (leave)."""
        c = self.active
        if action == 3:
            why = Reason(int(self.safety.st[_FCODE])).name
            c.enter_position_hold(why)
            log.warning("cycle %d: %s: force control degraded to position hold", self.k, why)
        else:
            c.leave_position_hold()
            log.warning("cycle %d: force data fresh again: force control resumed", self.k)

    def warmup(self, cycles: int = 3) -> None:
        """Compile (or load from cache) every kernel a cycle calls, on copies, without driver
        I/O: the first real cycle then runs at speed (:mod:`firmware_py.executive.warmup`)."""
        from firmware_py.executive.warmup import warm_up

        warm_up(self, cycles)

    def run(self, n_steps: int) -> int:
        """start(), then up to ``n_steps`` cycles (fewer after a safe stop). With ``realtime``
        set: warm-up, real-time setup of this thread, the watchdog and telemetry threads
        around the loop; everything is undone afterwards. Returns the next cycle index."""
        self.start()
        writer_started = False
        session = None
        wd = None
        cfg = self.safety.config
        self._thread_t0 = self._thread_t1 = time.thread_time()
        self._proc_t0 = self._proc_t1 = time.process_time()
        self._wall_t0 = self._wall_t1 = time.perf_counter()
        try:
            if self.realtime is not None:
                self.warmup()
            tel = self.telemetry
            if tel is not None and tel.sinks and tel.writer is None:
                prio = None if self.realtime is None else self.realtime.helper_priority
                tel.start_writer(tel.sinks, on_drain=self._drain_events, priority=prio)
                writer_started = True
            if cfg.watchdog_timeout is not None:
                prio = None
                if self.realtime is not None and self.realtime.priority is not None:
                    prio = self.realtime.priority + 1
                wd = Watchdog(self, cfg.watchdog_timeout, prio)
            if self.realtime is not None:
                from firmware_py.rt.realtime import RealtimeSession

                session = RealtimeSession(self.realtime)
                self.rt_report = session.apply()
            self._running = True
            if wd is not None:
                wd.start()
            self.rebase()                      # the first deadline is now
            self._thread_t0 = time.thread_time()
            self._proc_t0 = time.process_time()
            self._wall_t0 = time.perf_counter()
            step = self.step
            for _ in range(n_steps):
                if not step():
                    break
        finally:
            self._running = False
            self._thread_t1 = time.thread_time()
            self._proc_t1 = time.process_time()
            self._wall_t1 = time.perf_counter()
            if wd is not None:
                wd.stop()
            if session is not None:
                session.restore()
            if writer_started:
                self.telemetry.stop_writer()
            self._drain_events()
        return self.k

    def _drain_events(self):
        self.safety.log_events()
