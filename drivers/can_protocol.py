"""CANopen / CiA 402 process-data codec for the joint drives (pure functions, no transport).

Layout (standard CANopen pre-defined connection set, 11-bit identifiers)::

    NMT        0x000            master -> drives   2 bytes
    SYNC       0x080            master -> drives   0 bytes
    EMCY       0x080 + node     drive  -> master   8 bytes
    TPDO1      0x180 + node     drive  -> master   8 bytes  (sent on every SYNC)
    TPDO2      0x280 + node     drive  -> master   4 bytes  (sent on every SYNC)
    RPDO1      0x200 + node     master -> drive    4 bytes
    SDO        0x600 / 0x580 + node                8 bytes  (configuration, canopen library)
    Heartbeat  0x700 + node     drive  -> master   1 byte

The process data are the standard CiA 402 objects, mapped as the drive's EDS
(``drivers/eds/firmware_py_drive.eds``) describes and as the master writes them over SDO at
boot (:data:`STANDARD_MAPPING`)::

    TPDO1  0..3 int32  0x6064 position actual value   counts
           4..7 int32  0x606C velocity actual value   counts/s
    TPDO2  0..1 uint16 0x6041 statusword
           2..3 int16  0x6077 torque actual value     per mille of rated torque 0x6076
    RPDO1  0..1 uint16 0x6040 controlword
           2..3 int16  0x6071 target torque           per mille of rated torque 0x6076

Any other mapping the EDS allows compiles to a :class:`PdoCodec` (one precompiled
``struct.Struct`` per PDO). Node ids are 1..3 for joints 1..3 (any id 1..127 is accepted;
others raise :class:`~firmware_py.errors.ConfigError`). All multi-byte fields are little-endian.

Encoders write into a caller-owned ``bytearray`` with ``struct.pack_into`` and return a bitmask
of ``SAT_*`` flags; a value that does not fit its field is clamped to the field limit and its flag
is set (NaN torque/velocity is sent as 0 with ``SAT_NOT_FINITE``). Bit-field words (status/
controlword, error codes, NMT states) are never clamped: out-of-range values raise ConfigError.
Decoders take any bytes-like object and raise :class:`ProtocolError` on a wrong length.
"""
from __future__ import annotations

import enum
import math
import struct
from typing import NamedTuple

from drivers import pdo_map as _pm
from firmware_py.errors import ConfigError, check_positive

# --------------------------------------------------------------------------------------------
# Errors


class ProtocolError(ValueError):
    """A received frame that cannot be decoded (wrong length, wrong COB-ID, bad field)."""


# --------------------------------------------------------------------------------------------
# COB-ID layout

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
TPDO2_BASE = 0x280
RPDO1_BASE = 0x200
SDO_TX_BASE = 0x580          # server -> client (drive -> master)
SDO_RX_BASE = 0x600          # client -> server (master -> drive)
HEARTBEAT_BASE = 0x700
#: pre-defined connection set: TPDO n on 0x180 + 0x100 (n - 1) + node, RPDO n on 0x200 + ...
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)

NODE_ID_MIN = 1
NODE_ID_MAX = 127
JOINT_NODE_IDS = (1, 2, 3)  # joint j (1-based) is node j

SYNC_DLC = 0
EMCY_DLC = 8
TPDO1_DLC = 8
TPDO2_DLC = 4
RPDO1_DLC = 4
NMT_DLC = 2
HEARTBEAT_DLC = 1


def check_node_id(node_id, field: str = "node_id") -> int:
    """Return ``node_id`` as int if it is a valid CANopen node id (1..127), else ConfigError."""
    if isinstance(node_id, bool) or not isinstance(node_id, int) or not (
        NODE_ID_MIN <= node_id <= NODE_ID_MAX
    ):
        raise ConfigError(field, node_id, f"an integer node id in {NODE_ID_MIN}..{NODE_ID_MAX}")
    return int(node_id)


def node_id_for_joint(joint: int) -> int:
    """Node id of joint ``joint`` (1-based, 1..3)."""
    if isinstance(joint, bool) or not isinstance(joint, int) or joint not in JOINT_NODE_IDS:
        raise ConfigError("joint", joint, "joint number 1, 2 or 3")
    return joint


def emcy_cob_id(node_id: int) -> int:
    return EMCY_BASE + check_node_id(node_id)


def tpdo_cob_id(node_id: int, number: int = 1) -> int:
    """Pre-defined COB-ID of TPDO ``number`` (1..4) of a node."""
    return TPDO_BASES[number - 1] + check_node_id(node_id)


def rpdo_cob_id(node_id: int, number: int = 1) -> int:
    """Pre-defined COB-ID of RPDO ``number`` (1..4) of a node."""
    return RPDO_BASES[number - 1] + check_node_id(node_id)


def tpdo1_cob_id(node_id: int) -> int:
    return TPDO1_BASE + check_node_id(node_id)


def tpdo2_cob_id(node_id: int) -> int:
    return TPDO2_BASE + check_node_id(node_id)


def rpdo1_cob_id(node_id: int) -> int:
    return RPDO1_BASE + check_node_id(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    return HEARTBEAT_BASE + check_node_id(node_id)


class FrameType(enum.Enum):
    NMT = "nmt"
    SYNC = "sync"
    EMCY = "emcy"
    TPDO1 = "tpdo1"
    TPDO2 = "tpdo2"
    TPDO3 = "tpdo3"
    TPDO4 = "tpdo4"
    RPDO1 = "rpdo1"
    RPDO2 = "rpdo2"
    RPDO3 = "rpdo3"
    RPDO4 = "rpdo4"
    SDO_TX = "sdo_tx"
    SDO_RX = "sdo_rx"
    HEARTBEAT = "heartbeat"
    UNKNOWN = "unknown"


_FUNC = {EMCY_BASE: FrameType.EMCY, 0x180: FrameType.TPDO1, 0x280: FrameType.TPDO2,
         0x380: FrameType.TPDO3, 0x480: FrameType.TPDO4, 0x200: FrameType.RPDO1,
         0x300: FrameType.RPDO2, 0x400: FrameType.RPDO3, 0x500: FrameType.RPDO4,
         SDO_TX_BASE: FrameType.SDO_TX, SDO_RX_BASE: FrameType.SDO_RX,
         HEARTBEAT_BASE: FrameType.HEARTBEAT}


def classify_cob_id(cob_id: int) -> tuple[FrameType, int]:
    """Split an 11-bit identifier into (frame type, node id); node id is 0 for NMT/SYNC/UNKNOWN.

    Classified by the pre-defined connection set (a PDO moved to another COB-ID over SDO is
    UNKNOWN here: the master knows it from the mapping it wrote)."""
    if cob_id == NMT_COB_ID:
        return FrameType.NMT, 0
    if cob_id == SYNC_COB_ID:
        return FrameType.SYNC, 0
    func, node = cob_id & 0x780, cob_id & 0x07F
    if node == 0 or cob_id > 0x7FF or cob_id < 0:
        return FrameType.UNKNOWN, 0
    ft = _FUNC.get(func)
    if ft is None:
        return FrameType.UNKNOWN, 0
    return ft, node


# --------------------------------------------------------------------------------------------
# Saturation flags (returned by the encoders)

SAT_POSITION = 0x01
SAT_VELOCITY = 0x02
SAT_TORQUE = 0x04
SAT_NOT_FINITE = 0x08  # a NaN was replaced by 0 (the matching SAT_* bit is set as well)

INT16_MIN, INT16_MAX = -0x8000, 0x7FFF
INT32_MIN, INT32_MAX = -0x8000_0000, 0x7FFF_FFFF

TORQUE_MAX_PERMILLE = INT16_MAX
TORQUE_MIN_PERMILLE = INT16_MIN


def _clamp_int(x, lo: int, hi: int, flag: int, scale: int = 1) -> tuple[int, int]:
    """Return (round(x / scale) clamped to [lo, hi], flags). Ties round half to even (``round``).

    NaN gives (0, flag | SAT_NOT_FINITE); +-inf and out-of-range values clamp with ``flag``.
    """
    if isinstance(x, int) and scale == 1:
        v = x
    elif isinstance(x, int) and abs(x) > (1 << 52):
        v = hi + 1 if x > 0 else lo - 1  # far outside every field: clamp below
    else:
        xf = float(x) / scale
        if math.isnan(xf):
            return 0, flag | SAT_NOT_FINITE
        if math.isinf(xf):
            return (hi if xf > 0 else lo), flag
        v = round(xf)
    if v > hi:
        return hi, flag
    if v < lo:
        return lo, flag
    return v, 0


def _check_word(field: str, value, bits: int) -> int:
    hi = (1 << bits) - 1
    if isinstance(value, bool) or not isinstance(value, int) or not (0 <= value <= hi):
        raise ConfigError(field, value, f"an integer in 0..{hi} (0x{hi:X})")
    return value


def _check_len(name: str, data, n: int) -> None:
    if len(data) != n:
        raise ProtocolError(f"{name}: expected {n} data bytes, got {len(data)}")


def _check_buf(buf, offset: int, n: int) -> None:
    if len(buf) - offset < n:
        raise ValueError(f"buffer too small: need {n} bytes from offset {offset}, have {len(buf) - offset}")


# --------------------------------------------------------------------------------------------
# The standard process data: TPDO1 (position, velocity), TPDO2 (statusword, torque), RPDO1

_TPDO1 = struct.Struct(_pm.TPDO1.struct_format)     # "<ii"
_TPDO2 = struct.Struct(_pm.TPDO2.struct_format)     # "<Hh"
_RPDO1 = struct.Struct(_pm.RPDO1.struct_format)     # "<Hh"


class Tpdo1(NamedTuple):
    position: int       # counts (0x6064)
    velocity: int       # counts/s (0x606C)


class Tpdo2(NamedTuple):
    statusword: int     # 0x6041
    torque: int         # per mille of rated torque (0x6077)


class Rpdo1(NamedTuple):
    controlword: int    # 0x6040
    torque: int         # per mille of rated torque (0x6071)


def encode_tpdo1(buf, position, velocity, *, offset: int = 0) -> int:
    """Write TPDO1 (8 bytes: 0x6064 int32 counts, 0x606C int32 counts/s) into ``buf[offset:]``.

    Returns SAT_POSITION | SAT_VELOCITY | SAT_NOT_FINITE flags for clamped fields; the velocity
    is rounded to 1 count/s (ties to even)."""
    _check_buf(buf, offset, TPDO1_DLC)
    p, fp = _clamp_int(position, INT32_MIN, INT32_MAX, SAT_POSITION)
    v, fv = _clamp_int(velocity, INT32_MIN, INT32_MAX, SAT_VELOCITY)
    _TPDO1.pack_into(buf, offset, p, v)
    return fp | fv


def decode_tpdo1(data) -> Tpdo1:
    _check_len("TPDO1", data, TPDO1_DLC)
    return Tpdo1(*_TPDO1.unpack_from(data, 0))


def encode_tpdo2(buf, statusword: int, torque_permille=0, *, offset: int = 0) -> int:
    """Write TPDO2 (4 bytes: 0x6041 statusword, 0x6077 torque actual per mille). SAT_TORQUE."""
    _check_buf(buf, offset, TPDO2_DLC)
    sw = _check_word("statusword", statusword, 16)
    t, ft = _clamp_int(torque_permille, INT16_MIN, INT16_MAX, SAT_TORQUE)
    _TPDO2.pack_into(buf, offset, sw, t)
    return ft


def decode_tpdo2(data) -> Tpdo2:
    _check_len("TPDO2", data, TPDO2_DLC)
    return Tpdo2(*_TPDO2.unpack_from(data, 0))


def encode_rpdo1(buf, torque_permille, controlword: int, *, offset: int = 0) -> int:
    """Write RPDO1 (4 bytes: 0x6040 controlword, 0x6071 target torque per mille) into
    ``buf[offset:]``; the torque is rounded and clamped to int16. Returns SAT_TORQUE |
    SAT_NOT_FINITE flags."""
    _check_buf(buf, offset, RPDO1_DLC)
    cw = _check_word("controlword", controlword, 16)
    t, ft = _clamp_int(torque_permille, INT16_MIN, INT16_MAX, SAT_TORQUE)
    _RPDO1.pack_into(buf, offset, cw, t)
    return ft


def decode_rpdo1(data) -> Rpdo1:
    _check_len("RPDO1", data, RPDO1_DLC)
    return Rpdo1(*_RPDO1.unpack_from(data, 0))


# --------------------------------------------------------------------------------------------
# Any mapping: a precompiled codec per PDO

#: object index -> (struct code, bits) of the CiA 402 / 301 objects a PDO may carry here, and
#: the master's default bus mapping (docs/protocols.md): one table, drivers/pdo_map.py (the DBC
#: is generated from it too)
PDO_OBJECT_TYPES = _pm.PDO_OBJECT_TYPES
_CODES = {(8, False): "B", (16, False): "H", (32, False): "I",
          (8, True): "b", (16, True): "h", (32, True): "i"}


def struct_code(bits: int, signed: bool) -> str:
    """struct format character of an integer object of ``bits`` (8, 16, 32)."""
    try:
        return _CODES[(int(bits), bool(signed))]
    except KeyError:
        raise ConfigError("bits", bits, "8, 16 or 32 (byte-aligned integer objects)") from None


class PdoCodec:
    """One PDO's layout: ``entries`` = ((index, subindex, bits, signed), ...), packed in order,
    little-endian. ``struct`` is compiled once (at configuration / the NMT start transition);
    ``size`` is the frame's DLC. Raises ConfigError if the entries exceed 8 bytes."""

    __slots__ = ("entries", "struct", "size", "indices")

    def __init__(self, entries, field: str = "pdo"):
        entries = tuple((int(i), int(s), int(b), bool(sg)) for i, s, b, sg in entries)
        bits = sum(e[2] for e in entries)
        if bits > 64:
            raise ConfigError(field, [f"0x{i:04X}:{s}" for i, s, _, _ in entries],
                              f"at most 64 bits (8 bytes) per PDO; this mapping has {bits} bits")
        self.entries = entries
        self.struct = struct.Struct("<" + "".join(struct_code(b, sg) for _, _, b, sg in entries))
        self.size = self.struct.size
        self.indices = tuple((i, s) for i, s, _, _ in entries)

    def slot(self, index: int, subindex: int = 0) -> int:
        """Position of an object in the unpacked tuple, -1 if not mapped."""
        try:
            return self.indices.index((index, subindex))
        except ValueError:
            return -1

    def __repr__(self) -> str:
        return "PdoCodec(" + ", ".join(f"0x{i:04X}:{s}/{b}" for i, s, b, _ in self.entries) + ")"


def mapping_entry(index: int, subindex: int = 0) -> tuple:
    """(index, subindex, bits, signed) of a known PDO object (ConfigError for others)."""
    try:
        code, bits = PDO_OBJECT_TYPES[index]
    except KeyError:
        raise ConfigError("pdo object", f"0x{index:04X}", "one of " + ", ".join(
            f"0x{i:04X}" for i in PDO_OBJECT_TYPES)) from None
    return (index, subindex, bits, code.islower())


#: RPDO1; TPDO1, TPDO2 (both on every SYNC): ((index, subindex), ...) per PDO
STANDARD_RPDO = _pm.STANDARD_RPDO
STANDARD_TPDO = _pm.STANDARD_TPDO


# --------------------------------------------------------------------------------------------
# EMCY

_EMCY = struct.Struct("<HB5s")

# error register (0x1001) bits
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10
ERR_REG_DEVICE_PROFILE = 0x20
ERR_REG_MANUFACTURER = 0x80

# a few emergency error codes (CiA 301 / CiA 402) used by drives and the emulator
EMCY_NO_ERROR = 0x0000           # "error reset or no error": sent when a fault clears
EMCY_GENERIC = 0x1000
EMCY_OVERCURRENT = 0x2310        # continuous over-current
EMCY_SHORT_CIRCUIT = 0x2320
EMCY_DC_LINK_OVERVOLTAGE = 0x3210
EMCY_DC_LINK_UNDERVOLTAGE = 0x3220
EMCY_DRIVE_OVERTEMPERATURE = 0x4310
EMCY_MOTOR_OVERTEMPERATURE = 0x4210  # "excess temperature device"; drives also use 0x4310
EMCY_POSITION_SENSOR = 0x7305    # incremental sensor 1 fault
EMCY_HEARTBEAT_ERROR = 0x8130    # life guard / heartbeat error
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_MANUFACTURER = 0xFF00

_EMCY_CLASSES = {
    0x0: "no error", 0x1: "generic", 0x2: "current", 0x3: "voltage", 0x4: "temperature",
    0x5: "device hardware", 0x6: "device software", 0x7: "additional modules",
    0x8: "monitoring/communication", 0x9: "external", 0xF: "additional functions",
}


def emcy_error_class(error_code: int) -> str:
    """Human-readable class of an EMCY error code (its high nibble)."""
    if error_code >> 8 == 0xFF:
        return "manufacturer specific"
    return _EMCY_CLASSES.get((error_code >> 12) & 0xF, "reserved")


class Emcy(NamedTuple):
    error_code: int
    error_register: int
    manufacturer: bytes  # 5 bytes

    @property
    def is_reset(self) -> bool:
        """True for the "error reset / no error" message (code 0x0000)."""
        return self.error_code == EMCY_NO_ERROR


def encode_emcy(buf, error_code: int, error_register: int, manufacturer=b"", offset: int = 0) -> None:
    """Write an EMCY payload (8 bytes). ``manufacturer`` is up to 5 bytes, zero padded."""
    _check_buf(buf, offset, EMCY_DLC)
    ec = _check_word("error_code", error_code, 16)
    er = _check_word("error_register", error_register, 8)
    mb = bytes(manufacturer)
    if len(mb) > 5:
        raise ConfigError("manufacturer", manufacturer, "at most 5 bytes")
    _EMCY.pack_into(buf, offset, ec, er, mb)


def decode_emcy(data) -> Emcy:
    _check_len("EMCY", data, EMCY_DLC)
    return Emcy(*_EMCY.unpack_from(data, 0))


# --------------------------------------------------------------------------------------------
# NMT


class NmtCommand(enum.IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


NMT_ALL_NODES = 0


class Nmt(NamedTuple):
    command: NmtCommand
    node_id: int  # 0 = all nodes


def encode_nmt(buf, command, node_id: int = NMT_ALL_NODES, offset: int = 0) -> None:
    """Write an NMT command (2 bytes: command specifier, node id; node 0 addresses all nodes)."""
    _check_buf(buf, offset, NMT_DLC)
    try:
        cs = NmtCommand(command)
    except ValueError:
        raise ConfigError("command", command, "one of " + ", ".join(f"0x{c:02X}" for c in NmtCommand)) from None
    if node_id != NMT_ALL_NODES:
        check_node_id(node_id)
    buf[offset] = cs
    buf[offset + 1] = node_id


def decode_nmt(data) -> Nmt:
    _check_len("NMT", data, NMT_DLC)
    try:
        cs = NmtCommand(data[0])
    except ValueError:
        raise ProtocolError(f"NMT: unknown command specifier 0x{data[0]:02X}") from None
    if data[1] > NODE_ID_MAX:
        raise ProtocolError(f"NMT: node id {data[1]} out of range 0..127")
    return Nmt(cs, data[1])


# --------------------------------------------------------------------------------------------
# Heartbeat and the NMT state of a node


class NmtState(enum.IntEnum):
    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def encode_heartbeat(buf, state, offset: int = 0) -> None:
    _check_buf(buf, offset, HEARTBEAT_DLC)
    try:
        buf[offset] = NmtState(state)
    except ValueError:
        raise ConfigError("state", state, "one of 0x00, 0x04, 0x05, 0x7F") from None


def decode_heartbeat(data) -> NmtState:
    _check_len("heartbeat", data, HEARTBEAT_DLC)
    try:
        return NmtState(data[0] & 0x7F)  # bit 7 is the node-guarding toggle bit, unused here
    except ValueError:
        raise ProtocolError(f"heartbeat: unknown NMT state 0x{data[0]:02X}") from None


class NmtSlave:
    """NMT state machine of one node (the drive / emulator side).

    After power-on (or a reset command) the node is in BOOTUP, must send the boot-up heartbeat
    (state 0x00) and then enters PRE_OPERATIONAL by itself (:meth:`boot`). PDOs are exchanged only
    in OPERATIONAL (``pdo_enabled``); in STOPPED only NMT and heartbeat are active.
    """

    def __init__(self, node_id: int):
        self.node_id = check_node_id(node_id)
        self.state = NmtState.BOOTUP

    def boot(self) -> NmtState:
        """Finish initialisation: BOOTUP -> PRE_OPERATIONAL (no effect in other states)."""
        if self.state == NmtState.BOOTUP:
            self.state = NmtState.PRE_OPERATIONAL
        return self.state

    def on_nmt(self, command, node_id: int) -> NmtState:
        """Apply an NMT command addressed to ``node_id`` (0 = all); others are ignored."""
        if node_id not in (NMT_ALL_NODES, self.node_id):
            return self.state
        cs = NmtCommand(command)
        if self.state == NmtState.BOOTUP:
            return self.state  # not yet initialised
        if cs == NmtCommand.START:
            self.state = NmtState.OPERATIONAL
        elif cs == NmtCommand.STOP:
            self.state = NmtState.STOPPED
        elif cs == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.state = NmtState.PRE_OPERATIONAL
        else:  # reset node / reset communication: re-initialise, send boot-up again
            self.state = NmtState.BOOTUP
        return self.state

    @property
    def pdo_enabled(self) -> bool:
        return self.state == NmtState.OPERATIONAL


class HeartbeatEvent(enum.Enum):
    NONE = "none"
    FIRST = "first"            # first heartbeat seen from this node
    BOOTUP = "bootup"          # node (re)booted: it lost its configuration and NMT state
    STATE_CHANGE = "state_change"
    TIMEOUT = "timeout"        # consumer time elapsed without a heartbeat (reported once)
    RECOVERED = "recovered"    # heartbeat seen again after a timeout


class HeartbeatConsumer:
    """Heartbeat consumer for one producer node (CiA 301 0x1016), with injected time.

    Call :meth:`on_heartbeat` for every heartbeat frame of the node and :meth:`poll` periodically;
    both return a :class:`HeartbeatEvent`. The node is ``alive`` from its first heartbeat until
    ``timeout_s`` passes without one (timing is inclusive: a gap of exactly ``timeout_s`` is ok).
    """

    def __init__(self, node_id: int, timeout_s: float):
        self.node_id = check_node_id(node_id)
        self.timeout_s = check_positive("timeout_s", timeout_s)
        self.state: NmtState | None = None
        self.last_seen: float | None = None
        self.timed_out = False
        self.bootups = 0
        self.timeouts = 0

    @property
    def alive(self) -> bool:
        return self.last_seen is not None and not self.timed_out

    def on_heartbeat(self, state, now: float) -> HeartbeatEvent:
        state = NmtState(state)
        prev, was_out, first = self.state, self.timed_out, self.last_seen is None
        self.state, self.last_seen, self.timed_out = state, now, False
        if state == NmtState.BOOTUP:
            self.bootups += 1
            return HeartbeatEvent.BOOTUP
        if first:
            return HeartbeatEvent.FIRST
        if was_out:
            return HeartbeatEvent.RECOVERED
        if state != prev:
            return HeartbeatEvent.STATE_CHANGE
        return HeartbeatEvent.NONE

    def poll(self, now: float) -> HeartbeatEvent:
        if self.last_seen is not None and not self.timed_out and now - self.last_seen > self.timeout_s:
            self.timed_out = True
            self.timeouts += 1
            return HeartbeatEvent.TIMEOUT
        return HeartbeatEvent.NONE
