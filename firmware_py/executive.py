"""The control executive: read -> update -> write at a fixed period.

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
"""
from __future__ import annotations

import abc
import copy
import logging
import math
import threading
import time

import numpy as np

from firmware_py._jit import jit
from firmware_py.controllers.base import Controller, Measurement, Reference
from firmware_py.rt import cycle as C
from firmware_py.rt import ptr
from firmware_py.rt.cycle import load_reference, recorder_push
from firmware_py.rt.ring import RingBuffer
from firmware_py.safety import (_FCODE, HOLD, REARMABLE, STOP, DriveMonitor, Reason,
                                SafetyConfig, SafetyLayer, end_cycle_kernel, fallback_for,
                                force_status_source, mark_kernel, sent_kernel)
from firmware_py.trajectories import TrajectoryTable

log = logging.getLogger("firmware_py.executive")

TIMING_COLUMNS = ("read_us", "update_us", "write_us", "cycle_us", "latency_us")


class Clock(abc.ABC):
    """Time source and pacing of the loop."""

    @abc.abstractmethod
    def now(self) -> float:
        ...

    @abc.abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return at (or as soon as possible after) time ``t``."""


@jit
def copy_row(src, i, dst):
    for j in range(dst.shape[0]):
        dst[j] = src[i, j]


@jit
def all_finite(a):
    for j in range(a.shape[0]):
        if not math.isfinite(a[j]):
            return False
    return True


@jit
def blend_reference(tab, kf, bs, q, qd, qdd):
    """Rejoin after a re-arm: q_r = q0 + s(tau) (q_d(k) - q0), tau = (k - k0) / n_b, with the
    quintic s = 10 tau^3 - 15 tau^4 + 6 tau^5 (s' = s'' = 0 at both ends): the reference starts
    at rest at the arm's position q0 and ends on the trajectory with its velocity and
    acceleration, no step in q, qd or qdd. bs = [k0, n_b, T, q0(3)]. Overwrites (q, qd, qdd)
    and returns 1 while blending; 0 (untouched) once tau >= 1."""
    nb = bs[1]
    tau = (kf - bs[0]) / nb
    if tau >= 1.0:
        return 0
    if tau < 0.0:
        tau = 0.0
    i = np.int64(kf) % tab.shape[0]
    tb = nb * bs[2]
    u = 1.0 - tau
    s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau * tau * u * u / tb
    dds = 60.0 * tau * u * (1.0 - 2.0 * tau) / (tb * tb)
    for j in range(3):
        d = tab[i, j] - bs[3 + j]
        v = tab[i, 3 + j]
        q[j] = bs[3 + j] + s * d
        qd[j] = s * v + ds * d
        qdd[j] = s * tab[i, 6 + j] + 2.0 * ds * v + dds * d
    return 1


if ptr.AVAILABLE:
    from numba import carray as _carray

    from firmware_py.rt.ptr import f64p as _f64p
    from firmware_py.rt.ptr import gil_jit as _gil_jit
    from firmware_py.rt.ptr import i64p as _i64p

    @_gil_jit
    def _blend_ptr(addr, kf):
        """blend_reference over an address table [tab, n, bs, ref q, qd, qdd] (no MemInfo)."""
        P = _carray(_i64p(addr), 6)
        tab = _carray(_f64p(P[0]), (P[1], 9))
        bs = _carray(_f64p(P[2]), 6)
        return blend_reference(tab, kf, bs, _carray(_f64p(P[3]), 3), _carray(_f64p(P[4]), 3),
                               _carray(_f64p(P[5]), 3))
else:
    _blend_ptr = None


def _can_hold_position(controller) -> bool:
    """The force controller's degrade hook (firmware_py/force: enter/leave_position_hold)."""
    return callable(getattr(controller, "enter_position_hold", None)) and \
        callable(getattr(controller, "leave_position_hold", None))


class Recorder:
    """Preallocated per-cycle log of the quantities the metrics and plots need (offline runs;
    real-time runs use :class:`firmware_py.telemetry.Telemetry`)."""

    FIELDS = ("q", "qd", "q_d", "qd_d", "qdd_d", "tau")

    def __init__(self, n_steps: int):
        self._cnt = np.zeros(1, np.int64)
        self.t = np.zeros(n_steps)
        for f in self.FIELDS:
            setattr(self, f, np.zeros((n_steps, 3)))

    @property
    def n(self) -> int:
        return int(self._cnt[0])

    @n.setter
    def n(self, value: int) -> None:
        self._cnt[0] = value

    def push(self, t, meas, ref, tau):
        recorder_push(self._cnt, self.t, self.q, self.qd, self.q_d, self.qd_d, self.qdd_d,
                      self.tau, t, meas.q, meas.qd, ref.q, ref.qd, ref.qdd, tau)


class Watchdog(threading.Thread):
    """Stops the robot when the loop has not completed a cycle for ``timeout`` s (wall clock).

    It runs above the loop's real-time priority when it may, checks every timeout / 4, and on
    expiry calls :meth:`Executive.emergency_stop` from its own thread (zero torque + brake
    through the amplifier driver); the loop then ends at its next opportunity.
    """

    def __init__(self, executive: "Executive", timeout: float, priority: int | None = None):
        super().__init__(name="executive-watchdog", daemon=True)
        self.ex = executive
        self.timeout = float(timeout)
        self.priority = priority
        self._stop_ev = threading.Event()
        self.fired = False

    def run(self):
        import os

        if self.priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(99, self.priority)))
            except (OSError, AttributeError):
                pass
        poll = self.timeout / 4.0
        timer = time.perf_counter
        while not self._stop_ev.wait(poll):
            idle = timer() - self.ex._heartbeat
            if idle > self.timeout and self.ex._running and not self.ex._wd_pause:
                self.fired = True
                self.ex.emergency_stop(Reason.WATCHDOG_TIMEOUT, idle)
                return

    def stop(self):
        self._stop_ev.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(1.0)


def _readonly_like(orig, dup, depth: int = 0) -> None:
    """Mark the copy's arrays read-only where the original's are: numba compiles a separate
    specialisation for read-only arrays, which a plain deepcopy would leave uncompiled."""
    d = getattr(orig, "__dict__", None)
    if d is None or depth > 4:
        return
    for k, v in d.items():
        cv = getattr(dup, k, None)
        if isinstance(v, np.ndarray):
            if not v.flags.writeable and isinstance(cv, np.ndarray):
                cv.flags.writeable = False
        elif hasattr(v, "__dict__") and not isinstance(v, type) and cv is not None:
            _readonly_like(v, cv, depth + 1)


class Executive:
    """Runs ``controller`` against ``hardware`` along a trajectory table at its period.

    ``safety``: a :class:`SafetyConfig` or :class:`SafetyLayer` (default: ``SafetyConfig()``,
    the simulation defaults); ``telemetry``: a :class:`firmware_py.telemetry.Telemetry` (or
    None); ``realtime``: a :class:`firmware_py.rt.realtime.RealtimeConfig` applied around
    ``run`` (or None); ``timing_capacity``: cycles of per-phase timing kept; ``fast``: use the
    compiled pointer kernels of :mod:`firmware_py.rt.cycle` (default when numba is there) or
    the array-kernel reference path (same results; what ``FIRMWARE_PY_NOJIT=1`` runs).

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
        self.meas = Measurement()
        self.ref = Reference()
        self.tau = np.zeros(3)          # command sent
        self.tau_raw = np.zeros(3)      # controller output
        self._tab = np.ascontiguousarray(np.hstack([table.q, table.qd, table.qdd]), float)
        if isinstance(safety, SafetyLayer):
            self.safety = safety
        else:
            self.safety = SafetyLayer(safety if safety is not None else SafetyConfig(),
                                      self.period)
        cfg = self.safety.config
        self.fallback = fallback_for(controller) if cfg.nn_guard else None
        self._net = getattr(controller, "net", None)
        self.safety.set_position_hold_capable(_can_hold_position(controller))
        self._mon = DriveMonitor.for_amplifier(hardware.amplifier) if drive_monitor == "auto" \
            else drive_monitor
        self._bs = np.zeros(6)              # blend state [k0, n_b, T, q0]
        self._bs[2] = self.period
        self.recoveries: list = []
        self._recovering = self._blending = self._wd_pause = False
        self._rec_fresh = self._rec_wait = self._rearm_fail = 0
        self.telemetry = telemetry
        self.realtime = realtime
        self.timing = RingBuffer(int(timing_capacity), len(TIMING_COLUMNS))
        self._tm = np.zeros(len(TIMING_COLUMNS))
        self._nn_none = np.zeros(0, np.float32)
        self.ls = np.zeros(C.L_SIZE)
        self._now = clock.now               # bound once
        self._timer = time.perf_counter
        self._fs = getattr(hardware, "force_sensor", None)
        self._fstat_src = force_status_source(self._fs)     # F/T frame status (or None)
        self._stamped = cfg.max_sample_age is not None
        self.stopped_reason: str | None = None
        self.rt_report: dict | None = None
        self._stop_request = 0
        self._stop_lock = threading.Lock()
        self._running = False
        self._heartbeat = time.perf_counter()
        self.fast = bool(fast and ptr.AVAILABLE)
        self._reset_counters()
        if self.fast:
            self._build_table()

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

    def _build_table(self):
        """Addresses of every array the cycle kernels touch (kept alive by the table)."""
        from firmware_py.rt.ringpush import storage

        t = self._ptrs = ptr.AddressTable(C.P_SIZE)
        s, m, r = self.safety, self.meas, self.ref
        t.put(C.P_LS, self.ls, np.float64, (C.L_SIZE,))
        t.put_int(C.P_TABN, self._tab.shape[0])
        from firmware_py.safety import _ST_SIZE

        for slot, a, shape in ((C.P_MQ, m.q, (3,)), (C.P_MQD, m.qd, (3,)),
                               (C.P_MW, m.wrench, (6,)), (C.P_RQ, r.q, (3,)),
                               (C.P_RQD, r.qd, (3,)), (C.P_RQDD, r.qdd, (3,)), (C.P_RF, r.f, (3,)),
                               (C.P_LIM, s.lim, (5, 3)), (C.P_ST, s.st, (_ST_SIZE,)),
                               (C.P_EVB, s._evbuf, (s._evbuf.shape[0], 4)),
                               (C.P_TAU, self.tau, (3,)), (C.P_RAW, self.tau_raw, (3,)),
                               (C.P_TM, self._tm, (5,)),
                               (C.P_TIMB, self.timing._buf, (self.timing.capacity, 5)),
                               (C.P_TAB, self._tab, (self._tab.shape[0], 9))):
            t.put(slot, a, np.float64, shape)
        t.put(C.P_CNT, s.counts, np.int64)
        t.put_int(C.P_NCNT, s.counts.shape[0])
        t.put_int(C.P_EVCAP, s._evbuf.shape[0])
        t.put(C.P_EVC, s._evctr, np.int64)
        t.put_int(C.P_TIMCAP, self.timing.capacity)
        t.put(C.P_TIMIDX, self.timing._idx, np.int64)
        tel = self.telemetry
        if tel is not None:
            buf, ctr = storage(tel.ring)
            if buf.shape[1] != 34 + tel.n_nn:
                raise ValueError("telemetry record width does not match the record kernel")
            t.put(C.P_TELB, buf)
            t.put_int(C.P_TELCAP, buf.shape[0])
            t.put_int(C.P_TELW, buf.shape[1])
            t.put(C.P_TELC, ctr, np.int64)
            nn = self._net.ws.phi if self._net is not None else tel._nn
            if nn.shape[0] != tel.n_nn:
                raise ValueError(f"telemetry: {tel.n_nn} nn columns but the network has "
                                 f"{nn.shape[0]} outputs (use Telemetry.for_controller)")
            t.put(C.P_NN, nn, np.float32)
            t.put_int(C.P_NNN, nn.shape[0])
        rec = self.recorder
        if rec is not None:
            t.put(C.P_RECC, rec._cnt, np.int64)
            t.put_int(C.P_RECCAP, rec.t.shape[0])
            n = rec.t.shape[0]
            t.put(C.P_REC_T, rec.t, np.float64, (n,))
            for slot, a in ((C.P_REC_Q, rec.q), (C.P_REC_QD, rec.qd), (C.P_REC_QR, rec.q_d),
                            (C.P_REC_QDR, rec.qd_d), (C.P_REC_QDDR, rec.qdd_d),
                            (C.P_REC_TAU, rec.tau)):
                t.put(slot, a, np.float64, (n, 3))
        if self._net is not None:
            t.put(C.P_PHI, self._net.ws.phi, np.float32)
            t.put_int(C.P_PHIN, self._net.ws.phi.shape[0])
            t.put(C.P_TH, self._net.state.theta, np.float32)
            t.put_int(C.P_THN, self._net.state.theta.shape[0])
        self._addr = a0 = t.address
        # compiled entry points for exactly these argument types (ints and floats)
        self._k_pre = ptr.entry(C.pre, a0, 1, 1, 1.0, 1.0, 1)
        self._k_nn = ptr.entry(C.nn, a0)
        self._k_filt = ptr.entry(C.filt, a0)
        self._k_post = ptr.entry(C.post, a0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1)
        b = self._bptrs = ptr.AddressTable(6)
        b.put(0, self._tab, np.float64, (self._tab.shape[0], 9))
        b.put_int(1, self._tab.shape[0])
        for slot, a in ((2, self._bs), (3, r.q), (4, r.qd), (5, r.qdd)):
            b.put(slot, a)
        self._baddr = b.address
        self._k_blend = ptr.entry(_blend_ptr, self._baddr, 1.0)

    def _check_table(self):
        t, m, r = self._ptrs, self.meas, self.ref
        ok = (t.same(C.P_MQ, m.q) and t.same(C.P_MQD, m.qd) and t.same(C.P_MW, m.wrench)
              and t.same(C.P_RQ, r.q) and t.same(C.P_RQD, r.qd) and t.same(C.P_RQDD, r.qdd)
              and t.same(C.P_RF, r.f))
        if not ok:   # someone rebound an array: rebuild (start() time, not per cycle)
            self._build_table()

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

    def _reference(self, k):
        load_reference(self._tab, float(k), self.ref.q, self.ref.qd, self.ref.qdd)

    # -- stopping ----------------------------------------------------------------------------------
    def safe_stop(self, reason: str, code: int = 0):
        """Zero torque, then the brake request, through the drivers; the loop stops (or, for a
        REARMABLE code with ``SafetyConfig.resume``, waits for fresh data, re-arms and
        resumes: :meth:`_recovery_step`)."""
        with self._stop_lock:
            self.tau[:] = 0.0
            try:
                self.hw.amplifier.write(self.tau)
            finally:
                self.hw.amplifier.brake()
            if self.stopped_reason is None:
                self.stopped_reason = reason
                kf = float(self.ls[C.L_K])
                cfg = self.safety.config
                recover = bool(cfg.resume and code and Reason(int(code)) in REARMABLE
                               and not self._stop_request
                               and len(self.recoveries) < cfg.max_resumes)
                if code:
                    self.safety.mark(kf, int(code), -1.0)    # value -1: the stop itself
                    if not recover:       # recovering: the cycle's record counts it
                        self.safety.end_cycle(kf)
                log.error("safe stop at cycle %d: %s", self.k, reason)
                if recover:
                    self._recovering = True
                    self._rec_fresh = self._rec_wait = self._rearm_fail = 0
                    self.recoveries.append({"reason": Reason(int(code)).name,
                                            "stop_cycle": int(kf), "stop": reason,
                                            "resume_cycle": None, "waited_cycles": None,
                                            "blend_cycles": None, "recovered": False})

    def fault_stop(self, code, detail: str):
        """A stop detected outside the cycle's own checks (the HIL runner: emulator process
        gone): safe stop with reason ``code``; while recovering, it ends the recovery unless
        ``code`` is re-armable."""
        code = Reason(int(code))
        reason = f"{code.name}: {detail}"
        if self._recovering and code not in REARMABLE:
            self._give_up(reason)
            self.stopped_reason = reason
            self.safety.mark(float(self.ls[C.L_K]), int(code), -1.0)
            self.safety.end_cycle(float(self.ls[C.L_K]))
            log.error("safe stop at cycle %d: %s", self.k, reason)
        self.safe_stop(reason, code)

    @property
    def drive_monitor(self):
        """The :class:`~firmware_py.safety.DriveMonitor` polled each cycle (None: the amplifier
        driver reports no faults)."""
        return self._mon

    def emergency_stop(self, code=Reason.STOP_REQUESTED, value: float = 0.0):
        """From any thread: safe stop now and end the loop (watchdog, operator stop)."""
        code = Reason(int(code))
        self._stop_request = int(code)
        self._recovering = False
        detail = (f"no cycle completed for {value * 1e3:.1f} ms" if code == Reason.WATCHDOG_TIMEOUT
                  else "stop requested")
        self.safe_stop(f"{code.name}: {detail}", code)

    def request_stop(self):
        """Ask the loop to stop at its next cycle (safe stop, STOP_REQUESTED)."""
        self._stop_request = int(Reason.STOP_REQUESTED)

    def _stop_from_safety(self):
        self.safe_stop(self.safety.stop_reason(self.meas), self.safety.stop_code)

    def _requested_stop(self) -> bool:
        self._recovering = False
        if self.stopped_reason is None:
            code = Reason(self._stop_request)
            self.safe_stop(f"{code.name}: stop requested", code)
        return False

    def _stopped_cycle(self, now, w0, w1, seq) -> bool:
        """End of a cycle that stopped: recorded and paced like any other when the executive
        will try to recover (telemetry stays complete), else the loop ends here."""
        if not self._recovering:
            return False
        w = self._timer()
        self._post(now, w0, w1, w, w, seq)
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    def _drive_stop(self, code, now, w0, seq) -> bool:
        self.safe_stop(f"{Reason(code).name}: {self._mon.detail()}", code)
        return self._stopped_cycle(now, w0, w0, seq)

    # -- recovery ----------------------------------------------------------------------------------
    @property
    def recovering(self) -> bool:
        """Stopped, waiting for fresh data to re-arm (the drives are braked, torque 0)."""
        return self._recovering

    def _recovery_step(self) -> bool:
        """One cycle while stopped: read, check (counted as usual), zero torque, record. After
        ``resume_fresh_cycles`` consecutive cycles whose data pass every input check the drives
        are re-armed and the run resumes; after ``resume_wait_cycles`` it gives up."""
        cfg = self.safety.config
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
        action = self._pre(seq, fseq, age, now, fstat)
        w1 = self._timer()
        ok = action != HOLD and action != STOP     # fresh (never seen before) and plausible
        self._rec_fresh = self._rec_fresh + 1 if ok else 0
        self._rec_wait += 1
        self.tau[:] = 0.0
        hw.amplifier.write(self.tau)        # braked: zero torque, the drives hold
        w3 = self._timer()
        self._post(now, w0, w1, w3, w3, seq)
        if self._rec_fresh >= cfg.resume_fresh_cycles:
            self._rearm_and_resume()
        elif self._rec_wait >= cfg.resume_wait_cycles:
            self._give_up(f"no {cfg.resume_fresh_cycles} consecutive valid samples within "
                          f"{cfg.resume_wait_cycles} cycles")
            return False
        if self._stop_request:
            return self._requested_stop()
        if not self._recovering and self.stopped_reason is not None:
            return False
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    def _give_up(self, why: str) -> None:
        self._recovering = False
        if self.recoveries:
            self.recoveries[-1]["gave_up"] = why
        log.error("not re-armed after %s: %s", self.stopped_reason, why)

    def _rearm_and_resume(self) -> None:
        """Re-arm the drives (bounded: the driver's enable timeout; the watchdog thread is
        paused meanwhile, the drives are braked), re-initialise the controller (delay lines,
        momentum; NN weights kept), blend from the arm's position back onto the trajectory."""
        cfg = self.safety.config
        self._wd_pause = True
        try:
            self.hw.amplifier.enable()
        except Exception as exc:  # noqa: BLE001 - a drive that does not re-arm: stay stopped
            self._rearm_fail += 1
            self._rec_fresh = 0
            log.error("re-arm failed (%d): %s: %s", self._rearm_fail, type(exc).__name__, exc)
            if self._rearm_fail >= 3:
                self._give_up(f"enable() failed 3 times ({type(exc).__name__}: {exc})")
            return
        finally:
            self._heartbeat = self._timer()
            self._wd_pause = False
        if self._mon is not None:
            self._mon.rearmed()
        k = float(self.ls[C.L_K])
        nb = int(round(cfg.resume_blend_s / self.period))
        bs = self._bs
        bs[0], bs[1] = k, max(1, nb)
        bs[3:6] = self.meas.q
        self._blending = nb > 0
        self._reference(k)
        if self._blending:
            self._blend(k)
        self._reinit_controller()
        self.safety.clear_episode()
        self.ls[C.L_WDC] = 0.0
        rec = self.recoveries[-1]
        waited = int(k) - rec["stop_cycle"]
        rec.update(resume_cycle=int(k), waited_cycles=waited, blend_cycles=nb, recovered=True)
        self.safety.mark(k, int(Reason.RESUMED), float(waited), float(nb))
        log.warning("cycle %d: re-armed after %s (%d cycles stopped); blending back onto the "
                    "trajectory over %d cycles", int(k), rec["reason"], waited, nb)
        self.stopped_reason = None
        self._recovering = False

    def _blend(self, kf) -> int:
        if self.fast:
            return self._k_blend(self._baddr, float(kf))
        return blend_reference(self._tab, float(kf), self._bs, self.ref.q, self.ref.qd,
                               self.ref.qdd)

    def _reinit_controller(self) -> None:
        # delay lines, momentum, memory start from now; what it learned stays (and a force
        # controller's reset also leaves position hold)
        self.active.restart(self.meas, self.ref)

    def _position_hold(self, action) -> None:
        """Force data bad beyond stale_hold (enter) / fresh again (leave): rare, may allocate."""
        c = self.active
        if action == 3:
            why = Reason(int(self.safety.st[_FCODE])).name
            c.enter_position_hold(why)
            log.warning("cycle %d: %s: force control degraded to position hold", self.k, why)
        else:
            c.leave_position_hold()
            log.warning("cycle %d: force data fresh again: force control resumed", self.k)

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
        if self.fast:
            self._check_table()
        self.meas.seq = self.hw.encoder.read(self.meas.q, self.meas.qd)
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

    def step(self) -> bool:
        """One cycle; False once the loop has stopped (then the drivers are not touched)."""
        if self._stop_request:
            return self._requested_stop()
        if self.stopped_reason is not None:
            return self._recovery_step() if self._recovering else False
        if not self.fast:
            return self._step_ref()
        now = self._now()
        timer = self._timer
        w0 = timer()
        self._heartbeat = w0
        meas, hw, addr = self.meas, self.hw, self._addr
        # -- read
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
        action = self._k_pre(addr, seq, fseq, age, now, fstat)   # reference row, input checks
        if self._blending and not self._k_blend(self._baddr, self.ls.item(C.L_K)):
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
            self.active.update(ls.item(C.L_TNOW), ls.item(C.L_DT), meas, self.ref, self.tau_raw)
            if self._nn_armed and self._k_nn(addr):
                self._fall_back()
            if self._k_filt(addr):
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
        hw.amplifier.write(self.tau)
        w3 = timer()
        # -- account, record, pace
        if self._k_post(addr, now, self._now(), w0, w1, w2, w3, seq):
            return self._watchdog_stop()
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    def _pre(self, seq, fseq, age, now, fstat=0) -> int:
        """Reference row, latency, input checks (either path)."""
        if self.fast:
            return self._k_pre(self._addr, seq, fseq, age, now, fstat)
        return self._pre_ref(seq, fseq, age, now, fstat)

    def _post(self, now, w0, w1, w2, w3, seq) -> bool:
        """Last command, skip-ahead, watchdog, counts, timing, telemetry, recorder, next
        deadline (either path); True: watchdog stop due."""
        if self.fast:
            return bool(self._k_post(self._addr, now, self._now(), w0, w1, w2, w3, seq))
        return self._post_ref(now, w0, w1, w2, w3, seq)

    def _pre_ref(self, seq, fseq, age, now, fstat=0) -> int:
        ls = self.ls
        kf = ls.item(C.L_K)
        ls[C.L_TNOW] = kf * self.period
        lat = now - ls.item(C.L_DL)
        ls[C.L_LAT] = lat
        if lat > ls.item(C.L_LATMAX):
            ls[C.L_LATMAX] = lat
        load_reference(self._tab, kf, self.ref.q, self.ref.qd, self.ref.qdd)
        return self.safety.check_inputs(kf, seq, self.meas, age, fseq, fstat)

    def _step_ref(self) -> bool:
        """The same cycle with the array kernels called from Python (reference path)."""
        now = self._now()
        timer = self._timer
        w0 = timer()
        self._heartbeat = w0
        meas, ref, hw, safety, ls = self.meas, self.ref, self.hw, self.safety, self.ls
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
        action = self._pre_ref(seq, fseq, age, now, fstat)
        kf = ls.item(C.L_K)
        if self._blending and not blend_reference(self._tab, kf, self._bs, ref.q, ref.qd,
                                                  ref.qdd):
            self._blending = False
        if self._mon is not None:
            code = self._mon.poll()
            if code:
                return self._drive_stop(code, now, w0, seq)
        w1 = timer()
        if action == 0 or action > 2:
            if action > 2:
                self._position_hold(action)
            self.active.update(ls.item(C.L_TNOW), ls.item(C.L_DT), meas, ref, self.tau_raw)
            if self._nn_armed and safety.check_nn(kf, self._net):
                self._fall_back()
            if not safety.filter(self.tau_raw, self.tau, meas.q, ref.q):
                self._stop_from_safety()
                return self._stopped_cycle(now, w0, w1, seq)
        elif action == 2:
            self._stop_from_safety()
            return self._stopped_cycle(now, w0, w1, seq)
        w2 = timer()
        if self._stop_request:
            return self._requested_stop()
        hw.amplifier.write(self.tau)
        w3 = timer()
        if self._post_ref(now, w0, w1, w2, w3, seq):
            return self._watchdog_stop()
        self.clock.sleep_until(ls.item(C.L_DL))
        return True

    def _post_ref(self, now, w0, w1, w2, w3, seq) -> bool:
        meas, ref, safety, ls = self.meas, self.ref, self.safety, self.ls
        kf = ls.item(C.L_K)
        T = self.period
        t = ls.item(C.L_TNOW)
        lat = ls.item(C.L_LAT)
        end = self._now()
        st, evb, evc = safety.st, safety._evbuf, safety._evctr
        sent_kernel(st, self.tau)
        work = end - now
        nk = kf + 1.0
        nd = self.t0 + nk * T
        missed = C.overrun(end, nd, T)
        if missed > 0.0:
            nk += missed
            nd = self.t0 + nk * T
            ls[C.L_MISSED] = ls.item(C.L_MISSED) + missed
            ls[C.L_OVR] = ls.item(C.L_OVR) + 1.0
            mark_kernel(st, evb, evc, kf, 11, missed, work * 1e6)
        if work > ls.item(C.L_BUDGET):
            ls[C.L_WDC] = ls.item(C.L_WDC) + 1.0
            mark_kernel(st, evb, evc, kf, 12, work * 1e6, ls.item(C.L_BUDGET) * 1e6)
        else:
            ls[C.L_WDC] = 0.0
        flags = end_cycle_kernel(st, safety.counts, evb, evc, kf)
        tm = self._tm
        tm[0] = (w1 - w0) * 1e6
        tm[1] = (w2 - w1) * 1e6
        tm[2] = (w3 - w2) * 1e6
        tm[3] = (w3 - w0) * 1e6
        tm[4] = lat * 1e6
        self.timing.push(tm)
        if self.telemetry is not None:
            self.telemetry.record(t, kf, meas, ref, self.tau, self.tau_raw,
                                  None if self._net is None else self._net.ws.phi, tm, missed,
                                  flags, seq)
        if self.recorder is not None:
            self.recorder.push(t, meas, ref, self.tau)
        ls[C.L_K] = nk
        ls[C.L_DT] = (nk - kf) * T
        ls[C.L_DL] = nd
        ls[C.L_CYC] = ls.item(C.L_CYC) + 1.0
        ls[C.L_FLAGS] = flags
        ls[C.L_MISS_LAST] = missed
        return ls.item(C.L_WDC) >= ls.item(C.L_WDLIM)

    def _watchdog_stop(self) -> bool:
        """The cycle was already recorded: a recovering stop only paces to the next deadline."""
        ls = self.ls
        self.safe_stop(f"WATCHDOG_CYCLE: {ls[C.L_WDLIM]:.0f} consecutive cycles over the "
                       f"{ls[C.L_BUDGET] * 1e6:.0f} us budget", Reason.WATCHDOG_CYCLE)
        if not self._recovering:
            return False
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    def _fall_back(self):
        """NN divergence: the base controller takes over from this cycle on (rare: may allocate)."""
        self._nn_armed = False
        fb, ls = self.fallback, self.ls
        fb.reset(self.meas, self.ref)
        fb.update(ls.item(C.L_TNOW), ls.item(C.L_DT), self.meas, self.ref, self.tau_raw)
        self.active = fb
        self.safety.set_position_hold_capable(_can_hold_position(fb))
        self.safety.fallback_reason = (f"NN_DIVERGED at cycle {self.k}: "
                                       f"dropped to the {fb.name} base controller")

    def warmup(self, cycles: int = 3) -> None:
        """Compile (or load from cache) every kernel a cycle calls, on copies, without driver
        I/O: the first real cycle then runs at speed."""
        T = self.period
        m, r = Measurement(), Reference()
        m.q[:], m.qd[:] = self.meas.q, self.meas.qd
        load_reference(self._tab, 0.0, r.q, r.qd, r.qdd)
        tau, out = np.zeros(3), np.zeros(3)
        for c in (self.controller, self.fallback):    # bind the fused steps (no I/O): the
            fast = getattr(c, "_fast", None)          # fallback's too, so taking over after an
            if fast is not None and hasattr(fast, "prepare"):   # NN divergence allocates nothing
                fast.prepare(self.meas, self.ref, self.tau_raw)
        for c in (self.controller, self.fallback):
            if c is None:
                continue
            try:
                cc = copy.deepcopy(c)
            except Exception as e:    # a controller that cannot be copied compiles on cycle 1
                log.warning("warm-up skipped for %s: %s", getattr(c, "name", c), e)
                continue
            _readonly_like(c, cc)
            cc.reset(m, r)
            for i in range(cycles):
                cc.update(i * T, T, m, r, tau)
        bq, bqd, bqdd, bs = np.zeros(3), np.zeros(3), np.zeros(3), np.array([0.0, 2.0, T, 0, 0, 0])
        blend_reference(self._tab, 1.0, bs, bq, bqd, bqdd)     # the re-arm path, compiled now
        s = SafetyLayer(self.safety.config, T, 4)              # and the stop's own calls
        s.mark(0.0, 11, -1.0)
        s.end_cycle(0.0)
        if not self.fast:
            s = SafetyLayer(self.safety.config, T, 4)
            s.check_inputs(0.0, 1, m, -1.0, -2 if self._fs is None else 1, 0)
            if self._net is not None:
                s.check_nn(0.0, self._net)
            s.filter(tau, out, m.q, r.q)
            s.sent(out)
            s.mark(0.0, 11, 0.0, 0.0)
            s.end_cycle(0.0)
            RingBuffer(2, len(TIMING_COLUMNS)).push(self._tm)
            if self.telemetry is not None:
                from firmware_py.telemetry import Telemetry

                Telemetry(self.telemetry.n_nn, 2).record(
                    0.0, 0.0, m, r, out, tau, None if self._net is None else self._net.ws.phi,
                    self._tm, 0.0, 0.0, 1)
            if self.recorder is not None:
                Recorder(1).push(0.0, m, r, tau)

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

    # -- report (non-real-time) ---------------------------------------------------------------------
    def timing_table(self) -> np.ndarray:
        """(n, 5) array of the last cycles' [read, update, write, cycle, latency] in us,
        oldest first."""
        n = min(len(self.timing), self.cycles)
        out = np.zeros(n * len(TIMING_COLUMNS))
        if n:
            self.timing.history(out)
        return out.reshape(n, len(TIMING_COLUMNS))[::-1]

    def summary(self) -> dict:
        """Non-real-time report of the run: cycles, missed deadlines, latency and phase
        percentiles (us), loop thread CPU %, safety counts, telemetry drops, real-time setup."""
        tt = self.timing_table()

        def pct(a):
            if a.size == 0:
                return {}
            return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                    "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}
        wall = getattr(self, "_wall_t1", 0.0) - getattr(self, "_wall_t0", 0.0)
        cpu = getattr(self, "_thread_t1", 0.0) - getattr(self, "_thread_t0", 0.0)
        pcpu = getattr(self, "_proc_t1", 0.0) - getattr(self, "_proc_t0", 0.0)
        lat = pct(tt[:, 4]) if tt.size else {}
        if lat:
            lat["max"] = max(lat["max"], float(self.ls[C.L_LATMAX]) * 1e6)
        out = {
            "period_s": self.period,
            "cycles": self.cycles,
            "next_cycle": self.k,
            "missed": self.missed,
            "overruns": int(self.ls[C.L_OVR]),
            "latency_us": lat,
            "phase_us": {name[:-3]: pct(tt[:, i]) for i, name in enumerate(TIMING_COLUMNS[:4])},
            "timing_window": int(tt.shape[0]),
            "loop_cpu_pct": 100.0 * cpu / wall if wall > 0 else None,
            "process_cpu_pct": 100.0 * pcpu / wall if wall > 0 else None,
            "safety": self.safety.summary(),
            "controller": getattr(self.active, "name", type(self.active).__name__),
            "stopped_reason": self.stopped_reason,
            "recoveries": [dict(r) for r in self.recoveries],
            "path": "fast" if self.fast else "reference",
        }
        if self.telemetry is not None:
            out["telemetry"] = {"pushed": self.telemetry.pushed, "dropped": self.telemetry.dropped}
        if self.rt_report is not None:
            out["realtime"] = self.rt_report
        return out
