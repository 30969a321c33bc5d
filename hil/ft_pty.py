"""The emulated 6-axis force/torque sensor, streaming the serial protocol over a pseudo-terminal.

Protocol: :mod:`drivers.ft_protocol` (docs/protocols.md section 3). The sensor streams data
frames from power-up at ``rate_hz`` (default 1000 Hz at 921 600 baud), obeys START/STOP,
TARE (averages n samples, status bit 2 meanwhile, then subtracts them, bit 3), CLEAR_TARE,
SET_RATE (rejected with status bit 6 above ``max_rate_hz(baud)``) and SET_BAUD.

The measured wrench is what the emulator hands in (the contact force, zero in free space) plus
the seeded bias and white noise of :class:`hil.imperfections.Imperfections`, in counts of the
default :class:`~drivers.ft_protocol.FtCalibration` (1e6 counts per N and per N m).

A pty has no real baud rate, so the sensor checks the one the host configured on the tty
(termios, visible through the slave fd the sensor keeps open): if it differs from the sensor's
baud, the host receives what a UART would make of it (garbage bytes, no valid frame) and the
sensor ignores what the host sends. Output goes through a bounded non-blocking queue; when the
host does not read, frames are dropped and the next one carries STATUS_OVERRUN.

Timing: in real time the sensor free-runs on the wall clock. In lockstep the emulator calls
:meth:`sample` once per SYNC of the run (deterministic: one frame per control period, sampled
with the plant, flagged STATUS_SYNC_SAMPLE); from the first such SYNC until the session ends
(:meth:`free_run`, the master disconnected) the sensor sends nothing else, however long the
master takes between SYNCs. Before that it free-runs, so opening and taring work.

Noise: SYNC samples draw from their own seeded stream, and each TARE restarts the stream of the
free-running samples, so neither depends on how many frames were sent while the host was busy
(wall-clock time): a lockstep run is the same bits every time.
"""
from __future__ import annotations

import os

import numpy as np

from drivers import ft_protocol as ftp
from hil.ptys import NonBlockingWriter, open_raw_pty, read_available, tty_baud


class FtSensorPty:
    faults = None       # hil.faults.EmulatorFaults (fault injection hooks), None: no faults

    def __init__(self, *, rate_hz: int = 1000, baud: int = 921_600, bias=(0.0,) * 6,
                 noise=(0.0,) * 6, seed: int = 0, corrupt_probability: float = 0.0):
        ftp.check_stream_config(rate_hz, baud)
        self.master, self.slave, self.path = open_raw_pty()
        self.out = NonBlockingWriter(self.master, limit=64 * ftp.FRAME_LEN)
        self.rate_hz = rate_hz
        self.baud = baud
        self.bias = np.array(bias, float)
        self.noise = np.array(noise, float)
        self.seed = seed
        self.rng = np.random.default_rng(None if seed is None else seed + 7919)   # free-running
        self.rng_sync = np.random.default_rng(None if seed is None else [seed, 7919, 1])
        self.tares = 0
        self.cal = ftp.FtCalibration()
        self.parser = ftp.CommandParser()
        self.streaming = True
        self.seq = 0
        self.status_sticky = 0          # STATUS_COMMAND_ERROR until the next valid command
        self.overrun = False
        self.tare_target = 0
        self.tare_acc = np.zeros(6)
        self.tare_n = 0
        self.tare_bias = np.zeros(6)
        self.tare_active = False
        self.wrench = np.zeros(6)       # the true wrench, written by the emulator
        self.corrupt_probability = float(corrupt_probability)
        self._next_free = 0.0
        self.triggered = False          # lockstep run under way: sampled on SYNCs only
        self._frame = bytearray(ftp.FRAME_LEN)
        self._meas = np.zeros(6)
        self.frames_sent = 0
        self.frames_dropped = 0
        self.commands = 0
        self.garbled = False

    # ------------------------------------------------------------------------------ host side
    def fileno(self) -> int:
        return self.master

    def host_baud_matches(self) -> bool:
        b = tty_baud(self.slave)
        return b is None or b == self.baud

    def handle_read(self) -> None:
        data = read_available(self.master)
        if not data:
            return
        if not self.host_baud_matches():
            return  # framing garbage at the sensor's UART: nothing decodes
        for cmd in self.parser.feed(data):
            self._apply(cmd)

    def _apply(self, cmd: ftp.FtCommand) -> None:
        self.commands += 1
        c = cmd.command
        self.status_sticky = 0
        if c == ftp.CommandId.START_STREAM:
            self.streaming = True
        elif c == ftp.CommandId.STOP_STREAM:
            self.streaming = False
        elif c == ftp.CommandId.TARE:
            self.tare_target, self.tare_n = cmd.value, 0
            self.tare_acc[:] = 0.0
            if not self.triggered:      # the bias must not depend on when the command came
                self.tares += 1
                self.rng = np.random.default_rng(
                    None if self.seed is None else [self.seed, 7919, 2, self.tares])
        elif c == ftp.CommandId.CLEAR_TARE:
            self.tare_bias[:] = 0.0
            self.tare_active = False
            self.tare_target = 0
        elif c == ftp.CommandId.SET_RATE:
            if cmd.value > ftp.max_rate_hz(self.baud):
                self.status_sticky = ftp.STATUS_COMMAND_ERROR
            else:
                self.rate_hz = cmd.value
        elif c == ftp.CommandId.SET_BAUD:
            self.baud = cmd.value
            if ftp.max_rate_hz(self.baud) < self.rate_hz:
                self.rate_hz = max(1, ftp.max_rate_hz(self.baud))

    def handle_write(self) -> None:
        self.out.flush()

    @property
    def wants_write(self) -> bool:
        return self.out.pending

    # ---------------------------------------------------------------------------- sampling
    def sample(self, now: float, lockstep: bool = False) -> None:
        """Take one sample of ``self.wrench`` and send a frame (if streaming); ``lockstep``: the
        sample of a SYNC (from now on the only ones, until :meth:`free_run`)."""
        rng = self.rng
        if lockstep:
            self.triggered = True
            rng = self.rng_sync
        m = self._meas
        np.add(self.wrench, self.bias, out=m)
        if self.noise.any():
            m += self.noise * rng.standard_normal(6)
        status = 0
        if self.tare_target:
            self.tare_acc += m
            self.tare_n += 1
            status |= ftp.STATUS_TARE_IN_PROGRESS
            if self.tare_n >= self.tare_target:
                self.tare_bias[:] = self.tare_acc / self.tare_n
                self.tare_active = True
                self.tare_target = 0
        if self.tare_active:
            m -= self.tare_bias
            status |= ftp.STATUS_TARE_ACTIVE
        self.seq = (self.seq + 1) & 0xFFFF
        if not self.streaming:
            return
        status |= self.status_sticky
        if lockstep:
            status |= ftp.STATUS_SYNC_SAMPLE
        if self.overrun:
            status |= ftp.STATUS_OVERRUN
        counts = self.cal.to_counts(m)
        if ftp.encode_frame(self._frame, self.seq, counts, status):
            ftp.encode_frame(self._frame, self.seq, counts, status | ftp.STATUS_SATURATED)
        data = self._frame
        if not self.host_baud_matches():
            data = bytes(rng.integers(0, 256, ftp.FRAME_LEN, dtype=np.uint8))
            self.garbled = True
        elif self.corrupt_probability and rng.random() < self.corrupt_probability:
            data = bytearray(data)
            i = int(rng.integers(0, ftp.FRAME_LEN))
            data[i] ^= 1 << int(rng.integers(0, 8))
        if self.faults is not None:
            data = self.faults.ft_data(data)
        if self.out.write(data):
            self.frames_sent += 1
            self.overrun = False
        else:
            self.frames_dropped += 1
            self.overrun = True

    def poll(self, now: float) -> float:
        """Free-running sampling on the wall clock (not once a lockstep run has started: then
        SYNC-driven only); returns the next due time."""
        if self.triggered:
            return now + 0.05
        period = 1.0 / self.rate_hz
        if self._next_free <= now:
            if now - self._next_free > 0.1:
                self._next_free = now
            self.sample(now)
            self._next_free += period
        return self._next_free

    def free_run(self) -> None:
        """A new session (the master connected or left): back to free-running."""
        self.triggered = False

    def stats(self) -> dict:
        return {"path": self.path, "rate_hz": self.rate_hz, "baud": self.baud,
                "frames_sent": self.frames_sent, "frames_dropped": self.frames_dropped,
                "sync_sampled": self.triggered,
                "commands": self.commands, "tare_active": self.tare_active,
                "host_baud": tty_baud(self.slave), "garbled": self.garbled}

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
