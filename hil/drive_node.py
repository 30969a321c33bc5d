"""One emulated CiA 402 joint drive: the object dictionary of its EDS, SDO server, NMT, PDOs.

:class:`DriveNode` is transport-free: frames in (:meth:`on_sdo`, :meth:`on_rpdo`,
:meth:`on_nmt`), frames out through the ``send(arb_id, data)`` it is given. The object
dictionary is the one of ``drivers/eds/firmware_py_drive.eds`` (parsed by
``canopen.import_od``), served by the ``canopen`` library's :class:`canopen.LocalNode` SDO server
(expedited and segmented transfers, abort codes: 0x06020000 no object, 0x06090011 no
sub-index, 0x06010002 read-only, 0x06070010 length, ...). What the drive adds (write callbacks):

* PDO communication and mapping parameters (0x1400-0x1BFF) are written in pre-operational
  only (else abort 0x08000022 "present device state"), by the CiA 301 procedure: a mapping is
  changed with its PDO invalid (COB-ID bit 31) and sub-index 0 at 0; mapped objects must be
  PDO-mappable in that direction with their own length (0x06040041), at most 64 bits
  (0x06040042); TPDO transmission types 1..240, RPDO 0..240 / 254 / 255 (0x06090030);
* 0x6060 accepts the modes 0x6502 lists (0 no mode, 10 cyclic synchronous torque), 0x6061
  shows it; the torque acts only in mode 10 and operation enabled;
* 0x1400:05 (RPDO1 event timer) is the RPDO deadline in ms: :meth:`deadline_periods`;
* 0x1017 heartbeat time, 0x605A quick-stop option, 0x6072 max torque, 0x6076 rated torque and
  0x607D software position limits act on the drive model.

At the NMT start transition :meth:`start_pdos` compiles one ``struct`` codec per valid PDO
from the mapping in force (:class:`drivers.can_protocol.PdoCodec`); the cyclic path then only
packs / unpacks into preallocated buffers. An RPDO of the wrong length is not processed:
EMCY 0x8210 (shorter than its mapping) or 0x8220 (longer), error register bit 4.
"""
from __future__ import annotations

from canopen import LocalNode
from canopen.sdo.exceptions import SdoAbortedError

from drivers import can_protocol as cp
from drivers import cia402
from drivers.canopen_config import DRIVE_EDS, load_od

ABORT_STATE = 0x08000022          # data cannot be transferred: present device state
ABORT_VALUE = 0x06090030          # invalid value for parameter
ABORT_VALUE_HIGH = 0x06090031
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
EMCY_PDO_LENGTH = 0x8210          # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
EMCY_SOFTWARE_LIMIT = 0x8612      # CiA 402: reference limit (software position limit 0x607D)
SUPPORTED_MODES = (0, 10)

#: drive attribute each mappable object reads from (TPDO) / writes to (RPDO)
TX_SOURCES = {0x1001: "error_register", 0x603F: "error_code", 0x6041: "statusword",
              0x6061: "mode", 0x6064: "position", 0x606C: "velocity", 0x6077: "torque_actual"}
RX_TARGETS = {0x6040: "controlword", 0x6071: "target_torque"}


class _Link:
    """The 'network' canopen's LocalNode sends its SDO responses through."""

    def __init__(self, send):
        self._send = send

    def send_message(self, can_id, data, remote=False):
        self._send(can_id, bytes(data))

    def subscribe(self, *args, **kwargs):
        pass

    def unsubscribe(self, *args, **kwargs):
        pass


class TxPdo:
    __slots__ = ("cob_id", "codec", "every", "count", "sources", "values", "buf")

    def __init__(self, cob_id, codec, every):
        self.cob_id, self.codec, self.every, self.count = cob_id, codec, every, 0
        self.sources = tuple(TX_SOURCES[i] for i, _ in codec.indices)
        self.values = [0] * len(self.sources)
        self.buf = bytearray(codec.size)


class RxPdo:
    __slots__ = ("cob_id", "codec", "synchronous", "targets", "pending")

    def __init__(self, cob_id, codec, trans_type):
        self.cob_id, self.codec = cob_id, codec
        self.synchronous = trans_type <= 240
        self.targets = tuple(RX_TARGETS[i] for i, _ in codec.indices)
        self.pending = None        # a synchronous RPDO's data, applied at the next SYNC


class DriveNode:
    """One drive (node id, joint index). ``factory``: {(index, sub): value} that differ from the
    EDS defaults for this drive (serial number, rated torque, ... : its 'DCF')."""

    def __init__(self, node_id: int, joint: int, send, factory: dict | None = None,
                 eds: str = DRIVE_EDS):
        self.node_id = node_id
        self.joint = joint
        self._send = send
        self.factory = dict(factory or {})
        self.od = load_od(eds, node_id)
        self.local = LocalNode(node_id, self.od)
        self.local._write_callbacks.clear()    # not canopen's heartbeat thread: ours, below
        self.local.add_write_callback(self._on_write)
        self.local.add_read_callback(self._on_read)
        self.local.sdo.network = _Link(send)
        self.rpdo_rx = self.rpdo_bad_length = self.saturated = self.emcy_tx = self.sdo_rx = 0
        self.faults: list[int] = []
        self.on_setpoint = None            # callback(node) after a controlword/torque change
        self.reboot()

    # ------------------------------------------------------------------------ parameters
    def _restore(self, lo: int, hi: int) -> None:
        ds = self.local.data_store
        for index in [i for i in ds if lo <= i <= hi]:
            del ds[index]
        for (index, sub), v in self.factory.items():
            if lo <= index <= hi:
                obj = self.od[index]
                obj = obj[sub] if hasattr(obj, "subindices") else obj
                ds.setdefault(index, {})[sub] = obj.encode_raw(v)

    def param(self, index: int, sub: int = 0) -> int:
        obj = self.od[index] if not hasattr(self.od[index], "subindices") else self.od[index][sub]
        return obj.decode_raw(self.local.get_data(index, sub))

    def reboot(self, communication_only: bool = False) -> None:
        """Power-on / NMT reset: parameters back to their power-on values, boot-up pending."""
        self._restore(0x1000, 0x1FFF)
        if not communication_only:
            self._restore(0x2000, 0xFFFF)
        self.nmt = cp.NmtSlave(self.node_id)
        self.drive = cia402.Cia402Drive(quick_stop_option=self.param(0x605A))
        self.mode = self.param(0x6060)
        self.controlword = 0
        self.target_torque = 0
        self.torque_actual = 0
        self.position = 0
        self.velocity = 0
        self.statusword = self.drive.statusword()
        self.error_register = 0
        self.length_error = False
        self.last_rpdo_time = None
        self.rpdo_since_sync = 0
        self.syncs_without_rpdo = 0
        self.tpdos: list[TxPdo] = []
        self.rpdos: dict[int, RxPdo] = {}
        self.next_hb = 0.0
        self.rated_nm = self.param(0x6076) / 1000.0
        self.max_permille = self.param(0x6072)
        self.limits = (self.param(0x607D, 1), self.param(0x607D, 2))
        self.hb_s = self.param(0x1017) / 1000.0
        self.deadline = self.param(0x1400, 5) / 1000.0

    @property
    def error_code(self) -> int:
        return self.drive.error_code & 0xFFFF

    @property
    def torque_enabled(self) -> bool:
        """Operation enabled in cyclic synchronous torque: the target torque acts."""
        return self.drive.torque_enabled and self.mode == 10

    # ------------------------------------------------------------------------ SDO
    def on_sdo(self, data) -> None:
        """An SDO request (0x600 + node): served in pre-operational and operational only."""
        if self.nmt.state not in (cp.NmtState.PRE_OPERATIONAL, cp.NmtState.OPERATIONAL):
            return
        if len(data) != 8:
            return
        self.sdo_rx += 1
        self.local.sdo.on_request(0x600 + self.node_id, bytearray(data), 0.0)

    def _on_read(self, index, subindex, od):
        if index in (0x6041, 0x6064, 0x606C, 0x6077, 0x6061, 0x1001, 0x603F):
            return getattr(self, TX_SOURCES[index])
        return None

    def _on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        if 0x1400 <= index <= 0x1BFF:
            if self.nmt.state != cp.NmtState.PRE_OPERATIONAL:
                raise SdoAbortedError(ABORT_STATE)
            if 0x1400 <= index <= 0x1403 or 0x1800 <= index <= 0x1803:
                self._check_comm(index, subindex, value)
                if index == 0x1400 and subindex == 5:
                    self.deadline = value / 1000.0          # the RPDO deadline, ms (0: off)
            elif 0x1600 <= index <= 0x1603 or 0x1A00 <= index <= 0x1A03:
                self._check_map(index, subindex, value)
            return
        if index == 0x6060:
            if value not in SUPPORTED_MODES:
                raise SdoAbortedError(ABORT_VALUE)
            self.mode = value
            self._setpoint()
        elif index == 0x605A:
            if not 0 <= value <= 8:
                raise SdoAbortedError(ABORT_VALUE)
            self.drive.quick_stop_option = value
        elif index == 0x1017:
            self.hb_s = value / 1000.0
        elif index == 0x607D and subindex in (1, 2):
            lo, hi = self.limits
            lo, hi = (value, hi) if subindex == 1 else (lo, value)
            if lo > hi:
                raise SdoAbortedError(ABORT_VALUE)
            self.limits = (lo, hi)
        elif index == 0x6040:
            self.controlword = value
            self._setpoint()
        elif index == 0x6071:
            self.target_torque = value
            self._setpoint()
        elif index == 0x6072:
            self.max_permille = value
            self._setpoint()
        elif index == 0x6076:
            if value <= 0:
                raise SdoAbortedError(ABORT_VALUE)
            self.rated_nm = value / 1000.0
            self._setpoint()

    def _setpoint(self) -> None:
        if self.on_setpoint is not None:
            self.on_setpoint(self)

    def _check_comm(self, index, subindex, value) -> None:
        tx = index >= 0x1800
        if subindex == 1:
            cur = self.param(index, 1)
            if value & 0x20000000 or value & 0x1FFFF800:
                raise SdoAbortedError(ABORT_VALUE)      # 11-bit identifiers only
            if not cur & 0x80000000 and not value & 0x80000000 and \
                    (cur & 0x7FF) != (value & 0x7FF):
                raise SdoAbortedError(ABORT_VALUE)      # id of a valid PDO cannot change
        elif subindex == 2:
            if tx and not 1 <= value <= 240:
                raise SdoAbortedError(ABORT_VALUE)
            if not tx and not (value <= 240 or value in (254, 255)):
                raise SdoAbortedError(ABORT_VALUE)
        elif tx and subindex in (3, 5, 6) and value != 0:
            raise SdoAbortedError(ABORT_VALUE)          # synchronous TPDOs only

    def _entry(self, value, rx: bool) -> int:
        """Bits of a mapping entry (0 for an empty one); aborts for objects we cannot map."""
        if value == 0:
            return 0
        index, sub, bits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        if index not in self.od:
            raise SdoAbortedError(0x06020000)
        obj = self.od[index]
        if hasattr(obj, "subindices"):
            if sub not in obj:
                raise SdoAbortedError(0x06090011)
            obj = obj[sub]
        elif sub != 0:
            raise SdoAbortedError(0x06090011)
        ok = obj.pdo_mappable and (obj.writable if rx else obj.readable) and bits == len(obj) \
            and index in (RX_TARGETS if rx else TX_SOURCES)
        if not ok:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)
        return bits

    def _check_map(self, index, subindex, value) -> None:
        rx = index < 0x1A00
        comm = index - 0x200
        if not self.param(comm, 1) & 0x80000000:
            raise SdoAbortedError(ABORT_STATE)          # disable the PDO first (bit 31)
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_VALUE_HIGH)
            bits = sum(self._entry(self.param(index, k), rx) for k in range(1, value + 1))
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        if self.param(index, 0) != 0:
            raise SdoAbortedError(ABORT_STATE)          # set sub-index 0 to 0 first
        self._entry(value, rx)

    # ------------------------------------------------------------------------ NMT, PDOs
    def start_pdos(self) -> None:
        """NMT start: compile the cyclic codecs from the mapping in force."""
        self.tpdos, self.rpdos = [], {}
        for m in range(4):
            for comm, mp, rx in ((0x1400 + m, 0x1600 + m, True), (0x1800 + m, 0x1A00 + m, False)):
                if comm not in self.od:
                    continue
                cob = self.param(comm, 1)
                if cob & 0x80000000:
                    continue
                n = self.param(mp, 0)
                entries = []
                for k in range(1, n + 1):
                    v = self.param(mp, k)
                    if v:
                        entries.append(cp.mapping_entry(v >> 16, (v >> 8) & 0xFF))
                codec = cp.PdoCodec(entries)
                if rx:
                    self.rpdos[cob & 0x7FF] = RxPdo(cob & 0x7FF, codec, self.param(comm, 2))
                else:
                    self.tpdos.append(TxPdo(cob & 0x7FF, codec, self.param(comm, 2)))

    def tpdo_ids(self) -> list:
        return [t.cob_id for t in self.tpdos]

    def on_rpdo(self, rx: RxPdo, data) -> bool:
        """A received RPDO: True if processed (length right). Synchronous ones are kept for the
        next SYNC (:meth:`apply_pending`)."""
        n = len(data)
        if n != rx.codec.size:
            self.rpdo_bad_length += 1
            self.length_error = True
            self.error_register |= cp.ERR_REG_COMMUNICATION
            self._emcy(EMCY_PDO_LENGTH if n < rx.codec.size else EMCY_PDO_LENGTH_EXCEEDED,
                       self.error_register)
            return False
        if self.length_error:
            self.length_error = False
            self.error_register &= ~cp.ERR_REG_COMMUNICATION
            self._emcy(cp.EMCY_NO_ERROR, self.error_register)
        self.rpdo_rx += 1
        self.rpdo_since_sync += 1
        if rx.synchronous:
            rx.pending = bytes(data)
            return True
        self._unpack(rx, data)
        return True

    def _unpack(self, rx: RxPdo, data) -> None:
        vals = rx.codec.struct.unpack_from(data, 0)
        for k, name in enumerate(rx.targets):
            setattr(self, name, vals[k])

    def apply_pending(self) -> bool:
        """At a SYNC: apply the synchronous RPDOs received since the last one."""
        applied = False
        for rx in self.rpdos.values():
            if rx.pending is not None:
                self._unpack(rx, rx.pending)
                rx.pending = None
                applied = True
        return applied

    def send_tpdos(self) -> None:
        """At a SYNC (operational): every TPDO whose transmission type divides the count."""
        for t in self.tpdos:
            t.count += 1
            if t.count < t.every:
                continue
            t.count = 0
            vals = t.values
            for k, name in enumerate(t.sources):
                vals[k] = getattr(self, name)
            t.codec.struct.pack_into(t.buf, 0, *vals)
            self._send(t.cob_id, t.buf)

    def _emcy(self, code: int, register: int) -> None:
        if self.nmt.state not in (cp.NmtState.OPERATIONAL, cp.NmtState.PRE_OPERATIONAL):
            return
        buf = bytearray(8)
        cp.encode_emcy(buf, code, register & 0xFF)
        self._send(cp.emcy_cob_id(self.node_id), buf)
        self.emcy_tx += 1

    def emcy(self, code: int, register: int) -> None:
        self.error_register = (self.error_register | register) if code else register
        self._emcy(code, self.error_register)

    def heartbeat(self) -> None:
        buf = bytearray(1)
        cp.encode_heartbeat(buf, self.nmt.state)
        self._send(cp.heartbeat_cob_id(self.node_id), buf)


def clamp32(v: int) -> int:
    return cp.INT32_MAX if v > cp.INT32_MAX else cp.INT32_MIN if v < cp.INT32_MIN else v


def clamp16(v: int) -> int:
    return cp.INT16_MAX if v > cp.INT16_MAX else cp.INT16_MIN if v < cp.INT16_MIN else v

