"""The joint drives over CAN (standard CiA 301 / 402) on any python-can bus: three for the
thesis's arm, n for an arm from a URDF (one node a joint, in joint order).

:class:`CanDriveSet` is one python-can ``Bus`` with nodes 1..n (default 1..3) and implements both
:class:`~drivers.base.Encoder` and :class:`~drivers.base.Amplifier` (``Hardware(ds, ds)``).

Start-up (outside real time, :meth:`CanDriveSet.configure`, run by the first ``probe()`` /
``enable()`` and again for a node that rebooted): NMT pre-operational, then per node with the
``canopen`` library's SDO client (:mod:`drivers.canopen_config`): identity check (0x1000,
0x1018; a mismatch is :class:`~drivers.canopen_config.IdentityMismatch`), the PDO mapping of
the bus description (default: RPDO1 = 0x6040 + 0x6071, TPDO1 = 0x6064 + 0x606C, TPDO2 =
0x6041 + 0x6077, TPDOs on every SYNC), heartbeat, RPDO deadline, mode 10 (cyclic synchronous
torque, read back from 0x6061), and the torque limits 0x6072 / 0x6076 (:attr:`max_torque`,
:attr:`rated_torque`, N m per joint).

One control cycle on the bus (docs/protocols.md, docs/hil.md)::

    read():  drain old frames -> SYNC -> wait (deadline) for every TPDO of every node -> q, qd
    write(): RPDO1 per node: controlword + target torque (per mille of rated torque)

Freshness (docs/protocols.md, "Freshness"): a TPDO counts for this cycle only if it belongs to
this cycle's SYNC window, i.e. its bus timestamp (``msg.timestamp``: the kernel's / the
socketcand server's / the emulator's, on the wall clock) is at or after the instant this SYNC
was sent, and it is received before the next SYNC. A TPDO stamped before this SYNC (a set
delivered late) is never used. A node's sample is fresh when all its TPDOs of the window are in.

A cycle is closed by ``write()``: a ``read()`` with no ``write()`` since the last SYNC returns
the sample of that SYNC again (same sequence number) instead of sending a new SYNC, so every
SYNC delimits exactly one torque hold interval (what the lockstep emulator relies on). A read
never blocks longer than ``read_timeout``; a TPDO that misses its window leaves that joint's
previous value in place and the returned sequence number unchanged (stale data is visible).

``enable()`` runs NMT start and the CiA 402 arming sequence (shutdown -> switch on -> enable
operation, with fault reset) SYNC by SYNC; ``brake()`` sends quick stop (the drives stop and
engage their brakes), ``disable()`` disable voltage. Heartbeats are consumed (timeout ->
fault), EMCY frames are recorded and set :attr:`fault`. Nothing here ever re-arms a drive that
dropped out of operation enabled: that takes an explicit ``enable()``.

Conversions come from :class:`DriveCalibration` (counts per rad, zero offsets, rated torque), a
small dataclass with defaults, so a calibration procedure can load measured values later; the
calibration's rated torque must agree with the drive's 0x6076 within 25 % (a named error).
"""
from __future__ import annotations

import contextlib
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers import can_protocol as cp
from drivers import canopen_config as cc
from drivers import cia402
from drivers.base import Amplifier, Encoder, register
from firmware_py.errors import ConfigError, check_positive

#: encoder resolution of the default calibration: an 18-bit absolute encoder on each joint
ENCODER_COUNTS_PER_REV = 1 << 18
DEFAULT_COUNTS_PER_RAD = ENCODER_COUNTS_PER_REV / (2.0 * math.pi)
#: rated torque (0x6076) of the default calibration, N m per joint (1 per mille = rated / 1000)
DEFAULT_RATED_TORQUE = (100.0, 200.0, 100.0)

#: drives one set serves at most (the safety layer's joint count: firmware_py.safety.JOINTS_MAX)
MAX_JOINTS = 16


def _triple(field_name: str, value, *, positive: bool, n: int | None = None) -> tuple:
    """One finite number per joint (``n`` of them; None: 1..MAX_JOINTS, a scalar is 3)."""
    want = "three" if n in (None, 3) else str(n)
    try:
        vals = tuple(float(v) for v in (value if np.ndim(value) else (value,) * (n or 3)))
    except (TypeError, ValueError):
        raise ConfigError(field_name, value, f"{want} finite numbers") from None
    ok_len = len(vals) == n if n is not None else 1 <= len(vals) <= MAX_JOINTS
    if not ok_len or not all(math.isfinite(v) for v in vals) or (
            positive and not all(v > 0 for v in vals)):
        raise ConfigError(field_name, value, f"{want} finite numbers" + (" > 0" if positive
                                                                          else ""))
    return vals


@dataclass(frozen=True)
class DriveCalibration:
    """Counts <-> SI conversion of the drives (three for the thesis's arm; one entry per joint,
    every field the same length: :meth:`for_joints` sizes the defaults).

    q = (position_counts - zero_offset_counts) / counts_per_rad, qd = velocity_counts_s /
    counts_per_rad, torque_permille = 1000 tau / rated_torque. Defaults: 2^18 counts per joint
    revolution, zero offsets 0 (an uncalibrated arm), rated torques 100 / 200 / 100 N m.
    """

    counts_per_rad: tuple = (DEFAULT_COUNTS_PER_RAD,) * 3
    zero_offset_counts: tuple = (0.0, 0.0, 0.0)
    rated_torque: tuple = DEFAULT_RATED_TORQUE

    def __post_init__(self):
        cpr = _triple("counts_per_rad", self.counts_per_rad, positive=True)
        n = len(cpr)
        object.__setattr__(self, "counts_per_rad", cpr)
        object.__setattr__(self, "zero_offset_counts",
                           _triple("zero_offset_counts", self.zero_offset_counts, positive=False,
                                   n=n))
        object.__setattr__(self, "rated_torque", _triple("rated_torque", self.rated_torque,
                                                         positive=True, n=n))

    @property
    def joints(self) -> int:
        return len(self.counts_per_rad)

    @classmethod
    def for_joints(cls, n: int, rated_torque=None) -> "DriveCalibration":
        """The default calibration of ``n`` drives: 2^18 counts per revolution, zero offsets 0,
        ``rated_torque`` (N m per joint; default the PUMA's 100 / 200 / 100 for 3 joints)."""
        if n == 3 and rated_torque is None:
            return cls()
        if rated_torque is None:
            raise ConfigError("rated_torque", None, f"{n} rated torques (N m, one a drive)")
        return cls((DEFAULT_COUNTS_PER_RAD,) * n, (0.0,) * n, tuple(rated_torque))

    @classmethod
    def from_dict(cls, d: dict) -> "DriveCalibration":
        allowed = {"counts_per_rad", "zero_offset_counts", "rated_torque"}
        for k in d:
            if k not in allowed:
                raise ConfigError("calibration field", k, "one of " + ", ".join(sorted(allowed)))
        return cls(**d)

    def to_dict(self) -> dict:
        return {"counts_per_rad": list(self.counts_per_rad),
                "zero_offset_counts": list(self.zero_offset_counts),
                "rated_torque": list(self.rated_torque)}


@dataclass
class DriveStats:
    """Counters of one CanDriveSet (plain ints: cheap to update in the loop)."""

    syncs: int = 0
    tpdo_rx: int = 0
    tpdo_missing: int = 0      # TPDOs that did not arrive before the read deadline
    tpdo_late: int = 0         # TPDOs of an earlier SYNC window (late or stamped before this SYNC)
    tpdo_bad_length: int = 0   # TPDOs whose length is not the mapping's
    stale_reads: int = 0       # cycles with at least one missing TPDO
    rpdo_tx: int = 0
    torque_saturated: int = 0  # RxPDO torques clamped to the int16 per-mille range
    heartbeat_rx: int = 0
    heartbeat_timeouts: int = 0
    bootups: int = 0
    emcy_rx: int = 0
    other_rx: int = 0
    frames_tx: int = 0
    frames_rx: int = 0
    bus_errors: int = 0        # exceptions from the python-can bus (connection lost, ...)
    #                            and transport errors reported by it (garbled line, wedged parser)
    link_lost: int = 0         # of those: the connection itself gone (SocketcandBus.lost)
    configured: int = 0        # node configurations over SDO (boot, and after a reboot)
    config_ms: float = 0.0     # duration of the last configuration
    read_us_max: float = 0.0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class DriveError(RuntimeError):
    """A drive could not be brought into operation (fault that does not reset, timeout)."""


#: the calibration's rated torque may differ from the drive's 0x6076 by this factor at most
RATED_TORQUE_TOLERANCE = 0.25


class _TpdoSlot:
    """One TPDO the master receives: its joint, its bit in the node's mask, the codec and where
    the objects the master reads sit in the unpacked tuple (-1: not in this PDO)."""

    __slots__ = ("joint", "bit", "struct", "size", "pos", "vel", "sw", "tq", "every", "seen")

    def __init__(self, joint, bit, codec, every=1):
        self.joint, self.bit, self.struct, self.size = joint, bit, codec.struct, codec.size
        self.pos, self.vel = codec.slot(0x6064), codec.slot(0x606C)
        self.sw, self.tq = codec.slot(0x6041), codec.slot(0x6077)
        #: transmission type N: on every N-th SYNC (N > 1: not part of a cycle's sample, but
        #: overdue after N + 1 SYNCs without one); ``seen``: the SYNC count it last came in
        self.every, self.seen = int(every), 0


class _RpdoSlot:
    __slots__ = ("struct", "cw", "tq", "values", "msg")

    def __init__(self, codec, msg):
        self.struct, self.msg = codec.struct, msg
        self.cw, self.tq = codec.slot(0x6040), codec.slot(0x6071)
        self.values = [0] * len(codec.entries)


MODE_IDLE, MODE_ENABLED, MODE_BRAKED, MODE_DISABLED = "idle", "enabled", "braked", "disabled"
#: when a cycle's SYNC goes out. "read": read() sends it and waits for its TPDOs (the sample is
#: as fresh as it can be; the round trip must fit the read deadline, 0.8 T, and the RPDOs, which
#: act on arrival, go out in the rest of the period). "write": write() sends the next SYNC and
#: then the cycle's RPDOs in one write (the SYNC first, as it wins arbitration: the drives
#: sample while the RPDOs are on the bus), and the next read() collects its TPDOs: the round
#: trip has the whole period, and a torque acts about one period after its sample (in
#: lockstep exactly one period, from the next SYNC on). The default above 500 Hz
#: (canopen_config.default_sync_at).
SYNC_AT = ("read", "write")


def _open_bus(interface, channel, bitrate, bus_kwargs):
    """drivers.can_bus.open_bus (socketcand: its strict client; named errors)."""
    from drivers.can_bus import open_bus

    return open_bus(interface, channel, bitrate=bitrate, **dict(bus_kwargs or {}))


class CanDriveSet(Encoder, Amplifier):
    """Joint drives 1..n on one python-can bus: Encoder (TPDOs) + Amplifier (RPDOs); n = the
    node count (3 for the thesis's arm, the default node ids).

    ``nodes``: the bus description (:class:`drivers.canopen_config.NodeSpec` per joint; default:
    ``node_ids`` with our drive's EDS and the standard mapping). ``configure=False`` skips the
    SDO start-up (a drive already configured the same way). ``bus_timestamps=False`` measures
    the SYNC window by arrival (a bus whose timestamps are not on this host's wall clock).
    ``sync_at``: "read" or "write", when a cycle's SYNC goes out (:data:`SYNC_AT`)."""

    def __init__(self, bus=None, *, interface: str | None = None, channel=None,
                 bitrate: int | None = None, node_ids=cp.JOINT_NODE_IDS, nodes=None,
                 calibration: DriveCalibration | None = None, read_timeout: float = 0.004,
                 heartbeat_timeout: float = 0.35, enable_timeout: float = 2.0,
                 probe_timeout: float = 0.05, time_fn=time.monotonic, listeners=(),
                 bus_kwargs: dict | None = None, busy_wait: bool = False,
                 configure: bool = True, sdo_timeout: float = 0.5, bus_timestamps: bool = True,
                 sync_at: str = "read"):
        given_ids = nodes is None
        if nodes is None:
            ids = tuple(node_ids)
            if not 1 <= len(ids) <= MAX_JOINTS:
                raise ConfigError("node_ids", node_ids, f"1..{MAX_JOINTS} node ids (one a joint, "
                                  "in joint order)")
            ids = tuple(cp.check_node_id(n, "node_id") for n in ids)
            if len(set(ids)) != len(ids):
                raise ConfigError("node_ids", node_ids, "different node ids")
            nodes = cc.default_nodes(ids)
        nodes = tuple(nodes)
        nj = self.n = len(nodes)
        if not 1 <= nj <= MAX_JOINTS or len({n.node_id for n in nodes}) != nj:
            raise ConfigError("drivers.can.nodes", [n.node_id for n in nodes],
                              f"1..{MAX_JOINTS} nodes with different node ids (one a joint)")
        self.nodes = nodes
        self.node_ids = tuple(n.node_id for n in nodes)
        if calibration is None and nj != 3:    # the default calibration is the PUMA's 3 drives
            raise ConfigError("node_ids" if given_ids else "drivers.can.nodes",
                              list(self.node_ids), "3 nodes, or a DriveCalibration of "
                              f"{nj} drives (DriveCalibration.for_joints: their rated torques)")
        self.calibration = calibration or DriveCalibration()
        if self.calibration.joints != nj:
            raise ConfigError("calibration", f"{self.calibration.joints} drives",
                              f"{nj} (one a node of the drive set)")
        self.read_timeout = check_positive("read_timeout", read_timeout)
        self.heartbeat_timeout = check_positive("heartbeat_timeout", heartbeat_timeout)
        self.enable_timeout = check_positive("enable_timeout", enable_timeout)
        self.probe_timeout = check_positive("probe_timeout", probe_timeout)
        self.sdo_timeout = check_positive("sdo_timeout", sdo_timeout)
        self.time_fn = time_fn
        self.busy_wait = bool(busy_wait)
        if sync_at not in SYNC_AT:
            raise ConfigError("sync_at", sync_at, " or ".join(SYNC_AT) + " (when the SYNC goes "
                              "out: at read, or right after the cycle's RPDOs)")
        self.sync_at = sync_at
        self.bus_timestamps = bool(bus_timestamps)
        from drivers.can_bus import channel_name, guard_listener

        self.listeners = [guard_listener(lst) for lst in listeners]   # never raise into the loop
        # codecs of the mapping the start-up writes (checked here: 8 bytes, known objects)
        tx_codecs = [spec.tpdo_codecs() for spec in nodes]
        rx_codecs = [spec.rpdo_codecs() for spec in nodes]
        if bus is None:
            if interface is None:
                raise ConfigError("interface", None, "a python-can bus object or an interface name")
            bus = _open_bus(interface, channel, bitrate, bus_kwargs)
            self._owns_bus = True
        else:
            self._owns_bus = False
        self.bus = bus
        if hasattr(bus, "on_error"):       # drivers.can_bus.SocketcandBus: parse errors count here
            bus.on_error = self._bus_error
        self._channel = channel_name(bus, channel)
        self.stats = DriveStats()
        self.masters = [cia402.Cia402Master() for _ in range(nj)]
        hb = [self.heartbeat_timeout if s.heartbeat_ms is None else
              max(self.heartbeat_timeout, 3.5e-3 * s.heartbeat_ms) for s in nodes]
        self.heartbeats = [cp.HeartbeatConsumer(n, t) for n, t in zip(self.node_ids, hb)]
        self.statusword = [0] * nj
        self.state: list[cia402.State | None] = [None] * nj
        self.emcy: deque = deque(maxlen=64)       # (time, node, error_code, register)
        self.faults: list[str] = []
        self.mode = MODE_IDLE
        self.seq = -1
        self._need_sync = True
        self._sync_pending = False
        self._closed = False
        self.last_bus_error: str | None = None
        #: Encoder.bus_errors (the executive's BUS_ERROR): stats.bus_errors less the lost link
        #: (stats.link_lost: the DriveMonitor's EMULATOR_LOST, "link lost")
        self.bus_errors = 0
        self.do_configure = bool(configure)
        self._configured = [False] * nj
        self.identity: list[dict | None] = [None] * nj
        # per-joint conversion constants and state (preallocated)
        cal = self.calibration
        self._cpr = np.array(cal.counts_per_rad)
        self._inv_cpr = 1.0 / self._cpr
        self._zero = np.array(cal.zero_offset_counts)
        self._permille_per_nm = 1000.0 / np.array(cal.rated_torque)
        #: the drives' rated torque (0x6076) and max torque (0x6072 x rated), N m per joint:
        #: the calibration's values until the start-up has read them
        self.rated_torque = np.array(cal.rated_torque, float)
        self.max_torque = np.full(nj, np.nan)
        self.q = np.zeros(nj)
        self.qd = np.zeros(nj)
        self.torque_actual = np.zeros(nj)         # N m, from 0x6077 when mapped
        self.torque_actual_permille = [0] * nj    # 0x6077 as sent
        self._fresh = np.zeros(nj, dtype=bool)
        self._zero_tau = (0.0,) * nj
        self._mask = [0] * nj
        self._full = [0] * nj
        self._t_sync = 0.0
        self._node_index = {n: j for j, n in enumerate(self.node_ids)}
        self._tpdo = {}
        self._slow = []               # the TPDOs on every N-th SYNC (N > 1)
        self._t_sync_prev = 0.0       # the previous SYNC window's opening (a slow TPDO's grace)
        for j, (n, codecs, spec) in enumerate(zip(self.node_ids, tx_codecs, nodes)):
            for k, codec in enumerate(codecs):
                slot = _TpdoSlot(j, 1 << k, codec, spec.tpdo_every(k))
                self._tpdo[cp.tpdo_cob_id(n, k + 1)] = slot
                if slot.every == 1:
                    self._full[j] |= 1 << k
                else:
                    self._slow.append(slot)
        self._hb_ids = {cp.heartbeat_cob_id(n): j for j, n in enumerate(self.node_ids)}
        self._emcy_ids = {cp.emcy_cob_id(n): j for j, n in enumerate(self.node_ids)}
        self._sdo_ids = {cp.SDO_TX_BASE + n for n in self.node_ids}
        import can

        self._sync_msg = can.Message(arbitration_id=cp.SYNC_COB_ID, data=b"", is_extended_id=False)
        self._rpdo = [[_RpdoSlot(c, can.Message(arbitration_id=cp.rpdo_cob_id(n, k + 1),
                                                data=bytearray(c.size), is_extended_id=False))
                       for k, c in enumerate(codecs)]
                      for n, codecs in zip(self.node_ids, rx_codecs)]
        self._nmt_msg = can.Message(arbitration_id=cp.NMT_COB_ID, data=bytearray(cp.NMT_DLC),
                                    is_extended_id=False)
        # a cycle's RPDOs, in order: one write on a bus that takes a batch (socketcand)
        self._rpdo_msgs = [r.msg for slots in self._rpdo for r in slots]
        # SYNC first (it wins arbitration on the bus): the drives sample while the RPDOs follow
        self._sync_rpdo_msgs = [self._sync_msg] + self._rpdo_msgs

    # ---------------------------------------------------------------------------------- frames
    def _bus_error(self, exc) -> None:
        self.stats.bus_errors += 1
        if getattr(self.bus, "lost", None) is not None:
            self.stats.link_lost += 1
        else:
            self.bus_errors += 1
        if self.last_bus_error is None:
            self.last_bus_error = f"{type(exc).__name__}: {exc}".split("\n")[0][:200]

    def _recv(self, timeout: float):
        """bus.recv that never raises: a bus error counts and reads as 'nothing received'."""
        try:
            return self.bus.recv(timeout)
        except Exception as exc:  # noqa: BLE001 - can.CanError, OSError, serial errors
            self._bus_error(exc)
            if timeout:
                time.sleep(min(timeout, 0.001))
            return None

    def _stamp(self, msg, t: float) -> None:
        msg.timestamp = t
        msg.is_rx = False                  # logged as sent, on this bus's channel
        msg.channel = self._channel

    def _sent(self, msg) -> None:
        """A frame the bus took: counted and handed to the listeners (the CAN log)."""
        self.stats.frames_tx += 1
        for lst in self.listeners:
            lst.on_message_received(msg)

    def _send(self, msg) -> None:
        self._stamp(msg, time.time())
        try:
            self.bus.send(msg)
        except Exception as exc:  # noqa: BLE001 - the loop must not die on a bus error
            self._bus_error(exc)
            return
        self._sent(msg)

    def _send_all(self, msgs) -> None:
        """Frames in order; in one write where the bus takes a batch (a loopback round trip
        per frame costs ~25 us of a 1 ms cycle), else one by one. Same counting and logging."""
        batch = getattr(self.bus, "send_batch", None)
        if batch is None:
            for m in msgs:
                self._send(m)
            return
        t = time.time()
        for m in msgs:
            self._stamp(m, t)
        try:
            batch(msgs)
        except Exception as exc:  # noqa: BLE001 - the loop must not die on a bus error
            self._bus_error(exc)
            return
        for m in msgs:
            self._sent(m)

    def _send_nmt(self, command, node_id: int) -> None:
        cp.encode_nmt(self._nmt_msg.data, command, node_id)
        self._send(self._nmt_msg)

    def _dispatch(self, msg, in_cycle: bool) -> int:
        """Process one received frame; returns the joint index whose sample this TPDO completed
        in this SYNC window (else -1)."""
        st = self.stats
        st.frames_rx += 1
        for lst in self.listeners:
            lst.on_message_received(msg)
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            st.other_rx += 1
            return -1
        cid = msg.arbitration_id
        slot = self._tpdo.get(cid)
        if slot is not None:
            return self._on_tpdo(slot, msg, in_cycle)
        j = self._hb_ids.get(cid)
        if j is not None:
            self._on_heartbeat(j, msg)
            return -1
        j = self._emcy_ids.get(cid)
        if j is not None:
            try:
                e = cp.decode_emcy(msg.data)
            except cp.ProtocolError:
                st.other_rx += 1
                return -1
            st.emcy_rx += 1
            self.emcy.append((self.time_fn(), self.node_ids[j], e.error_code, e.error_register))
            if not e.is_reset:
                self._fault(f"node {self.node_ids[j]}: EMCY 0x{e.error_code:04X} "
                            f"({cp.emcy_error_class(e.error_code)}), register 0x{e.error_register:02X}")
            return -1
        st.other_rx += 1
        return -1

    def _on_tpdo(self, slot: _TpdoSlot, msg, in_cycle: bool) -> int:
        st = self.stats
        data = msg.data
        if len(data) != slot.size:
            st.tpdo_bad_length += 1
            return -1
        st.tpdo_rx += 1
        j = slot.joint
        # the SYNC window: stamped at or after this SYNC was sent, received before the next
        ts = msg.timestamp if self.bus_timestamps else 0.0
        if slot.every != 1:
            # on every N-th SYNC: lowest priority, so it may come after the read deadline; it
            # counts if it belongs to this window or the one before (never older)
            if (ts and ts < self._t_sync_prev) or (in_cycle and self._mask[j] & slot.bit):
                st.tpdo_late += 1
                return -1
            if in_cycle:
                self._mask[j] |= slot.bit
            slot.seen = self.stats.syncs
            self._unpack(slot, j, data)
            return -1
        if not in_cycle or (ts and ts < self._t_sync) or self._mask[j] & slot.bit:
            st.tpdo_late += 1
            return -1
        self._unpack(slot, j, data)
        m = self._mask[j] | slot.bit
        self._mask[j] = m
        return j if (m & self._full[j]) == self._full[j] else -1

    def _unpack(self, slot: _TpdoSlot, j: int, data) -> None:
        vals = slot.struct.unpack_from(data, 0)
        if slot.pos >= 0:
            self.q[j] = (vals[slot.pos] - self._zero[j]) * self._inv_cpr[j]
        if slot.vel >= 0:
            self.qd[j] = vals[slot.vel] * self._inv_cpr[j]
        if slot.tq >= 0:
            self.torque_actual_permille[j] = vals[slot.tq]
            self.torque_actual[j] = vals[slot.tq] / self._permille_per_nm[j]
        if slot.sw >= 0:
            self._set_status(j, vals[slot.sw])

    def _on_heartbeat(self, j: int, msg) -> None:
        st = self.stats
        try:
            state = cp.decode_heartbeat(msg.data)
        except cp.ProtocolError:
            st.other_rx += 1
            return
        st.heartbeat_rx += 1
        ev = self.heartbeats[j].on_heartbeat(state, self.time_fn())
        if ev == cp.HeartbeatEvent.BOOTUP:
            st.bootups += 1
            self._configured[j] = False     # it lost its mapping: configure it again
            if self.mode == MODE_ENABLED:
                self._fault(f"node {self.node_ids[j]}: rebooted (boot-up heartbeat) while enabled")
        elif ev == cp.HeartbeatEvent.STATE_CHANGE and self.mode == MODE_ENABLED and \
                state != cp.NmtState.OPERATIONAL:
            self._fault(f"node {self.node_ids[j]}: NMT state {state.name} while enabled")

    def _set_status(self, j: int, sw: int) -> None:
        self.statusword[j] = sw
        try:
            s = cia402.decode_statusword(sw)
        except cia402.UnknownStatusword:
            s = None
        prev = self.state[j]
        self.state[j] = s
        if self.mode == MODE_ENABLED and prev == cia402.State.OPERATION_ENABLED and \
                s != cia402.State.OPERATION_ENABLED:
            self._fault(f"node {self.node_ids[j]}: left operation enabled "
                        f"({s.value if s else f'statusword 0x{sw:04X}'})")

    def _fault(self, text: str) -> None:
        if len(self.faults) < 32:
            self.faults.append(text)

    @property
    def fault(self) -> str | None:
        """The first fault seen since the last enable() (None: all good)."""
        return self.faults[0] if self.faults else None

    def _drain(self) -> None:
        recv = self._recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            self._dispatch(msg, False)

    def _sync_cycle(self, timeout: float) -> bool:
        """SYNC, then collect this SYNC's TPDOs until all arrived or ``timeout`` passed."""
        self._open_window()
        self._send(self._sync_msg)
        self.stats.syncs += 1
        return self._collect(timeout)

    def _open_window(self) -> None:
        """Before a SYNC: older frames processed, heartbeats checked, the window opens."""
        self._drain()
        now = self.time_fn()
        for j, hb in enumerate(self.heartbeats):
            if hb.poll(now) == cp.HeartbeatEvent.TIMEOUT:
                self.stats.heartbeat_timeouts += 1
                self._fault(f"node {self.node_ids[j]}: heartbeat lost (> {hb.timeout_s:g} s)")
        self._fresh[:] = False
        mask = self._mask
        nj = self.n
        if nj == 3:
            mask[0] = mask[1] = mask[2] = 0
        else:
            for j in range(nj):
                mask[j] = 0
        self._t_sync_prev = self._t_sync
        self._t_sync = time.time()        # the window opens: the SYNC's bus time (wall clock)

    def _collect(self, timeout: float) -> bool:
        """The open window's TPDOs until every joint's sample is complete or ``timeout`` passed."""
        fresh = self._fresh
        nj = self.n
        t_start = time.perf_counter()
        deadline = t_start + timeout
        n_fresh = 0
        recv = self._recv
        busy = self.busy_wait
        late_budget = 4 * nj      # frames taken past the deadline (a flood cannot hold the loop)
        while n_fresh < nj:
            left = deadline - time.perf_counter()
            # past the deadline only what has already arrived is taken (a burst parsed together
            # must not lose its last frames to the clock)
            if left <= 0.0:
                late_budget -= 1
                if late_budget < 0:
                    break
            msg = recv(0.0 if busy or left <= 0.0 else left)
            if msg is None:
                if busy and left > 0.0:
                    continue
                break
            j = self._dispatch(msg, True)
            if j >= 0 and not fresh[j]:
                fresh[j] = True
                n_fresh += 1
        dt_us = (time.perf_counter() - t_start) * 1e6
        if dt_us > self.stats.read_us_max:
            self.stats.read_us_max = dt_us
        self._need_sync = False
        if self._slow:
            n_fresh -= self._overdue(fresh)
        if n_fresh < nj:
            self.stats.tpdo_missing += nj - n_fresh
            self.stats.stale_reads += 1
            return False
        return True

    def _overdue(self, fresh) -> int:
        """Nodes whose TPDO on every N-th SYNC has not come for N + 1 SYNCs: their sample is
        not fresh (its statusword is too old to act on). Returns how many were fresh."""
        syncs, k = self.stats.syncs, 0
        for slot in self._slow:
            if syncs - slot.seen > slot.every + 1 and fresh[slot.joint]:
                fresh[slot.joint] = False
                k += 1
        return k

    def restart_slow_tpdos(self) -> None:
        """A slow TPDO's N + 1 SYNCs start now (at enable: the drives start counting SYNCs)."""
        for slot in self._slow:
            slot.seen = self.stats.syncs

    # ------------------------------------------------------------------------------- Encoder
    def read(self, q_out, qd_out) -> int:
        if self._closed:
            pass
        elif self._sync_pending:          # sync_at "write": the SYNC went out with the RPDOs
            self._sync_pending = False
            if self._collect(self.read_timeout):
                self.seq += 1
        elif self._need_sync and self.sync_at == "read":
            if self._sync_cycle(self.read_timeout):
                self.seq += 1
        q_out[:] = self.q
        qd_out[:] = self.qd
        return self.seq

    # ----------------------------------------------------------------------------- Amplifier
    def _pack_rpdo(self, j: int, cw: int, torque) -> None:
        """Joint j's RPDOs (controlword, torque) into their messages; _send_all sends them."""
        for r in self._rpdo[j]:
            vals = r.values
            if r.cw >= 0:
                vals[r.cw] = cw
            if r.tq >= 0:
                t, flags = cp._clamp_int(torque, cp.INT16_MIN, cp.INT16_MAX, cp.SAT_TORQUE)
                vals[r.tq] = t
                if flags:
                    self.stats.torque_saturated += 1
            r.struct.pack_into(r.msg.data, 0, *vals)

    def _send_rpdos(self, tau) -> None:
        ppn = self._permille_per_nm
        for j in range(self.n):
            st = self.state[j]
            if self.mode == MODE_ENABLED:
                if st == cia402.State.OPERATION_ENABLED:
                    cw = cia402.CONTROLWORD_ENABLE_OPERATION
                    torque = tau[j] * ppn[j]
                else:  # dropped out: hold it off, never re-arm here
                    cw = self.masters[j].disarm(self.statusword[j])
                    torque = 0
            elif self.mode == MODE_BRAKED:
                cw, torque = cia402.CONTROLWORD_QUICK_STOP, 0
            else:
                cw, torque = cia402.CONTROLWORD_DISABLE_VOLTAGE, 0
            self.masters[j].last_controlword = cw
            self._pack_rpdo(j, cw, torque)
        self.stats.rpdo_tx += self.n
        if self.sync_at == "write":       # the next SYNC, then these RPDOs: one write
            self._open_window()
            self._send_all(self._sync_rpdo_msgs)
            self.stats.syncs += 1
            self._sync_pending = True
        else:
            self._send_all(self._rpdo_msgs)
            self._need_sync = True

    def write(self, tau) -> None:
        if self._closed:
            return
        self._send_rpdos(tau)

    # ------------------------------------------------------------------------- start-up (SDO)
    def configure(self, *, missing_ok: bool = False) -> list:
        """The standard start-up of every node not yet configured (outside real time): NMT
        pre-operational, identity, PDO mapping, heartbeat, RPDO deadline, mode and the torque
        limits over SDO with the canopen library, then the drive-set's own codecs take over.

        Returns per joint whether its node answered. A node that does not answer raises
        ConfigError('node_id', ...) unless ``missing_ok``; identity, mapping or mode refused:
        :class:`drivers.canopen_config.IdentityMismatch` / ``NodeConfigError`` (ConfigError)."""
        todo = [j for j in range(self.n) if not self._configured[j]]
        answered = [True] * self.n
        if not todo or not self.do_configure:
            self._configured = [True] * self.n
            return answered
        t0 = time.perf_counter()
        for j in todo:
            self._send_nmt(cp.NmtCommand.ENTER_PRE_OPERATIONAL, self.node_ids[j])
        with self._sdo_network() as net:
            for j in todo:
                spec = self.nodes[j]
                try:
                    ident, limits = cc.configure_node(net, spec, sdo_timeout=self.sdo_timeout)
                except cc.NodeConfigError as exc:
                    if "an SDO answer" in exc.allowed and exc.field.endswith("device_type"):
                        answered[j] = False        # silent from the first request on
                        continue
                    raise
                self.identity[j] = ident
                self._limits(j, limits)
                self._configured[j] = True
                self.stats.configured += 1
        self.stats.config_ms = (time.perf_counter() - t0) * 1e3
        if not all(answered) and not missing_ok:
            missing = [n for j, n in enumerate(self.node_ids) if not answered[j]]
            answering = [n for j, n in enumerate(self.node_ids) if answered[j]]
            raise ConfigError("node_id", missing[0], f"a drive that answers on the bus (SDO; "
                              f"answering: {', '.join(map(str, answering)) or 'none'})")
        return answered

    @contextlib.contextmanager
    def _sdo_network(self):
        """A canopen.Network on this bus with a notifier thread, for SDO outside real time;
        the frames that are not SDO answers go through the drive set's own dispatch."""
        import can
        import canopen
        from canopen.network import MessageListener

        net = canopen.Network(self.bus)
        sdo_ids = self._sdo_ids

        def others(msg):      # heartbeats, EMCY, boot-ups meanwhile: the drive set's own logic
            if msg.arbitration_id not in sdo_ids:
                self._dispatch(msg, False)
        notifier = can.Notifier(self.bus, [MessageListener(net), others], timeout=0.002)
        try:
            yield net
        finally:
            notifier.stop(1.0)

    def sdo_read(self, joint: int, index: int, subindex: int = 0):
        """One SDO upload from the drive of ``joint`` with the canopen library (between cycles,
        never in the loop); the value decoded per the node's EDS. Named ConfigError on an abort
        or no answer."""
        import canopen

        spec = self.nodes[joint]
        with self._sdo_network() as net:
            node = canopen.RemoteNode(spec.node_id, spec.od())
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
            var = node.sdo[index] if not hasattr(spec.od()[index], "subindices") else \
                node.sdo[index][subindex]
            return cc._sdo(f"sdo 0x{index:04X}:{subindex}", lambda: var.raw)

    def _limits(self, j: int, limits) -> None:
        cal = self.calibration.rated_torque[j]
        drive = limits.rated_torque
        if abs(cal - drive) > RATED_TORQUE_TOLERANCE * drive:
            raise ConfigError(f"calibration.rated_torque[{j}]", cal,
                              f"within {RATED_TORQUE_TOLERANCE:.0%} of node "
                              f"{self.node_ids[j]}'s rated torque 0x6076 = {drive:g} N m")
        self.rated_torque[j] = drive
        self.max_torque[j] = limits.max_torque

    # ------------------------------------------------------------------------- device control
    def enable(self) -> None:
        """Start-up if needed, NMT start + CiA 402 arming (with fault reset), one step per SYNC,
        bounded in time.

        Raises ConfigError('node_id', ...) if a node never answers, DriveError if the drives do
        not reach operation enabled within ``enable_timeout``.
        """
        self.configure()
        self.faults.clear()
        self.mode = MODE_IDLE
        for n in self.node_ids:
            self._send_nmt(cp.NmtCommand.START, n)
        self.restart_slow_tpdos()
        t_end = time.perf_counter() + self.enable_timeout
        seen = [False] * self.n
        answered = 0          # SYNCs since some node answered
        while True:
            complete = self._sync_cycle(self.probe_timeout)
            for j in range(self.n):
                seen[j] = seen[j] or self.state[j] is not None
            if complete and all(s == cia402.State.OPERATION_ENABLED for s in self.state):
                break
            answered += any(seen)
            # a node still silent while the others have answered 5 SYNCs is not there
            if time.perf_counter() > t_end or (answered > 5 and not all(seen)):
                missing = [n for j, n in enumerate(self.node_ids) if not seen[j]]
                if missing:
                    answering = [n for j, n in enumerate(self.node_ids) if seen[j]]
                    raise ConfigError("node_id", missing[0],
                                      f"a drive that answers on the bus (answering: "
                                      f"{', '.join(map(str, answering)) or 'none'})")
                raise DriveError("drives not operation enabled after "
                                 f"{self.enable_timeout:g} s: " + ", ".join(
                                     f"node {n}: {s.value if s else '?'}"
                                     for n, s in zip(self.node_ids, self.state)))
            # one arming step per drive, torque 0
            for j in range(self.n):
                if self.state[j] is None:
                    cw = cia402.CONTROLWORD_DISABLE_VOLTAGE
                else:
                    cw = self.masters[j].arm(self.statusword[j], reset_faults=True)
                self._pack_rpdo(j, cw, 0)
            self._send_all(self._rpdo_msgs)
            self.stats.rpdo_tx += self.n
        self.seq += 1           # the SYNC that showed all drives enabled is this cycle's sample
        self.mode = MODE_ENABLED
        self.faults.clear()
        if self.sync_at == "write":
            # every SYNC period carries the set-points from now on (writes send SYNC, RPDOs):
            # the first one holds torque 0, as the drives already do
            for j in range(self.n):
                self._pack_rpdo(j, cia402.CONTROLWORD_ENABLE_OPERATION, 0)
            self._send_all(self._rpdo_msgs)
            self.stats.rpdo_tx += self.n

    def probe(self, attempts: int = 10) -> list:
        """Pre-flight: the start-up (SDO), NMT start (PDOs on; the CiA 402 power stage stays
        off) and SYNCs until every node has answered with its TPDOs or ``attempts`` SYNCs
        passed. Returns, per joint, whether its drive answered. Sends no torque set-point."""
        answered = self.configure(missing_ok=True)
        for n in self.node_ids:
            self._send_nmt(cp.NmtCommand.START, n)
        self.restart_slow_tpdos()
        seen = [False] * self.n
        # the statusword may come on every N-th SYNC only: wait N SYNCs more
        for _ in range(int(attempts) + max((t.every for t in self._slow), default=1) - 1):
            self._sync_cycle(self.probe_timeout)
            for j in range(self.n):
                seen[j] = seen[j] or self.state[j] is not None
            if all(seen):
                break
        return [a and s for a, s in zip(answered, seen)]

    def brake(self) -> None:
        """Quick stop: zero torque, the drives stop and engage their brakes."""
        if self._closed:
            return
        self.mode = MODE_BRAKED
        self._send_rpdos(self._zero_tau)

    def disable(self) -> None:
        """Disable voltage: power stage off (brakes engaged), drives in switch on disabled."""
        if self._closed:
            return
        self.mode = MODE_DISABLED
        self._send_rpdos(self._zero_tau)

    @property
    def operation_enabled(self) -> bool:
        return all(s == cia402.State.OPERATION_ENABLED for s in self.state)

    def close(self) -> None:
        """Disable the drives, stop their PDOs (NMT stop) and release the bus. Idempotent."""
        if self._closed:
            return
        try:
            if self.mode != MODE_IDLE:
                self.disable()
            for n in self.node_ids:
                self._send_nmt(cp.NmtCommand.STOP, n)
        except Exception:  # noqa: BLE001 - the bus may already be gone; closing must not raise
            pass
        self._closed = True
        if self._owns_bus:
            try:
                self.bus.shutdown()
            except Exception:  # noqa: BLE001
                pass

    def describe(self) -> dict:
        return {"node_ids": list(self.node_ids), "calibration": self.calibration.to_dict(),
                "rated_torque": self.rated_torque.tolist(),
                "max_torque": [None if math.isnan(v) else v for v in self.max_torque],
                "identity": [None if i is None else {k: f"0x{v:08X}" for k, v in i.items()}
                             for i in self.identity],
                "mode": self.mode, "states": [s.value if s else None for s in self.state],
                "faults": list(self.faults),
                "emcy": [{"t": t, "node": n, "code": f"0x{c:04X}", "register": f"0x{r:02X}"}
                         for t, n, c, r in self.emcy],
                "stats": self.stats.as_dict()}


register("encoder", "can")(CanDriveSet)
register("amplifier", "can")(CanDriveSet)
