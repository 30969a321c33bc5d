"""The emulated CAN bus as an SLCAN (Lawicel ASCII) adapter on a pseudo-terminal.

python-can's stock ``slcan`` driver (the one used with CANable / USBtin / ... USB adapters)
connects to the slave path: ``can.Bus(interface="slcan", channel="/dev/pts/N",
bitrate=1_000_000, sleep_after_open=0)`` (without ``sleep_after_open=0`` it sleeps 2 s).

Commands understood (each terminated by CR; reply CR = ok, BEL = error)::

    Sn      bit rate n = 0..8 (10k 20k 50k 100k 125k 250k 500k 750k 1M), 9 = 83.3k; only closed
    sxxyy   BTR registers (accepted, bit rate unchanged)
    O / L   open (normal / listen only)       C   close
    V       version -> "V1013"              N   serial -> "NEMU1"
    F       status flags -> "F00"           Z0/Z1  timestamps off/on (always off)
    tiiildd..   standard data frame (only while open; no reply, like most adapters)
    Tiiiiiiiildd..  extended data frame (forwarded; the drives ignore it)
    riiil / Riiiiiiiil  remote frames (ignored)

Frames from the bus are sent as ``tiiildd..\\r``. The slave is in raw mode and kept open by the
emulator; all writes are non-blocking (:mod:`hil.ptys`). Performance note: the stock driver reads
one byte per system call (``serial.read(1)``), about 10 000 frames/s at most; a 1 kHz cycle with
3 TPDOs and heartbeats needs ~3 100 frames/s.
"""
from __future__ import annotations

import os

from hil.ptys import NonBlockingWriter, open_raw_pty, read_available

SLCAN_BITRATES = {"0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000,
                  "5": 250_000, "6": 500_000, "7": 750_000, "8": 1_000_000, "9": 83_300}
_HEX = "0123456789ABCDEF"


class SlcanPty:
    name = "slcan"

    def __init__(self, bitrate: int = 1_000_000, on_bitrate=None):
        self.master, self.slave, self.path = open_raw_pty()
        self.out = NonBlockingWriter(self.master, limit=1 << 16)
        self.inbuf = bytearray()
        self.is_open = False
        self.bitrate = bitrate
        self.on_bitrate = on_bitrate
        self.frames_rx = 0
        self.frames_tx = 0
        self.frames_dropped = 0
        self.errors = 0
        self.sessions = 0
        self.events: list[str] = []   # "open" / "close" since the last take_events()
        self.on_event = None          # or a callable(name), called synchronously

    def fileno(self) -> int:
        return self.master

    @property
    def wants_write(self) -> bool:
        return self.out.pending

    def handle_write(self) -> None:
        self.out.flush()

    def _event(self, name: str) -> None:
        """A session opened / closed: handled at once (frames that follow belong to it)."""
        if self.on_event is not None:
            self.on_event(name)
        else:
            self.events.append(name)

    def take_events(self) -> list[str]:
        ev, self.events = self.events, []
        return ev

    def handle_read(self, sink) -> None:
        """Read everything available; ``sink(arb_id, data, extended)`` gets each data frame."""
        data = read_available(self.master)
        if not data:
            return
        buf = self.inbuf
        buf += data
        while True:
            i = buf.find(b"\r")
            if i < 0:
                if len(buf) > 256:  # garbage without terminator
                    buf.clear()
                    self.errors += 1
                break
            line = bytes(buf[:i]).decode("ascii", "replace")
            del buf[:i + 1]
            self._command(line.lstrip("\n"), sink)

    def _reply(self, text: str) -> None:
        self.out.write(text.encode("ascii"))

    def _command(self, line: str, sink) -> None:
        if not line:
            return  # python-can sends an empty command for "no data bitrate"
        c = line[0]
        try:
            if c == "t" or c == "T":
                if not self.is_open:
                    self._reply("\a")
                    return
                n_id = 3 if c == "t" else 8
                arb = int(line[1:1 + n_id], 16)
                dlc = int(line[1 + n_id])
                if dlc > 8:
                    raise ValueError("dlc")
                raw = bytes.fromhex(line[2 + n_id:2 + n_id + 2 * dlc])
                if len(raw) != dlc:
                    raise ValueError("short frame")
                self.frames_rx += 1
                sink(arb, raw, c == "T")
            elif c in "rR":
                return
            elif c == "S":
                if self.is_open or line[1:] not in SLCAN_BITRATES:
                    self._reply("\a")
                    return
                self.bitrate = SLCAN_BITRATES[line[1:]]
                if self.on_bitrate:
                    self.on_bitrate(self.bitrate)
                self._reply("\r")
            elif c == "s":
                self._reply("\r" if not self.is_open else "\a")
            elif c in "OL":
                if not self.is_open:
                    self.is_open = True
                    self.sessions += 1
                    self._event("open")
                self._reply("\r")
            elif c == "C":
                if self.is_open:
                    self.is_open = False
                    self._event("close")
                self._reply("\r")
            elif c == "V":
                self._reply("V1013\r")
            elif c == "N":
                self._reply("NEMU1\r")
            elif c == "F":
                self._reply("F00\r")
            elif c == "Z":
                self._reply("\r")
            else:
                self._reply("\a")
        except ValueError:
            self.errors += 1
            self._reply("\a")

    def send_frame(self, arb_id: int, data, ts: float = 0.0) -> None:
        if not self.is_open or arb_id < 0:      # RAW_LINE: a socketcand line, not for SLCAN
            return
        s = "t%03X%d%s\r" % (arb_id, len(data), bytes(data).hex().upper())
        if self.out.write(s.encode("ascii")):
            self.frames_tx += 1
        else:
            self.frames_dropped += 1

    def stats(self) -> dict:
        return {"path": self.path, "frames_rx": self.frames_rx, "frames_tx": self.frames_tx,
                "frames_dropped": self.frames_dropped, "errors": self.errors,
                "sessions": self.sessions, "bitrate": self.bitrate}

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
