"""The bus description and the standard start-up of CiA 402 drives (outside real time).

A node of the bus (:class:`NodeSpec`) names its node id, its EDS (or DCF), the PDO mapping the
master wants, the heartbeat, the RPDO deadline and the mode of operation, as ros2_canopen's
``bus.yml`` does. :func:`node_spec` validates one such table against the node's EDS (named
errors: an EDS that does not parse, a mapping over 8 bytes or of an object the EDS does not map,
a mode the EDS does not list in 0x6502). :func:`configure_node` runs the boot sequence with the
``canopen`` library's SDO client (expedited and segmented transfers):

1. read the identity (0x1000 device type, 0x1018 vendor id, product code, revision) and refuse
   a node that differs from the EDS / the table (:class:`IdentityMismatch`);
2. write the PDO mapping (CiA 301 procedure: disable, clear, map, count, enable), the heartbeat
   (0x1017), the RPDO deadline (0x1400:05) and the mode (0x6060, read back from 0x6061);
3. read max torque 0x6072 and rated torque 0x6076 (the drive's torque limits).

The drive must be pre-operational; the caller sends NMT start afterwards and runs its own
allocation-free cyclic codecs (:class:`drivers.can_protocol.PdoCodec`) on the mapping written.
"""
from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field

from drivers import can_protocol as cp
from firmware_py.errors import ConfigError

EDS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "eds")
#: the EDS of our drive (package data)
DRIVE_EDS = os.path.join(EDS_DIR, "firmware_py_drive.eds")

#: modes of operation (0x6060) by name, and their 0x6502 "supported drive modes" bit
MODES = {"none": 0, "pp": 1, "vl": 2, "pv": 3, "tq": 4, "hm": 6, "ip": 7, "csp": 8, "csv": 9,
         "cst": 10}
MODE_BITS = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}
MODE_CST = 10


class EdsError(ConfigError):
    """An EDS / DCF that is missing or does not parse."""


class IdentityMismatch(ConfigError):
    """A node whose identity (0x1000, 0x1018) differs from the bus description."""


class NodeConfigError(ConfigError):
    """A node that refused its configuration over SDO (abort code named)."""


@functools.lru_cache(maxsize=64)
def _load_od(path: str, node_id: int, mtime: float):
    import canopen

    return canopen.import_od(path, node_id)


def load_od(path: str, node_id: int, field: str = "eds"):
    """The canopen ObjectDictionary of an EDS/DCF for ``node_id`` (cached; EdsError if bad)."""
    if not isinstance(path, str) or not os.path.isfile(path):
        raise EdsError(field, path, "an existing EDS or DCF file")
    try:
        od = _load_od(os.path.abspath(path), node_id, os.path.getmtime(path))
    except Exception as exc:  # noqa: BLE001 - configparser, KeyError, ValueError, ...
        raise EdsError(field, path, f"an EDS / DCF that parses ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0][:160] if str(exc) else ''})") from None
    if len(od) == 0 or 0x1000 not in od or 0x1018 not in od:
        raise EdsError(field, path, "an EDS / DCF with the CiA 301 objects 0x1000 and 0x1018")
    return od


def _default(od, index, sub=None):
    obj = od[index] if sub is None else od[index][sub]
    v = obj.value if obj.value is not None else obj.default
    return v


@dataclass(frozen=True)
class NodeSpec:
    """One node of the bus description (validated against its EDS)."""

    node_id: int
    eds: str = DRIVE_EDS
    rpdo: tuple = cp.STANDARD_RPDO      # per RPDO: ((index, subindex), ...)
    tpdo: tuple = cp.STANDARD_TPDO
    mode: int = MODE_CST
    heartbeat_ms: int | None = None     # None: keep the drive's 0x1017
    rpdo_timeout_ms: int | None = None  # None: keep the drive's 0x1400:05
    identity: dict = field(default_factory=dict)   # expected 0x1000 / 0x1018 values
    field: str = "drivers.can.nodes"
    #: per TPDO its CiA 301 transmission type 1..240: sent on every N-th SYNC (() = all 1)
    tpdo_transmission: tuple = ()

    def tpdo_every(self, k: int) -> int:
        """TPDO ``k``'s transmission type (1: every SYNC)."""
        return self.tpdo_transmission[k] if k < len(self.tpdo_transmission) else 1

    def od(self):
        return load_od(self.eds, self.node_id, f"{self.field}.eds")

    def rpdo_codecs(self) -> list:
        return [cp.PdoCodec([_entry(self.od(), i, s) for i, s in pdo], f"{self.field}.rpdo[{k}]")
                for k, pdo in enumerate(self.rpdo)]

    def tpdo_codecs(self) -> list:
        return [cp.PdoCodec([_entry(self.od(), i, s) for i, s in pdo], f"{self.field}.tpdo[{k}]")
                for k, pdo in enumerate(self.tpdo)]


def _entry(od, index, sub):
    from canopen import objectdictionary as odm

    var = od[index] if sub == 0 and isinstance(od[index], odm.ODVariable) else od[index][sub]
    signed = var.data_type in (odm.INTEGER8, odm.INTEGER16, odm.INTEGER32)
    return (index, sub, len(var), signed)


IDENTITY_KEYS = {"device_type": (0x1000, None), "vendor_id": (0x1018, 1),
                 "product_code": (0x1018, 2), "revision": (0x1018, 3)}


def _int_or_hex(f, v):
    if isinstance(v, str):
        try:
            return int(v, 0)
        except ValueError:
            pass
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f, v, "an integer (or a string like \"0x6040\")")
    return v


def _object_ref(f, v):
    """'0x6040', '0x6040:0', 0x6040 or [0x6040, 0] -> (index, subindex)."""
    if isinstance(v, str) and ":" in v:
        a, _, b = v.partition(":")
        return (_int_or_hex(f, a), _int_or_hex(f, b))
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return (_int_or_hex(f, v[0]), _int_or_hex(f, v[1]))
    return (_int_or_hex(f, v), 0)


def _check_mapping(od, pdos, field_name: str, rx: bool) -> tuple:
    if not isinstance(pdos, (list, tuple)) or not 1 <= len(pdos) <= 4:
        raise ConfigError(field_name, pdos, "a list of 1 to 4 PDOs, each a list of objects")
    out = []
    for k, pdo in enumerate(pdos):
        f = f"{field_name}[{k}]"
        if not isinstance(pdo, (list, tuple)) or not pdo:
            raise ConfigError(f, pdo, "a non-empty list of objects such as \"0x6040\"")
        refs = tuple(_object_ref(f, x) for x in pdo)
        bits = 0
        for i, s in refs:
            try:
                var = od[i] if s == 0 and not hasattr(od[i], "subindices") else od[i][s]
            except (KeyError, TypeError):
                raise ConfigError(f, f"0x{i:04X}:{s}", "an object of the node's EDS") from None
            if not var.pdo_mappable or (rx and not var.writable) or (not rx and not var.readable):
                raise ConfigError(f, f"0x{i:04X}:{s}", "an object the EDS maps into a "
                                  + ("RPDO (writable, PDOMapping=1)" if rx else
                                     "TPDO (readable, PDOMapping=1)"))
            bits += len(var)
        if bits > 64:
            raise ConfigError(f, [f"0x{i:04X}" for i, _ in refs],
                              f"at most 8 bytes (64 bits) per PDO; this mapping has {bits} bits")
        out.append(refs)
    return tuple(out)


REQUIRED_RX = ((0x6040, 0), (0x6071, 0))
REQUIRED_TX = ((0x6041, 0), (0x6064, 0), (0x606C, 0))
NODE_KEYS = ("node_id", "eds", "dcf", "rpdo", "tpdo", "mode", "heartbeat_ms", "rpdo_timeout_ms",
             "identity", "tpdo_transmission")
#: objects the controller needs from every SYNC: their TPDO must have transmission type 1
EVERY_SYNC_TX = ((0x6064, 0), (0x606C, 0))


def node_spec(table: dict, field_name: str = "drivers.can.nodes[0]",
              base_dir: str | None = None) -> NodeSpec:
    """Validate one node table of the bus description (see module docstring)."""
    if not isinstance(table, dict):
        raise ConfigError(field_name, table, "a table with node_id, eds, rpdo, tpdo, mode, ...")
    for k in table:
        if k not in NODE_KEYS:
            raise ConfigError(f"{field_name}.{k}", table[k], "a known key: " + ", ".join(NODE_KEYS))
    if "node_id" not in table:
        raise ConfigError(f"{field_name}.node_id", None, "a value (required)")
    nid = cp.check_node_id(table["node_id"], f"{field_name}.node_id")
    if "eds" in table and "dcf" in table:
        raise ConfigError(f"{field_name}.dcf", table["dcf"], "either eds or dcf, not both")
    key = "dcf" if "dcf" in table else "eds"
    path = table.get(key, DRIVE_EDS)
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{field_name}.{key}", path, "a file path")
    if base_dir and not os.path.isabs(path) and not os.path.exists(path):
        path = os.path.join(base_dir, path)
    od = load_od(path, nid, f"{field_name}.{key}")
    rpdo = _check_mapping(od, table.get("rpdo", [list(p) for p in cp.STANDARD_RPDO]),
                          f"{field_name}.rpdo", True)
    tpdo = _check_mapping(od, table.get("tpdo", [list(p) for p in cp.STANDARD_TPDO]),
                          f"{field_name}.tpdo", False)
    n_rx = sum(1 for m in range(4) if 0x1400 + m in od)
    n_tx = sum(1 for m in range(4) if 0x1800 + m in od)
    if len(rpdo) > n_rx or len(tpdo) > n_tx:
        raise ConfigError(f"{field_name}.{'rpdo' if len(rpdo) > n_rx else 'tpdo'}",
                          len(rpdo) if len(rpdo) > n_rx else len(tpdo),
                          f"at most the {n_rx} RPDOs / {n_tx} TPDOs the EDS has")
    flat_rx = {r for p in rpdo for r in p}
    flat_tx = {r for p in tpdo for r in p}
    for r in REQUIRED_RX:
        if r not in flat_rx:
            raise ConfigError(f"{field_name}.rpdo", [[f"0x{i:04X}" for i, _ in p] for p in rpdo],
                              f"a mapping with 0x{r[0]:04X} (the master needs controlword and "
                              "target torque)")
    for r in REQUIRED_TX:
        if r not in flat_tx:
            raise ConfigError(f"{field_name}.tpdo", [[f"0x{i:04X}" for i, _ in p] for p in tpdo],
                              f"a mapping with 0x{r[0]:04X} (the master needs statusword, "
                              "position and velocity)")
    mode = table.get("mode", "cst")
    if isinstance(mode, str):
        if mode.lower() not in MODES:
            raise ConfigError(f"{field_name}.mode", mode, "a mode: " + ", ".join(MODES)
                              + " (or its 0x6060 number)")
        mode = MODES[mode.lower()]
    if isinstance(mode, bool) or not isinstance(mode, int) or not -128 <= mode <= 127:
        raise ConfigError(f"{field_name}.mode", mode, "a mode name or an int8 0x6060 value")
    supported = _default(od, 0x6502) if 0x6502 in od else None
    if supported is None or mode not in MODE_BITS or not (int(supported) >> MODE_BITS[mode]) & 1:
        raise ConfigError(f"{field_name}.mode", mode, "a mode the EDS lists in 0x6502 (supported "
                          f"drive modes = {'absent' if supported is None else hex(supported)})")
    if mode != MODE_CST:
        raise ConfigError(f"{field_name}.mode", mode, "cst (10): the joint controllers command "
                          "torque (cyclic synchronous torque)")
    hb = table.get("heartbeat_ms")
    if hb is not None and (isinstance(hb, bool) or not isinstance(hb, int) or not 1 <= hb <= 65535):
        raise ConfigError(f"{field_name}.heartbeat_ms", hb, "an integer 1..65535 (ms, 0x1017)")
    rt = table.get("rpdo_timeout_ms")
    if rt is not None and (isinstance(rt, bool) or not isinstance(rt, int) or not 0 <= rt <= 65535):
        raise ConfigError(f"{field_name}.rpdo_timeout_ms", rt,
                          "an integer 0..65535 (ms, 0x1400:05 RPDO deadline, 0 = off)")
    ident = table.get("identity", {})
    if not isinstance(ident, dict):
        raise ConfigError(f"{field_name}.identity", ident, "a table of " + ", ".join(IDENTITY_KEYS))
    expected = {}
    for k, v in ident.items():
        if k not in IDENTITY_KEYS:
            raise ConfigError(f"{field_name}.identity.{k}", v, "one of " + ", ".join(IDENTITY_KEYS))
        iv = _int_or_hex(f"{field_name}.identity.{k}", v)
        if not 0 <= iv <= 0xFFFFFFFF:
            raise ConfigError(f"{field_name}.identity.{k}", v, "an unsigned 32-bit value")
        expected[k] = iv
    trans = _check_transmission(table.get("tpdo_transmission"), tpdo,
                                f"{field_name}.tpdo_transmission")
    return NodeSpec(node_id=nid, eds=path, rpdo=rpdo, tpdo=tpdo, mode=mode, heartbeat_ms=hb,
                    rpdo_timeout_ms=rt, identity=expected, field=field_name,
                    tpdo_transmission=trans)


def _check_transmission(v, tpdo, field_name: str) -> tuple:
    """``tpdo_transmission``: one CiA 301 synchronous transmission type (1..240: on every N-th
    SYNC) per TPDO; a TPDO with position or velocity must be 1 (the controller reads them
    every cycle). Absent: every TPDO on every SYNC."""
    if v is None:
        return ()
    if not isinstance(v, (list, tuple)) or len(v) != len(tpdo) or any(
            isinstance(x, bool) or not isinstance(x, int) or not 1 <= x <= 240 for x in v):
        raise ConfigError(field_name, v, f"{len(tpdo)} integers 1..240 (one a TPDO: sent on "
                          "every N-th SYNC)")
    for k, (every, refs) in enumerate(zip(v, tpdo)):
        if every != 1 and any(r in refs for r in EVERY_SYNC_TX):
            raise ConfigError(f"{field_name}[{k}]", every, "1 (this TPDO carries position or "
                              "velocity, which the controller reads on every SYNC)")
    return tuple(int(x) for x in v)


#: above this rate the standard mapping's TPDO2 (statusword, torque actual) goes out on every
#: N-th SYNC only, N = ceil(rate / STATUS_RATE_HZ): the SYNC and six TPDOs of three drives take
#: up to 745 us at 1 Mbit/s, more than the read deadline of a 1 kHz cycle (docs/protocols.md)
FULL_TPDO_MAX_HZ = 500.0
STATUS_RATE_HZ = 100.0


def status_transmission(rate_hz: float | None) -> int:
    """The standard mapping's TPDO2 transmission type at ``rate_hz`` (1 up to 500 Hz; 1 kHz:
    10, the statusword at 100 Hz). EMCY reports a drive fault at once whatever this is."""
    if rate_hz is None or rate_hz <= FULL_TPDO_MAX_HZ:
        return 1
    return min(240, math.ceil(rate_hz / STATUS_RATE_HZ))


def default_nodes(node_ids=cp.JOINT_NODE_IDS, rate_hz: float | None = None) -> tuple:
    """The bus of the old ``node_ids`` key: our drive's EDS and the standard mapping per node;
    at ``rate_hz`` over 500 Hz TPDO2 on every N-th SYNC (:func:`status_transmission`)."""
    every = status_transmission(rate_hz)
    trans = () if every == 1 else (1, every)
    return tuple(NodeSpec(node_id=cp.check_node_id(n), field=f"drivers.can.nodes[{j}]",
                          tpdo_transmission=trans)
                 for j, n in enumerate(node_ids))


#: above this control rate the SYNC goes out right after the cycle's RPDOs (default_sync_at)
SYNC_AT_WRITE_ABOVE_HZ = 500.0


def default_sync_at(rate_hz: float | None, sync_at: str = "auto") -> str:
    """When a cycle's SYNC goes out (drivers.can_drives.SYNC_AT): "auto" is "read" up to
    500 Hz (the sample as fresh as it can be; every 200 Hz figure) and "write" above it, where
    the SYNC -> TPDO round trip needs the whole period (docs/protocols.md)."""
    if sync_at != "auto":
        return sync_at
    return "write" if rate_hz is not None and rate_hz > SYNC_AT_WRITE_ABOVE_HZ else "read"


def pdo_dlcs(spec: NodeSpec) -> tuple:
    """(TPDO DLCs, RPDO DLCs) of a node's mapping (from its EDS's object sizes)."""
    return (tuple(c.size for c in spec.tpdo_codecs()), tuple(c.size for c in spec.rpdo_codecs()))


#: the heartbeat period assumed for a node that keeps its drive's 0x1017 (our drive's EDS: 100 ms)
DEFAULT_HEARTBEAT_S = 0.1


def bus_load(specs, rate_hz: float, bitrate: int) -> dict:
    """:func:`drivers.can_timing.cycle_load` of a bus description (the PDO mappings, node count
    and heartbeats of ``specs``) at the control rate and bit rate."""
    from drivers.can_timing import cycle_load

    nodes = []
    for sp in specs:
        tx, rx = pdo_dlcs(sp)
        tx = tuple(d if sp.tpdo_every(k) == 1 else (d, sp.tpdo_every(k))
                   for k, d in enumerate(tx))
        hb = DEFAULT_HEARTBEAT_S if sp.heartbeat_ms is None else sp.heartbeat_ms / 1000.0
        nodes.append((tx, rx, hb))
    return cycle_load(nodes, rate_hz, bitrate=bitrate)


def check_bus_load(specs, rate_hz: float, bitrate: int, field_name: str = "drivers.can"):
    """The load of :func:`bus_load`; a ConfigError if one cycle's frames cannot fit the period
    (the load without stuff bits over 100 %), naming the highest rate that fits."""
    r = bus_load(specs, rate_hz, bitrate)
    if r["nominal_pct"] > 100.0:
        raise ConfigError(field_name, f"{r['nodes']} nodes at {rate_hz:g} Hz and {bitrate} bit/s "
                          f"({r['nominal_pct']:.1f} % bus load without stuff bits)",
                          f"at most 100 %: a rate <= {r['max_rate_hz']['nominal']:.0f} Hz "
                          f"(<= {r['max_rate_hz']['worst']:.0f} Hz with worst-case stuffing), "
                          "fewer or smaller PDOs, or a second bus")
    return r


def expected_identity(spec: NodeSpec) -> dict:
    """The identity the node must report: the table's values, else the EDS's defaults (a
    0x1018 sub-index whose EDS default is 0 is not checked, e.g. the serial number)."""
    od = spec.od()
    out = {}
    for k, (i, s) in IDENTITY_KEYS.items():
        if k in spec.identity:
            out[k] = spec.identity[k]
            continue
        try:
            v = _default(od, i, s)
        except KeyError:
            continue
        if isinstance(v, int) and v != 0:
            out[k] = v
    return out


# ----------------------------------------------------------------------------- boot (SDO)
@dataclass
class NodeLimits:
    """What the boot read back: the drive's torque limits, in its own units and in N m."""

    max_torque_permille: int
    rated_torque_mnm: int

    @property
    def rated_torque(self) -> float:
        return self.rated_torque_mnm / 1000.0

    @property
    def max_torque(self) -> float:
        return self.max_torque_permille * self.rated_torque_mnm / 1e6


def _sdo(field_name, fn, *args):
    from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

    try:
        return fn(*args)
    except SdoAbortedError as exc:
        raise NodeConfigError(field_name, f"abort 0x{exc.code:08X}",
                              f"a drive that accepts this over SDO ({exc})") from None
    except SdoCommunicationError as exc:
        raise NodeConfigError(field_name, str(exc), "an SDO answer from the node") from None


def check_identity(remote, spec: NodeSpec) -> dict:
    """Upload 0x1000 and 0x1018:1..4; IdentityMismatch naming the first differing field."""
    got = {}
    for k, (i, s) in IDENTITY_KEYS.items():
        var = remote.sdo[i] if s is None else remote.sdo[i][s]
        got[k] = _sdo(f"{spec.field}.identity.{k}", lambda v=var: v.raw)
    try:
        got["serial"] = remote.sdo[0x1018][4].raw
    except Exception:  # noqa: BLE001 - optional sub-index
        pass
    for k, v in expected_identity(spec).items():
        if got.get(k) != v:
            raise IdentityMismatch(f"{spec.field}.identity.{k}", f"0x{got.get(k, 0):08X}",
                                   f"0x{v:08X} (node {spec.node_id} reports another device: "
                                   f"vendor 0x{got.get('vendor_id', 0):08X}, product "
                                   f"0x{got.get('product_code', 0):08X})")
    return got


def _write_pdo(maps, number, refs, cob, trans_type, event_timer=None):
    m = maps[number]
    m.clear()
    for i, s in refs:
        m.add_variable(i, s)
    m.cob_id = cob
    m.enabled = True
    m.trans_type = trans_type
    m.event_timer = event_timer
    m.inhibit_time = None
    m.sync_start_value = None
    m.save()


def configure_node(network, spec: NodeSpec, *, sdo_timeout: float = 0.5) -> tuple:
    """The boot sequence of one pre-operational node over ``network`` (a canopen.Network whose
    notifier runs). Returns (identity dict, NodeLimits)."""
    import canopen

    remote = canopen.RemoteNode(spec.node_id, spec.od())
    network.add_node(remote)
    remote.sdo.RESPONSE_TIMEOUT = sdo_timeout
    try:
        ident = check_identity(remote, spec)
        f = spec.field

        def step(what, fn):
            _sdo(f"{f}.{what}", fn)
        for k, refs in enumerate(spec.rpdo, 1):
            trans = 255        # asynchronous: applied on arrival (docs/protocols.md, Timing)
            step(f"rpdo[{k - 1}]", lambda k=k, refs=refs: _write_pdo(
                remote.rpdo, k, refs, cp.rpdo_cob_id(spec.node_id, k), trans))
        for k in range(len(spec.rpdo) + 1, 5):
            if 0x1400 + k - 1 in spec.od():
                step(f"rpdo[{k - 1}]", lambda k=k: _disable(remote.sdo[0x1400 + k - 1][1]))
        for k, refs in enumerate(spec.tpdo, 1):
            step(f"tpdo[{k - 1}]", lambda k=k, refs=refs: _write_pdo(
                remote.tpdo, k, refs, cp.tpdo_cob_id(spec.node_id, k), spec.tpdo_every(k - 1)))
        for k in range(len(spec.tpdo) + 1, 5):
            if 0x1800 + k - 1 in spec.od():
                step(f"tpdo[{k - 1}]", lambda k=k: _disable(remote.sdo[0x1800 + k - 1][1]))
        if spec.rpdo_timeout_ms is not None:
            step("rpdo_timeout_ms", lambda: setattr(remote.sdo[0x1400][5], "raw",
                                                    spec.rpdo_timeout_ms))
        if spec.heartbeat_ms is not None:
            step("heartbeat_ms", lambda: setattr(remote.sdo[0x1017], "raw", spec.heartbeat_ms))
        step("mode", lambda: setattr(remote.sdo[0x6060], "raw", spec.mode))
        shown = _sdo(f"{f}.mode", lambda: remote.sdo[0x6061].raw)
        if shown != spec.mode:
            raise NodeConfigError(f"{f}.mode", shown, f"0x6061 = {spec.mode} after writing 0x6060")
        limits = NodeLimits(int(_sdo(f"{f}.max_torque", lambda: remote.sdo[0x6072].raw)),
                            int(_sdo(f"{f}.rated_torque", lambda: remote.sdo[0x6076].raw)))
        if limits.rated_torque_mnm <= 0:
            raise NodeConfigError(f"{f}.rated_torque", limits.rated_torque_mnm,
                                  "a motor rated torque 0x6076 > 0 mN m")
        return ident, limits
    finally:
        del network[spec.node_id]


def _disable(var):
    cob = var.raw
    if not cob & 0x80000000:
        var.raw = cob | 0x80000000
