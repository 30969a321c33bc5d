"""Pseudo-terminal plumbing for the emulator's serial devices (SLCAN adapter, F/T sensor).

Two rules keep both ends of a pty alive (docs/hil.md, "Pitfalls"):

* the emulator opens the slave side itself, puts it in raw mode (no echo, no line discipline
  editing, 8 bit) and keeps it open for its whole life, so the master never sees EIO/hang-up
  when the client closes and reopens the port;
* every write to the master is non-blocking through :class:`NonBlockingWriter`: bytes are
  queued and written when the fd is writable. A blocking write into a full pty would stall the
  emulator, which would then stop reading the client's writes, and the client's blocking
  write/flush (pyserial's ``flush`` is ``tcdrain``) would wait forever: a deadlock.
"""
from __future__ import annotations

import errno
import os
import termios
import tty

#: termios speed constant -> baud
_SPEEDS = {getattr(termios, f"B{b}"): b for b in (
    50, 75, 110, 134, 150, 200, 300, 600, 1200, 1800, 2400, 4800, 9600, 19200, 38400, 57600,
    115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1152000, 1500000, 2000000,
    2500000, 3000000, 3500000, 4000000) if hasattr(termios, f"B{b}")}


def open_raw_pty() -> tuple[int, int, str]:
    """(master_fd, slave_fd, slave_path): slave in raw mode and kept open, master non-blocking."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    attrs = termios.tcgetattr(slave)
    attrs[3] &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def tty_baud(fd: int) -> int | None:
    """The output baud rate currently configured on a tty (None if not a standard rate)."""
    try:
        return _SPEEDS.get(termios.tcgetattr(fd)[5])
    except termios.error:
        return None


class NonBlockingWriter:
    """Queue bytes for a non-blocking fd; never blocks, bounded (drops when ``limit`` is full)."""

    def __init__(self, fd: int, limit: int = 1 << 16):
        self.fd = fd
        self.limit = limit
        self.buf = bytearray()
        self.dropped_bytes = 0
        self.dropped_writes = 0
        self.written = 0

    def write(self, data) -> bool:
        """Queue ``data`` (all or nothing) and try to send; False if it was dropped (queue full)."""
        if len(self.buf) + len(data) > self.limit:
            self.dropped_bytes += len(data)
            self.dropped_writes += 1
            self.flush()
            return False
        self.buf += data
        self.flush()
        return True

    def flush(self) -> None:
        if not self.buf:
            return
        try:
            n = os.write(self.fd, self.buf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return
            raise
        self.written += n
        del self.buf[:n]

    @property
    def pending(self) -> bool:
        return bool(self.buf)


def read_available(fd: int, n: int = 65536) -> bytes:
    """Everything readable now from a non-blocking fd (b'' if nothing)."""
    try:
        return os.read(fd, n)
    except (BlockingIOError, InterruptedError):
        return b""
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EIO):
            return b""
        raise
