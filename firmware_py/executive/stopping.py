"""Stopping and recovering: safe stop, operator and watchdog stops, re-arm and resume.

:class:`Stopping` is the part of :class:`~firmware_py.executive.Executive` that ends or pauses
the motion: the safe stop (zero torque, brake), the stop reactions of the cycle (safety,
drive monitor, transport errors, watchdog, stop request), and with ``SafetyConfig.resume`` the recovery of a
REARMABLE stop: cycles that read and check but command zero torque until the data are fresh
again, then re-arm, re-initialise the controller and blend back onto the trajectory.
"""
from __future__ import annotations

import logging

import firmware_py.executive.cycle as C
from firmware_py.safety import HOLD, REARMABLE, STOP, Reason

log = logging.getLogger("firmware_py.executive")


class Stopping:
    """Mixin of :class:`~firmware_py.executive.Executive` (uses its state; see loop.py)."""

    # -- stops -------------------------------------------------------------------------------------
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
        self._path.post(now, w0, w1, w, w, seq)
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

    def _drive_stop(self, code, now, w0, seq) -> bool:
        self.safe_stop(f"{Reason(code).name}: {self._mon.detail()}", code)
        return self._stopped_cycle(now, w0, w0, seq)

    def _bus_error_stop(self, now, w0, seq) -> bool:
        """The encoder's transport failed in this cycle's read (its ``bus_errors`` moved): safe
        stop BUS_ERROR at once, not re-armed (the parser's output is in doubt: reconnect and
        restart); while recovering from another stop, the recovery ends here."""
        src = self._be_src
        n = src.bus_errors - self._be0
        self._be0 = src.bus_errors
        last = getattr(src, "last_bus_error", None)
        self.fault_stop(Reason.BUS_ERROR, f"{n} transport error(s) in the read of cycle "
                        f"{self.k}" + (f" (first since the bus opened: {last})" if last else ""))
        return self._stopped_cycle(now, w0, w0, seq)

    def _watchdog_stop(self) -> bool:
        """The cycle was already recorded: a recovering stop only paces to the next deadline."""
        ls = self.ls
        self.safe_stop(f"WATCHDOG_CYCLE: {ls[C.L_WDLIM]:.0f} consecutive cycles over the "
                       f"{ls[C.L_BUDGET] * 1e6:.0f} us budget", Reason.WATCHDOG_CYCLE)
        if not self._recovering:
            return False
        self.clock.sleep_until(self.ls.item(C.L_DL))
        return True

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
        action = self._read()
        now, w0, seq = self._c_now, self._c_w0, self._c_seq
        be = self._be_src
        if be is not None and be.bus_errors != self._be0:
            return self._bus_error_stop(now, w0, seq)
        w1 = self._timer()
        ok = action != HOLD and action != STOP
        self._rec_fresh = self._rec_fresh + 1 if ok else 0
        self._rec_wait += 1
        self.tau[:] = 0.0
        self.hw.amplifier.write(self.tau)        # braked: zero torque, the drives hold
        w3 = self._timer()
        self._path.post(now, w0, w1, w3, w3, seq)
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
        bs[3:] = self.meas.q
        self._blending = nb > 0
        self._reference(k)
        if self._blending:
            self._path.blend(k)
        # delay lines, momentum, memory start from now; what it learned stays (and a force
        # controller's reset also leaves position hold)
        self.active.restart(self.meas, self.ref)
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
