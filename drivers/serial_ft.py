"""The serial 6-axis force/torque sensor over pyserial (protocol: :mod:`drivers.ft_protocol`).

``SerialForceSensor(port, baud=921600, rate_hz=1000)`` opens the port non-blocking
(``timeout=0``), sends SET_RATE and START_STREAM, and waits (bounded) for the first CRC-valid
frame: a port that does not exist, a baud/rate pair the link cannot carry, or a sensor at a
different baud (nothing decodes) are :class:`~firmware_py.errors.ConfigError` naming ``port``,
``rate_hz`` or ``baud``. ``read(wrench_out)`` never blocks (unless ``read_timeout`` > 0 asks it to
wait, bounded, for a frame newer than the last one returned): it takes whatever bytes have
arrived, feeds the resynchronising :class:`~drivers.ft_protocol.FrameParser` and reports the
newest frame (sequence = the frame's own 16-bit sequence number, -1 before the first: the
safety layer's FORCE_STALE check sees a stopped or repeating sensor). ``tare()``
asks the sensor for its bias (blocking up to a timeout: a set-up step, not a loop call);
``set_rate`` / ``set_baud`` reconfigure it (``set_baud`` reopens the port at the new speed).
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
        than the one returned last (a sensor triggered per control cycle, e.g. lockstep HIL)."""
        self._poll()
        if self.read_timeout and self.frames == self._returned:
            self.wait_frame(self.read_timeout)
        if self.latest is None:
            return -1
        self._returned = self.frames
        self.calibration.to_si(self.latest.counts, self._si)
        wrench_out[:] = self._si
        # the sensor's own frame counter (uint16, wraps): a sensor that repeats a frame, or
        # stops, shows as an unchanged sequence (a count of frames received would not)
        return self.latest.seq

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
                "status": f"0x{self.status:02X}"}

    def close(self) -> None:
        ser = getattr(self, "ser", None)
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001
                pass
            self.ser = None
