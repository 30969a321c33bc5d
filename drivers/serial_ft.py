"""The serial 6-axis force/torque sensor over pyserial (protocol: :mod:`drivers.ft_protocol`).

``SerialForceSensor(port, baud=921600, rate_hz=1000)`` opens the port non-blocking
(``timeout=0``), sends SET_RATE and START_STREAM, and waits (bounded) for the first CRC-valid
frame: a port that does not exist, a baud/rate pair the link cannot carry, or a sensor at a
different baud (nothing decodes) are :class:`~firmware_py.errors.ConfigError` naming ``port``,
``rate_hz`` or ``baud``. ``read(wrench_out)`` never blocks (unless ``read_timeout`` > 0 asks it to
wait, bounded, for a frame newer than the last one returned): it takes whatever bytes have
arrived, feeds the resynchronising :class:`~drivers.ft_protocol.FrameParser` and reports the
newest frame (sequence = the frame's own 16-bit sequence number, -1 before the first: the
safety layer's FORCE_STALE check sees a stopped or repeating sensor); in lockstep HIL
(:meth:`follow_sync`) the frame sampled at the SYNC the encoder data comes from. ``tare()`` asks
the sensor for its bias (blocking up to a timeout: a set-up step, not a loop call);
``set_rate`` / ``set_baud`` reconfigure it (``set_baud`` reopens the port at the new speed).

Lockstep (``follow_sync(sync_count)``, armed just before the drives are enabled): the emulated
sensor then sends exactly one frame per SYNC, flagged STATUS_SYNC_SAMPLE, and its frame counter
advances by one per SYNC. The first flagged frame is the sample of the SYNC of the first read
(the one that showed the drives enabled); the frame of the SYNC ``sync_count()`` counts now has
the sequence ``seq0 + (sync_count() - sync0)``. ``read`` waits for that frame (bounded by
``read_timeout``): frames of earlier SYNCs that arrive late are skipped (``late_frames``); if
it does not come, or the sensor repeats the last frame, the read is stale (``stale_reads``: the
previous values and sequence, which the safety layer's FORCE_STALE check sees), never a block.
A frame newer than expected, or only older ones in 3 reads in a row (SYNCs the sensor never
saw), re-anchors the count (``resyncs``). Real time: unchanged, the sensor free-runs and the
newest frame is used.
"""
from __future__ import annotations

import os
import time


from drivers import ft_protocol as ftp
from drivers.base import ForceSensor, register
from firmware_py.errors import ConfigError, check_positive


@register("force_sensor", "serial")
class SerialForceSensor(ForceSensor):
    def __init__(self, port: str, baud: int = 921_600, rate_hz: int = 1000, *,
                 calibration: ftp.FtCalibration | None = None, open_timeout: float = 0.5,
                 start: bool = True, serial_factory=None, read_timeout: float = 0.0):
        ftp.check_stream_config(rate_hz, baud)
        if not port or not (os.path.exists(port) or "://" in str(port)):
            raise ConfigError("port", port, "an existing serial device of the F/T sensor "
                              "(e.g. /dev/ttyUSB0 or the emulator's /dev/pts/N)")
        self.port_name = port
        self.baud = baud
        self.rate_hz = rate_hz
        self.calibration = calibration or ftp.FtCalibration()
        self.open_timeout = check_positive("open_timeout", open_timeout)
        self.read_timeout = check_positive("read_timeout", read_timeout, allow_zero=True)
        self._returned = 0
        self._factory = serial_factory
        self.parser = ftp.FrameParser()
        self.latest: ftp.FtFrame | None = None
        self.frames = 0
        self.status = 0
        self._frames_buf: list = []
        self._cmd = bytearray(ftp.CMD_MAX_LEN)
        self._si = [0.0] * 6
        self.stale_reads = 0            # reads without a frame for them (returned the last one)
        self.late_frames = 0            # lockstep: frames of an earlier SYNC, skipped
        self.resyncs = 0                # lockstep: the SYNC -> frame anchor moved
        self._sync_count = None         # lockstep: SYNCs sent so far (None: free-running)
        self.ser = self._open(baud)
        if start:
            try:
                self._command(ftp.CommandId.SET_RATE, rate_hz)
                self._command(ftp.CommandId.START_STREAM)
                if self.wait_frame(self.open_timeout) is None:
                    raise ConfigError("baud", baud, f"the sensor's baud rate: no valid frame on {port} "
                                      f"within {self.open_timeout:g} s (check baud, cable, power)")
            except BaseException:
                self.close()
                raise

    def _open(self, baud):
        import serial

        factory = self._factory or serial.Serial
        try:
            ser = factory(self.port_name, baudrate=baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise ConfigError("port", self.port_name, f"a serial device that opens ({exc})") from None
        try:
            ser.reset_input_buffer()
        except Exception:  # noqa: BLE001 - some URL handlers do not support it
            pass
        return ser

    # ------------------------------------------------------------------------------- commands
    def _command(self, command, value=None) -> None:
        n = ftp.encode_command(self._cmd, command, value)
        try:
            self.ser.write(bytes(self._cmd[:n]))
        except Exception as exc:  # noqa: BLE001 - pyserial raises SerialTimeoutException etc.
            raise ConfigError("port", self.port_name, f"a writable serial device ({exc})") from None

    def _poll(self) -> int:
        """Read what is there; returns the number of new frames."""
        if self.ser is None:
            return 0
        try:
            n = self.ser.in_waiting
            data = self.ser.read(n) if n else b""
        except OSError:
            return 0
        if not data:
            return 0
        out = self._frames_buf
        out.clear()
        self.parser.feed(data, out)
        if out:
            self.latest = out[-1]
            self.status = self.latest.status
            self.frames += len(out)
        return len(out)

    def wait_frame(self, timeout: float):
        """Block (up to ``timeout``) until a new frame arrives; returns it or None."""
        t_end = time.monotonic() + timeout
        while True:
            if self._poll():
                return self.latest
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.0005)

    def read(self, wrench_out) -> int:
        """The newest frame; with ``read_timeout`` > 0, wait that long at most for a frame newer
        than the one returned last. After :meth:`follow_sync`: the frame of the current SYNC."""
        if self._sync_count is not None:
            return self._read_sync(wrench_out)
        self._poll()
        if self.read_timeout and self.frames == self._returned:
            if self.wait_frame(self.read_timeout) is None:
                self.stale_reads += 1
        if self.latest is None:
            return -1
        self._returned = self.frames
        self.calibration.to_si(self.latest.counts, self._si)
        wrench_out[:] = self._si
        # the sensor's own frame counter (uint16, wraps): a sensor that repeats a frame, or
        # stops, shows as an unchanged sequence (a count of frames received would not)
        return self.latest.seq

    # ------------------------------------------------------------------------------ lockstep
    def follow_sync(self, sync_count) -> None:
        """From now on read the frame sampled at the SYNC ``sync_count()`` (an int: SYNCs the
        master sent) last counted. Call it just before the drives are enabled: it drops what
        has arrived so far (free-running frames), so the first SYNC's frame finds room."""
        for _ in range(1000):           # bounded: a sensor streams while we drain
            if not self._poll():
                break
        self._sync_count = sync_count
        self._sync0 = None              # sync_count() at the first read
        self._seq0 = None               # the sequence of that SYNC's frame
        self._prev_seq = self.parser.last_seq
        self._used_sync = None          # sync_count() of the frame in _si
        self._used_seq = -1
        self._late_streak = 0

    def _anchor(self, seq: int, n: int) -> None:
        """The frame ``seq`` is the one of SYNC count ``n``."""
        self._seq0 = (seq - (n - self._sync0)) & 0xFFFF

    def _read_sync(self, wrench_out) -> int:
        n = self._sync_count()
        if self._sync0 is None:
            self._sync0 = n
        if n != self._used_sync:        # a new SYNC: its frame (the same SYNC: the same frame)
            self._take_sync_frame(n)
            self._used_sync = n
        if self._used_seq >= 0:
            wrench_out[:] = self._si
        return self._used_seq

    def _take_sync_frame(self, n: int) -> None:
        found = late = None
        repeat = False
        t_end = time.monotonic() + self.read_timeout
        while True:
            if self._poll():
                for fr in self._frames_buf:
                    prev, self._prev_seq = self._prev_seq, fr.seq
                    if not fr.status & ftp.STATUS_SYNC_SAMPLE:
                        continue                # free-running, from before the run
                    if self._seq0 is None:
                        # the first SYNC's frame if it follows the last free-running one;
                        # after a gap (frames lost) the best guess is this SYNC's
                        first = prev is not None and (fr.seq - prev) & 0xFFFF == 1
                        self._anchor(fr.seq, self._sync0 if first else n)
                    age = ((self._seq0 + n - self._sync0) - fr.seq) & 0xFFFF
                    if age == 0:
                        found = fr
                    elif age >= 0x8000:         # newer than this SYNC's: the anchor was behind
                        self._anchor(fr.seq, n)
                        self.resyncs += 1
                        found = fr
                    elif fr.seq == self._used_seq:
                        repeat = True           # the sensor re-sent the last frame (frozen)
                    else:
                        self.late_frames += 1
                        late = fr
            if found is not None or repeat or time.monotonic() >= t_end:
                break
            time.sleep(0.0002)
        if found is None:
            # only older frames, 3 reads in a row: the sensor missed SYNCs, its newest is now
            self._late_streak = self._late_streak + 1 if late is not None else 0
            if self._late_streak >= 3:
                self._anchor(late.seq, n)
                self.resyncs += 1
                found = late
        if found is None:
            self.stale_reads += 1
            return
        self._late_streak = 0
        self.latest = found
        self.status = found.status
        self._used_seq = found.seq
        self.calibration.to_si(found.counts, self._si)

    def tare(self, samples: int = ftp.TARE_SAMPLES_DEFAULT, timeout: float | None = None) -> None:
        """Sensor-side bias over ``samples`` samples; waits until it is applied (bounded)."""
        self._command(ftp.CommandId.TARE, samples)
        limit = timeout if timeout is not None else 1.0 + 2.0 * samples / self.rate_hz
        t_end = time.monotonic() + limit
        seen_progress = False
        while time.monotonic() < t_end:
            if self.wait_frame(0.05) is not None:
                st = self.status
                if st & ftp.STATUS_TARE_IN_PROGRESS:
                    seen_progress = True
                elif seen_progress and st & ftp.STATUS_TARE_ACTIVE:
                    return
        raise ConfigError("tare", samples, f"a tare the sensor completes within {limit:g} s")

    def clear_tare(self) -> None:
        self._command(ftp.CommandId.CLEAR_TARE)

    def set_rate(self, rate_hz: int) -> None:
        ftp.check_stream_config(rate_hz, self.baud)
        self._command(ftp.CommandId.SET_RATE, rate_hz)
        self.rate_hz = rate_hz

    def set_baud(self, baud: int) -> None:
        ftp.check_stream_config(self.rate_hz, baud)
        self._command(ftp.CommandId.SET_BAUD, baud)
        try:
            self.ser.flush()
        except Exception:  # noqa: BLE001
            pass
        time.sleep(3 * ftp.FRAME_LEN * ftp.BITS_PER_BYTE / min(baud, self.baud))
        self.ser.baudrate = baud
        self.baud = baud
        self.parser.reset()

    def stats(self) -> dict:
        p = self.parser
        return {"frames": self.frames, "crc_errors": p.crc_errors, "bytes_dropped": p.bytes_dropped,
                "seq_gaps": p.seq_gaps, "frames_missed": p.frames_missed,
                "status": f"0x{self.status:02X}", "stale_reads": self.stale_reads,
                "late_frames": self.late_frames, "resyncs": self.resyncs,
                "follows_sync": self._sync_count is not None}

    def close(self) -> None:
        ser = getattr(self, "ser", None)
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass
            self.ser = None
