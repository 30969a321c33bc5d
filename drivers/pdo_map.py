"""One table of every frame on the joint-drive bus: the PDO mapping and the CiA 301 service
frames, field by field (object, bit position, length, sign, unit).

It is the single source of two things:

* the codecs: :attr:`Pdo.struct_format` is the ``struct`` format of a PDO's payload
  (little-endian, fields in mapping order), :attr:`Entry.mapping_word` the value a CiA 301
  mapping object (0x1600.. / 0x1A00..) holds for an entry;
* the DBC: ``python -m drivers.dbc > drivers/firmware_py.dbc`` builds it from this table with
  cantools (tests/test_dbc.py checks the committed file equals the generated text).

Standard mapping (CiA 402 cyclic synchronous torque, node ids 1..3)::

    RPDO1  0x200 + id  master -> drive  0x6040 controlword u16, 0x6071 target torque i16
    TPDO1  0x180 + id  drive -> master  0x6064 position actual i32, 0x606C velocity actual i32
    TPDO2  0x280 + id  drive -> master  0x6041 statusword u16, 0x6077 torque actual i16

Pure data and arithmetic: no I/O, importable from every layer above the foundations.
"""
from __future__ import annotations

from dataclasses import dataclass

#: the joint drives' node ids (joint j is node j)
NODE_IDS = (1, 2, 3)

_FMT = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
        (32, False): "I", (32, True): "i"}


@dataclass(frozen=True)
class Entry:
    """One field of a frame: a CANopen object (``index``/``subindex``; 0 for fields that are
    not objects, such as an SDO's command byte) of ``bits`` bits at bit ``start`` (little
    endian, bit 0 = LSB of byte 0). ``unit`` and ``choices`` are for the DBC."""

    name: str
    bits: int
    signed: bool = False
    index: int = 0
    subindex: int = 0
    unit: str = ""
    comment: str = ""
    choices: tuple = ()          # ((raw, name), ...)

    @property
    def struct_char(self) -> str | None:
        """The ``struct`` code of the field (None for lengths struct has no code for)."""
        return _FMT.get((self.bits, self.signed))

    @property
    def minimum(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def maximum(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1

    @property
    def mapping_word(self) -> int:
        """CiA 301 PDO mapping entry: index << 16 | subindex << 8 | length in bits."""
        return (self.index << 16) | (self.subindex << 8) | self.bits


# ------------------------------------------------------------------------- CiA 402 objects
CONTROLWORD = Entry("Controlword", 16, False, 0x6040, 0, "",
                    "Controlword 0x6040: bit0 switch on, 1 enable voltage, 2 quick stop (active "
                    "low), 3 enable operation, 7 fault reset (rising edge), 8 halt.")
STATUSWORD = Entry("Statusword", 16, False, 0x6041, 0, "",
                   "Statusword 0x6041: bit0 ready to switch on, 1 switched on, 2 operation "
                   "enabled, 3 fault, 4 voltage enabled, 5 quick stop, 6 switch on disabled, "
                   "7 warning, 9 remote, 10 target reached, 11 internal limit.")
POSITION_ACTUAL = Entry("PositionActual", 32, True, 0x6064, 0, "counts",
                        "Position actual value 0x6064.")
VELOCITY_ACTUAL = Entry("VelocityActual", 32, True, 0x606C, 0, "counts/s",
                        "Velocity actual value 0x606C.")
TARGET_TORQUE = Entry("TargetTorque", 16, True, 0x6071, 0, "permille",
                      "Target torque 0x6071 in per mille of rated torque (0x6076).")
TORQUE_ACTUAL = Entry("TorqueActual", 16, True, 0x6077, 0, "permille",
                      "Torque actual value 0x6077 in per mille of rated torque (0x6076).")
ERROR_REGISTER = Entry("ErrorRegister", 8, False, 0x1001, 0, "", "Error register 0x1001.")
ERROR_CODE = Entry("ErrorCode", 16, False, 0x603F, 0, "", "Error code 0x603F (last fault).")
MODES_OF_OPERATION = Entry("ModesOfOperation", 8, True, 0x6060, 0, "",
                           "Modes of operation 0x6060 (10 = cyclic synchronous torque).")
MODES_DISPLAY = Entry("ModesOfOperationDisplay", 8, True, 0x6061, 0, "",
                      "Modes of operation display 0x6061.")
MAX_TORQUE = Entry("MaxTorque", 16, False, 0x6072, 0, "permille",
                   "Max torque 0x6072 in per mille of rated torque (0x6076).")

#: every object a PDO may carry here, by index (the drive's EDS marks them PDO-mappable)
OBJECTS = {e.index: e for e in (ERROR_REGISTER, ERROR_CODE, CONTROLWORD, STATUSWORD,
                                MODES_OF_OPERATION, MODES_DISPLAY, POSITION_ACTUAL,
                                VELOCITY_ACTUAL, TARGET_TORQUE, MAX_TORQUE, TORQUE_ACTUAL)}
#: index -> (struct code, bits), e.g. {0x6064: ("i", 32), ...}
PDO_OBJECT_TYPES = {i: (e.struct_char, e.bits) for i, e in OBJECTS.items()}


@dataclass(frozen=True)
class Pdo:
    """A PDO of the standard mapping. ``direction`` is seen from the drive: ``"rx"`` (RPDO,
    master -> drive) or ``"tx"`` (TPDO, drive -> master)."""

    name: str
    number: int                  # 1..4
    direction: str               # "rx" | "tx"
    cob_base: int
    entries: tuple
    comment: str = ""

    def cob_id(self, node_id: int) -> int:
        return self.cob_base + node_id

    @property
    def dlc(self) -> int:
        return sum(e.bits for e in self.entries) // 8

    @property
    def struct_format(self) -> str:
        """``struct`` format of the payload, e.g. ``"<Hh"`` for RPDO1."""
        return "<" + "".join(e.struct_char for e in self.entries)

    @property
    def offsets(self) -> tuple:
        """Byte offset of each entry in the payload."""
        out, pos = [], 0
        for e in self.entries:
            out.append(pos // 8)
            pos += e.bits
        return tuple(out)

    @property
    def communication_index(self) -> int:
        """0x1400.. (RPDO) / 0x1800.. (TPDO) communication parameter object."""
        return (0x1400 if self.direction == "rx" else 0x1800) + self.number - 1

    @property
    def mapping_index(self) -> int:
        """0x1600.. (RPDO) / 0x1A00.. (TPDO) mapping parameter object."""
        return (0x1600 if self.direction == "rx" else 0x1A00) + self.number - 1


RPDO1 = Pdo("RPDO1", 1, "rx", 0x200, (CONTROLWORD, TARGET_TORQUE),
            "RxPDO1 (master -> drive): controlword and target torque. When it acts: "
            "docs/protocols.md, Timing.")
TPDO1 = Pdo("TPDO1", 1, "tx", 0x180, (POSITION_ACTUAL, VELOCITY_ACTUAL),
            "TPDO1 (drive -> master), sent on every SYNC: position and velocity actual.")
TPDO2 = Pdo("TPDO2", 2, "tx", 0x280, (STATUSWORD, TORQUE_ACTUAL),
            "TPDO2 (drive -> master), sent on every SYNC: statusword and torque actual.")

#: every PDO of the standard mapping
PDOS = (RPDO1, TPDO1, TPDO2)
#: the TPDOs a drive sends on each SYNC (the master waits for all of them)
TPDOS = tuple(p for p in PDOS if p.direction == "tx")
RPDOS = tuple(p for p in PDOS if p.direction == "rx")
#: the standard mapping as ((index, subindex), ...) per PDO, RPDOs and TPDOs in number order
STANDARD_RPDO = tuple(tuple((e.index, e.subindex) for e in p.entries) for p in RPDOS)
STANDARD_TPDO = tuple(tuple((e.index, e.subindex) for e in p.entries) for p in TPDOS)


# -------------------------------------------------------------------- CiA 301 service frames
@dataclass(frozen=True)
class Frame:
    """A fixed CiA 301 frame: ``cob_base`` (+ node id when ``per_node``), ``dlc`` bytes, sent
    by ``producer`` ("master" or "drive")."""

    name: str
    cob_base: int
    dlc: int
    producer: str
    per_node: bool
    entries: tuple = ()
    comment: str = ""

    def cob_id(self, node_id: int = 0) -> int:
        return self.cob_base + (node_id if self.per_node else 0)


NMT_COMMANDS = ((1, "Start"), (2, "Stop"), (128, "EnterPreOperational"), (129, "ResetNode"),
                (130, "ResetCommunication"))
NMT_STATES = ((0, "BootUp"), (4, "Stopped"), (5, "Operational"), (127, "PreOperational"))
#: SDO command specifiers (byte 0) of the expedited transfers and the abort
SDO_CLIENT_COMMANDS = ((0x20, "DownloadSegmentedInit"), (0x23, "Download4Bytes"),
                       (0x27, "Download3Bytes"), (0x2B, "Download2Bytes"),
                       (0x2F, "Download1Byte"), (0x40, "UploadRequest"), (0x80, "Abort"))
SDO_SERVER_COMMANDS = ((0x41, "UploadSegmentedInit"), (0x43, "Upload4Bytes"),
                       (0x47, "Upload3Bytes"), (0x4B, "Upload2Bytes"), (0x4F, "Upload1Byte"),
                       (0x60, "DownloadResponse"), (0x80, "Abort"))

_SDO_COMMENT = ("byte 0 command specifier, bytes 1..2 object index, byte 3 sub-index, bytes "
                "4..7 expedited data or abort code (segmented transfers reuse bytes 1..7 as "
                "data: decode those by the command byte).")


def _sdo_entries(prefix: str, choices) -> tuple:
    return (Entry(f"{prefix}_Command", 8, comment="SDO command specifier.", choices=choices),
            Entry(f"{prefix}_Index", 16, comment="Object index."),
            Entry(f"{prefix}_SubIndex", 8, comment="Object sub-index."),
            Entry(f"{prefix}_Data", 32, comment="Expedited data (little-endian) or SDO abort "
                  "code (e.g. 0x06020000 object does not exist, 0x06090011 sub-index does "
                  "not exist)."))


NMT = Frame("NMT", 0x000, 2, "master", False, (
    Entry("NMT_Command", 8, comment="NMT command specifier.", choices=NMT_COMMANDS),
    Entry("NMT_NodeId", 8, comment="Target node id, 0 = all nodes.", choices=((0, "AllNodes"),))),
    "NMT module control: command specifier and target node id (0 = all nodes).")
SYNC = Frame("SYNC", 0x080, 0, "master", False, (),
             "SYNC (no data). Each SYNC triggers the TPDOs of every operational drive.")
EMCY = Frame("EMCY", 0x080, 8, "drive", True, (
    Entry("EMCY_ErrorCode", 16, index=0x603F,
          comment="CiA 301/402 emergency error code (e.g. 0x2310 over-current, 0x3210 DC-link "
                  "over-voltage, 0x8130 heartbeat error, 0x8210 PDO length); 0x0000 = error "
                  "reset."),
    Entry("EMCY_ErrorRegister", 8, index=0x1001,
          comment="Error register 0x1001: bit0 generic, 1 current, 2 voltage, 3 temperature, "
                  "4 communication, 5 device profile, 7 manufacturer."),
    Entry("EMCY_Manufacturer", 40,
          comment="Manufacturer-specific error field, bytes 3..7 as a little-endian integer.")),
    "Emergency. Error code 0x0000 = error reset / no error.")
SDO_RX = Frame("SDO_Request", 0x600, 8, "master", True, _sdo_entries("SDO_Req", SDO_CLIENT_COMMANDS),
               "SDO request (client -> server, COB-ID 0x600 + node id): " + _SDO_COMMENT)
SDO_TX = Frame("SDO_Response", 0x580, 8, "drive", True, _sdo_entries("SDO_Resp", SDO_SERVER_COMMANDS),
               "SDO response (server -> client, COB-ID 0x580 + node id): " + _SDO_COMMENT)
HEARTBEAT = Frame("Heartbeat", 0x700, 1, "drive", True, (
    Entry("NMTState", 8, comment="NMT state of the node (bit 7, the node-guarding toggle, is "
          "0 in heartbeats).", choices=NMT_STATES),),
    "Heartbeat (NMT state), every producer time 0x1017.")

#: every fixed CiA 301 frame of the bus
SERVICES = (NMT, SYNC, EMCY, SDO_RX, SDO_TX, HEARTBEAT)
