"""Binary streaming protocol of the serial 6-axis force/torque sensor (pure codec + parsers).

Sensor -> host data frame, 31 bytes, little-endian (full tables in ``docs/protocols.md``)::

    0..1    sync        0xAA 0x55
    2..3    uint16      sequence number, +1 per sample, wraps 0xFFFF -> 0x0000
    4..27   6 x int32   Fx Fy Fz Tx Ty Tz in counts (SI = counts / counts_per_unit)
    28      uint8       status (STATUS_* bits)
    29..30  uint16      CRC-16/CCITT-FALSE over bytes 2..28

Host -> sensor command frame, 6 + n bytes::

    0..1    sync        0xA5 0x5A
    2       uint8       command id (CMD_*)
    3       uint8       payload length n (fixed per command)
    4..     n bytes     payload (little-endian)
    4+n     uint16      CRC-16/CCITT-FALSE over bytes 2..3+n

CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, xorout 0; check value
crc("123456789") = 0x29B1. ``binascii.crc_hqx(data, 0xFFFF)`` computes exactly this variant
(with init 0 it would be CRC-16/XMODEM, 0x31C3). The CRC is sent little-endian.

:class:`FrameParser` (host side) and :class:`CommandParser` (sensor / emulator side) accept
arbitrary byte chunks, never raise on stream content, return only CRC-valid frames and
resynchronise after corrupted, truncated or inserted bytes: a sync candidate whose CRC fails
is abandoned by one byte only, so a genuine frame overlapping a false candidate is still found.
"""
from __future__ import annotations

import binascii
import enum
import math
import struct
from typing import NamedTuple

from firmware_py.errors import ConfigError

# --------------------------------------------------------------------------------------------
# CRC


CRC_INIT = 0xFFFF


def crc16_ccitt_false(data, init: int = CRC_INIT) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0)."""
    return binascii.crc_hqx(data, init)


# --------------------------------------------------------------------------------------------
# Data frame

SYNC = b"\xAA\x55"
FRAME_LEN = 31
N_CHANNELS = 6
CHANNEL_NAMES = ("fx", "fy", "fz", "tx", "ty", "tz")
COUNTS_MIN, COUNTS_MAX = -0x8000_0000, 0x7FFF_FFFF

_BODY = struct.Struct("<H6iB")   # sequence, 6 channels, status  (27 bytes, CRC covers these)
_CRC = struct.Struct("<H")
_BODY_START, _CRC_START = 2, 2 + _BODY.size
assert _CRC_START + _CRC.size == FRAME_LEN

# status byte bits
STATUS_SATURATED = 0x01          # an ADC/gauge channel is saturated: counts are not valid
STATUS_OVERTEMPERATURE = 0x02
STATUS_TARE_IN_PROGRESS = 0x04   # averaging samples for a tare; counts not yet biased
STATUS_TARE_ACTIVE = 0x08        # a tare (bias) is applied to the counts
STATUS_OVERRUN = 0x10            # the sensor dropped samples (output rate too high for the baud)
STATUS_SUPPLY_FAULT = 0x20
STATUS_COMMAND_ERROR = 0x40      # the last command was rejected (bad value, unknown id)
STATUS_SYNC_SAMPLE = 0x80        # sampled on a trigger (the SYNC in lockstep HIL), not on the
                                 # sensor's own clock: one frame per trigger


class FtFrame(NamedTuple):
    seq: int
    counts: tuple[int, int, int, int, int, int]  # Fx Fy Fz Tx Ty Tz
    status: int

    @property
    def saturated(self) -> bool:
        return bool(self.status & STATUS_SATURATED)


def encode_frame(buf, seq: int, counts, status: int = 0, offset: int = 0) -> int:
    """Write one data frame (31 bytes) into ``buf[offset:]`` (sensor / emulator side).

    ``seq`` is sent modulo 65536. Channel counts are rounded and clamped to int32; returns a
    bitmask with bit i set if channel i was clamped (the caller should then also set
    STATUS_SATURATED).
    """
    if len(buf) - offset < FRAME_LEN:
        raise ValueError(f"buffer too small: need {FRAME_LEN} bytes from offset {offset}")
    if isinstance(status, bool) or not isinstance(status, int) or not 0 <= status <= 0xFF:
        raise ConfigError("status", status, "an integer in 0..255")
    if len(counts) != N_CHANNELS:
        raise ConfigError("counts", counts, "6 channel values Fx Fy Fz Tx Ty Tz")
    c = [0] * N_CHANNELS
    sat = 0
    for i, x in enumerate(counts):
        if not isinstance(x, int):
            xf = float(x)
            if math.isnan(xf):
                c[i] = 0
                sat |= 1 << i
                continue
            x = COUNTS_MAX + 1 if xf > 2**32 else COUNTS_MIN - 1 if xf < -2**32 else round(xf)
        if x > COUNTS_MAX:
            x, sat = COUNTS_MAX, sat | (1 << i)
        elif x < COUNTS_MIN:
            x, sat = COUNTS_MIN, sat | (1 << i)
        c[i] = x
    buf[offset:offset + 2] = SYNC
    _BODY.pack_into(buf, offset + _BODY_START, seq & 0xFFFF, *c, status)
    crc = crc16_ccitt_false(bytes(buf[offset + _BODY_START:offset + _CRC_START]))
    _CRC.pack_into(buf, offset + _CRC_START, crc)
    return sat


def frame_bytes(seq: int, counts, status: int = 0) -> bytes:
    """Convenience: one encoded data frame as bytes (allocates; tests, logs, emulator set-up)."""
    b = bytearray(FRAME_LEN)
    encode_frame(b, seq, counts, status)
    return bytes(b)


def decode_frame(data) -> FtFrame:
    """Decode one complete 31-byte frame; raises ValueError on bad length, sync or CRC."""
    if len(data) != FRAME_LEN:
        raise ValueError(f"F/T frame: expected {FRAME_LEN} bytes, got {len(data)}")
    if bytes(data[:2]) != SYNC:
        raise ValueError("F/T frame: bad sync bytes")
    (crc,) = _CRC.unpack_from(data, _CRC_START)
    if crc16_ccitt_false(bytes(data[_BODY_START:_CRC_START])) != crc:
        raise ValueError("F/T frame: CRC mismatch")
    return _unpack_body(data, 0)


def _unpack_body(buf, i: int) -> FtFrame:
    seq, fx, fy, fz, tx, ty, tz, status = _BODY.unpack_from(buf, i + _BODY_START)
    return FtFrame(seq, (fx, fy, fz, tx, ty, tz), status)


# --------------------------------------------------------------------------------------------
# Calibration (counts -> SI)


class FtCalibration:
    """Counts -> SI scale: ``value = (counts - offset) / counts_per_unit`` per channel.

    ``counts_per_unit`` is 6 values (counts per N for Fx Fy Fz, counts per N*m for Tx Ty Tz) or
    two (force, torque); default 1e6 counts per N and per N*m (1 uN / 1 uN*m resolution,
    +-2147 N / N*m range). ``offset`` (counts) is an optional host-side bias; the sensor's own
    tare command is preferred because it is applied before transmission.
    """

    def __init__(self, counts_per_unit=(1e6, 1e6), offset=(0,) * N_CHANNELS):
        cpu = tuple(counts_per_unit)
        if len(cpu) == 2:
            cpu = (cpu[0],) * 3 + (cpu[1],) * 3
        if len(cpu) != N_CHANNELS or not all(
            isinstance(v, (int, float)) and math.isfinite(v) and v != 0 for v in cpu
        ):
            raise ConfigError("counts_per_unit", counts_per_unit,
                              "2 (force, torque) or 6 finite non-zero numbers")
        off = tuple(offset)
        if len(off) != N_CHANNELS or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in off):
            raise ConfigError("offset", offset, "6 finite numbers (counts)")
        self.counts_per_unit = tuple(float(v) for v in cpu)
        self.offset = tuple(float(v) for v in off)
        self._inv = tuple(1.0 / v for v in self.counts_per_unit)

    def to_si(self, counts, out=None):
        """Fx Fy Fz [N], Tx Ty Tz [N*m] from 6 counts; writes into ``out`` (len-6 list/array) if given."""
        if out is None:
            out = [0.0] * N_CHANNELS
        inv, off = self._inv, self.offset
        for i in range(N_CHANNELS):
            out[i] = (counts[i] - off[i]) * inv[i]
        return out

    def to_counts(self, values) -> list[int]:
        """Inverse of :meth:`to_si` (rounded; not clamped: encode_frame clamps)."""
        return [round(values[i] * self.counts_per_unit[i] + self.offset[i]) for i in range(N_CHANNELS)]


# --------------------------------------------------------------------------------------------
# Host -> sensor commands

CMD_SYNC = b"\xA5\x5A"
CMD_HEADER_LEN = 4
CMD_MAX_PAYLOAD = 4
CMD_MAX_LEN = CMD_HEADER_LEN + CMD_MAX_PAYLOAD + 2


class CommandId(enum.IntEnum):
    START_STREAM = 0x01   # no payload
    STOP_STREAM = 0x02    # no payload
    TARE = 0x03           # uint16: number of samples to average (1..65535) for the bias
    CLEAR_TARE = 0x04     # no payload: remove the bias
    SET_RATE = 0x05       # uint16: output rate in Hz
    SET_BAUD = 0x06       # uint32: baud rate; the sensor switches after sending the current frame


_CMD_PAYLOAD = {CommandId.START_STREAM: "", CommandId.STOP_STREAM: "", CommandId.TARE: "<H",
                CommandId.CLEAR_TARE: "", CommandId.SET_RATE: "<H", CommandId.SET_BAUD: "<I"}
_CMD_STRUCT = {k: (struct.Struct(v) if v else None) for k, v in _CMD_PAYLOAD.items()}
_CMD_LEN = {k: (s.size if s else 0) for k, s in _CMD_STRUCT.items()}

BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1_000_000, 2_000_000)
RATE_MIN_HZ, RATE_MAX_HZ = 1, 8000
TARE_SAMPLES_DEFAULT = 100
BITS_PER_BYTE = 10  # 8N1


def max_rate_hz(baud: int) -> int:
    """Highest data-frame rate a baud rate carries (8N1, back-to-back frames)."""
    return int(baud) // (BITS_PER_BYTE * FRAME_LEN)


def check_stream_config(rate_hz: int, baud: int) -> tuple[int, int]:
    """Validate an output rate / baud pair; ConfigError names the field that is wrong."""
    if baud not in BAUD_RATES:
        raise ConfigError("baud", baud, "one of " + ", ".join(map(str, BAUD_RATES)))
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int) or not RATE_MIN_HZ <= rate_hz <= RATE_MAX_HZ:
        raise ConfigError("rate_hz", rate_hz, f"an integer in {RATE_MIN_HZ}..{RATE_MAX_HZ}")
    if rate_hz > max_rate_hz(baud):
        raise ConfigError("rate_hz", rate_hz,
                          f"at most {max_rate_hz(baud)} Hz at {baud} baud ({FRAME_LEN}-byte frames, 8N1)")
    return rate_hz, baud


class FtCommand(NamedTuple):
    command: CommandId
    value: int | None = None  # payload value (None for commands without payload)


def _check_cmd_value(cmd: CommandId, value):
    if _CMD_STRUCT[cmd] is None:
        if value is not None:
            raise ConfigError("value", value, f"no value for {cmd.name}")
        return None
    if cmd == CommandId.TARE and value is None:
        value = TARE_SAMPLES_DEFAULT
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError("value", value, f"an integer for {cmd.name}")
    if cmd == CommandId.TARE and not 1 <= value <= 0xFFFF:
        raise ConfigError("tare_samples", value, "an integer in 1..65535")
    if cmd == CommandId.SET_RATE and not RATE_MIN_HZ <= value <= RATE_MAX_HZ:
        raise ConfigError("rate_hz", value, f"an integer in {RATE_MIN_HZ}..{RATE_MAX_HZ}")
    if cmd == CommandId.SET_BAUD and value not in BAUD_RATES:
        raise ConfigError("baud", value, "one of " + ", ".join(map(str, BAUD_RATES)))
    return value


def encode_command(buf, command, value=None, offset: int = 0) -> int:
    """Write a command frame into ``buf[offset:]``; returns its length (6..10 bytes)."""
    try:
        cmd = CommandId(command)
    except ValueError:
        raise ConfigError("command", command, "one of " + ", ".join(c.name for c in CommandId)) from None
    value = _check_cmd_value(cmd, value)
    n = _CMD_LEN[cmd]
    total = CMD_HEADER_LEN + n + 2
    if len(buf) - offset < total:
        raise ValueError(f"buffer too small: need {total} bytes from offset {offset}")
    buf[offset:offset + 2] = CMD_SYNC
    buf[offset + 2] = cmd
    buf[offset + 3] = n
    if n:
        _CMD_STRUCT[cmd].pack_into(buf, offset + CMD_HEADER_LEN, value)
    crc = crc16_ccitt_false(bytes(buf[offset + 2:offset + CMD_HEADER_LEN + n]))
    _CRC.pack_into(buf, offset + CMD_HEADER_LEN + n, crc)
    return total


def command_bytes(command, value=None) -> bytes:
    b = bytearray(CMD_MAX_LEN)
    n = encode_command(b, command, value)
    return bytes(b[:n])


# --------------------------------------------------------------------------------------------
# Streaming parsers


class FrameParser:
    """Host-side streaming parser for data frames.

    ``feed(chunk)`` returns the frames completed by ``chunk`` (appended to ``out`` if a list is
    given, so the caller can reuse one list). Only the unconsumed tail (< 31 bytes) is kept.

    Counters: ``frames`` (CRC-valid frames returned), ``crc_errors`` (sync candidates rejected
    by their CRC: corrupted frames, or 0xAA 0x55 inside data), ``bytes_dropped`` (bytes not part
    of any returned frame), ``seq_gaps`` (times the sequence did not advance by 1),
    ``frames_missed`` (sum of skipped sequence numbers; a backwards step (>= 0x8000) counts as a
    gap, not as missed frames). Invariant: total bytes fed == 31*frames + bytes_dropped +
    ``pending``.
    """

    def __init__(self):
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.bytes_dropped = 0
        self.seq_gaps = 0
        self.frames_missed = 0
        self.last_seq: int | None = None

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop buffered bytes and forget the sequence (e.g. after reopening the port)."""
        self.bytes_dropped += len(self._buf)
        self._buf.clear()
        self.last_seq = None

    def feed(self, data, out: list | None = None) -> list[FtFrame]:
        if out is None:
            out = []
        buf = self._buf
        buf += data
        n = len(buf)
        pos = 0
        crc_hqx, find, unpack_crc = binascii.crc_hqx, buf.find, _CRC.unpack_from
        while True:
            i = find(SYNC, pos)
            if i < 0:
                # keep a trailing 0xAA: it may be the first sync byte of the next frame
                keep = n - 1 if n > pos and buf[n - 1] == SYNC[0] else n
                self.bytes_dropped += keep - pos
                pos = keep
                break
            self.bytes_dropped += i - pos
            if n - i < FRAME_LEN:
                pos = i
                break
            if crc_hqx(buf[i + _BODY_START:i + _CRC_START], CRC_INIT) == unpack_crc(buf, i + _CRC_START)[0]:
                frame = _unpack_body(buf, i)
                self._track_seq(frame.seq)
                out.append(frame)
                self.frames += 1
                pos = i + FRAME_LEN
            else:
                self.crc_errors += 1
                self.bytes_dropped += 1
                pos = i + 1
        if pos:
            del buf[:pos]
        return out

    def _track_seq(self, seq: int) -> None:
        last = self.last_seq
        if last is not None:
            step = (seq - last) & 0xFFFF
            if step != 1:
                self.seq_gaps += 1
                if 1 < step < 0x8000:
                    self.frames_missed += step - 1
        self.last_seq = seq


class CommandParser:
    """Sensor-side streaming parser for command frames (same resynchronisation as FrameParser).

    Returns :class:`FtCommand` values. A CRC-valid frame with an unknown command id, a payload
    length that does not match the command, or an invalid value (e.g. unsupported baud) is
    counted in ``rejected`` (the sensor then sets STATUS_COMMAND_ERROR) and skipped.
    """

    def __init__(self):
        self._buf = bytearray()
        self.commands = 0
        self.crc_errors = 0
        self.rejected = 0
        self.bytes_dropped = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data, out: list | None = None) -> list[FtCommand]:
        if out is None:
            out = []
        buf = self._buf
        buf += data
        n = len(buf)
        pos = 0
        while True:
            i = buf.find(CMD_SYNC, pos)
            if i < 0:
                keep = n - 1 if n > pos and buf[n - 1] == CMD_SYNC[0] else n
                self.bytes_dropped += keep - pos
                pos = keep
                break
            self.bytes_dropped += i - pos
            if n - i < CMD_HEADER_LEN:
                pos = i
                break
            plen = buf[i + 3]
            if plen > CMD_MAX_PAYLOAD:  # cannot be a command: resync one byte later
                self.bytes_dropped += 1
                pos = i + 1
                continue
            total = CMD_HEADER_LEN + plen + 2
            if n - i < total:
                pos = i
                break
            crc_ok = binascii.crc_hqx(buf[i + 2:i + CMD_HEADER_LEN + plen], CRC_INIT) == \
                _CRC.unpack_from(buf, i + CMD_HEADER_LEN + plen)[0]
            if not crc_ok:
                self.crc_errors += 1
                self.bytes_dropped += 1
                pos = i + 1
                continue
            cmd = self._decode(buf[i + 2], plen, buf, i + CMD_HEADER_LEN)
            if cmd is None:
                self.rejected += 1
                self.bytes_dropped += total
            else:
                out.append(cmd)
                self.commands += 1
            pos = i + total
        if pos:
            del buf[:pos]
        return out

    @staticmethod
    def _decode(cid: int, plen: int, buf, at: int) -> FtCommand | None:
        try:
            cmd = CommandId(cid)
        except ValueError:
            return None
        if plen != _CMD_LEN[cmd]:
            return None
        st = _CMD_STRUCT[cmd]
        value = st.unpack_from(buf, at)[0] if st else None
        try:
            _check_cmd_value(cmd, value)
        except ConfigError:
            return None
        return FtCommand(cmd, value)
