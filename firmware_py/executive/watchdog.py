"""The watchdog thread: stops the robot when the loop stops completing cycles."""
from __future__ import annotations

import threading
import time

from firmware_py.rt.realtime import set_fifo
from firmware_py.safety import Reason


class Watchdog(threading.Thread):
    """Stops the robot when the loop has not completed a cycle for ``timeout`` s (wall clock).

    It runs above the loop's real-time priority when it may, checks every timeout / 4, and on
    expiry calls :meth:`Executive.emergency_stop` from its own thread (zero torque + brake
    through the amplifier driver); the loop then ends at its next opportunity.
    """

    def __init__(self, executive, timeout: float, priority: int | None = None):
        super().__init__(name="executive-watchdog", daemon=True)
        self.ex = executive
        self.timeout = float(timeout)
        self.priority = priority
        self._stop_ev = threading.Event()
        self.fired = False

    def run(self):
        if self.priority is not None:
            set_fifo(self.priority)       # refused: it still runs, at the creator's policy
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
