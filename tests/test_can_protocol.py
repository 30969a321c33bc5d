"""CAN codec: COB-IDs, PDO/EMCY/NMT/heartbeat round-trips, saturation, DBC agreement, log decode."""
from __future__ import annotations

import math
from pathlib import Path

import can
import pytest
from hypothesis import given, strategies as st

from drivers import can_protocol as cp
from firmware_py.errors import ConfigError

DBC_PATH = Path(cp.__file__).with_name("firmware_py.dbc")

i32 = st.integers(cp.INT32_MIN, cp.INT32_MAX)
i16 = st.integers(cp.INT16_MIN, cp.INT16_MAX)
u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)
nodes = st.sampled_from(cp.JOINT_NODE_IDS)


@pytest.fixture(scope="module")
def db():
    cantools = pytest.importorskip("cantools")  # only the DBC tests need it
    return cantools.database.load_file(str(DBC_PATH))


# ---------------------------------------------------------------------------- COB-IDs / node ids

def test_cob_id_layout():
    assert (cp.NMT_COB_ID, cp.SYNC_COB_ID) == (0x000, 0x080)
    for n in (1, 2, 3, 127):
        assert cp.emcy_cob_id(n) == 0x080 + n
        assert cp.tpdo1_cob_id(n) == 0x180 + n
        assert cp.rpdo1_cob_id(n) == 0x200 + n
        assert cp.heartbeat_cob_id(n) == 0x700 + n
    assert [cp.node_id_for_joint(j) for j in (1, 2, 3)] == [1, 2, 3]


@pytest.mark.parametrize("bad", [0, 128, -1, 1.0, "1", True, None])
def test_node_id_rejected(bad):
    with pytest.raises(ConfigError) as ei:
        cp.tpdo1_cob_id(bad)
    assert ei.value.field == "node_id" and isinstance(ei.value, ValueError)


@pytest.mark.parametrize("bad", [0, 4, 2.0])
def test_joint_rejected(bad):
    with pytest.raises(ConfigError):
        cp.node_id_for_joint(bad)


@given(st.integers(1, 127))
def test_classify_roundtrip(node):
    F = cp.FrameType
    assert cp.classify_cob_id(cp.emcy_cob_id(node)) == (F.EMCY, node)
    assert cp.classify_cob_id(cp.tpdo1_cob_id(node)) == (F.TPDO1, node)
    assert cp.classify_cob_id(cp.rpdo1_cob_id(node)) == (F.RPDO1, node)
    assert cp.classify_cob_id(cp.heartbeat_cob_id(node)) == (F.HEARTBEAT, node)


def test_classify_special():
    F = cp.FrameType
    assert cp.classify_cob_id(0x000) == (F.NMT, 0)
    assert cp.classify_cob_id(0x080) == (F.SYNC, 0)
    for unknown in (0x100, 0x180, 0x680, 0x800, -1):
        assert cp.classify_cob_id(unknown)[0] == F.UNKNOWN
    assert cp.classify_cob_id(0x282) == (F.TPDO2, 2)
    assert cp.classify_cob_id(0x581) == (F.SDO_TX, 1) and cp.classify_cob_id(0x601) == (F.SDO_RX, 1)
    assert cp.tpdo_cob_id(3, 2) == 0x283 and cp.rpdo_cob_id(1, 4) == 0x501


# ---------------------------------------------------------------------------- TPDO1 / TPDO2

@given(i32, i32, st.integers(0, 8))
def test_tpdo1_roundtrip_exact(pos, vel, offset):
    buf = bytearray(cp.TPDO1_DLC + offset)
    assert cp.encode_tpdo1(buf, pos, vel, offset=offset) == 0
    assert cp.decode_tpdo1(buf[offset:]) == (pos, vel)


@given(u16, i16, st.integers(0, 4))
def test_tpdo2_roundtrip_exact(sw, torque, offset):
    buf = bytearray(cp.TPDO2_DLC + offset)
    assert cp.encode_tpdo2(buf, sw, torque, offset=offset) == 0
    assert cp.decode_tpdo2(buf[offset:]) == (sw, torque)


@given(st.integers(-(2**40), 2**40), st.floats(allow_nan=True, allow_infinity=True))
def test_tpdo1_saturation(pos, vel):
    buf = bytearray(8)
    flags = cp.encode_tpdo1(buf, pos, vel)
    d = cp.decode_tpdo1(buf)
    assert d.position == min(max(pos, cp.INT32_MIN), cp.INT32_MAX)
    assert bool(flags & cp.SAT_POSITION) == (not cp.INT32_MIN <= pos <= cp.INT32_MAX)
    if math.isnan(vel):
        assert d.velocity == 0 and flags & cp.SAT_VELOCITY and flags & cp.SAT_NOT_FINITE
        return
    assert not flags & cp.SAT_NOT_FINITE
    r = round(vel) if math.isfinite(vel) else math.copysign(math.inf, vel)
    if cp.INT32_MIN <= r <= cp.INT32_MAX:  # round half to even, then no clamping
        assert not flags & cp.SAT_VELOCITY and d.velocity == r
        assert abs(d.velocity - vel) <= 0.5  # 1 count/s quantisation only
    else:
        assert d.velocity == (cp.INT32_MAX if vel > 0 else cp.INT32_MIN)
        assert flags & cp.SAT_VELOCITY


def test_tpdo_limits_and_rounding():
    buf = bytearray(8)
    r = bytearray(4)
    assert cp.encode_rpdo1(r, -32768.5, 0) == 0 and cp.decode_rpdo1(r).torque == -32768  # half-even
    assert cp.encode_rpdo1(r, 32767.5, 0) == cp.SAT_TORQUE and cp.decode_rpdo1(r).torque == 32767
    assert cp.encode_tpdo1(buf, cp.INT32_MAX, cp.INT32_MAX) == 0
    assert cp.decode_tpdo1(buf) == (cp.INT32_MAX, cp.INT32_MAX)
    assert cp.encode_tpdo1(buf, cp.INT32_MIN, cp.INT32_MIN) == 0
    assert cp.decode_tpdo1(buf) == (cp.INT32_MIN, cp.INT32_MIN)
    assert cp.encode_tpdo1(buf, cp.INT32_MAX + 1, 2.0**31) == cp.SAT_POSITION | cp.SAT_VELOCITY
    assert cp.encode_tpdo1(buf, 12.4, 149.5) == 0 and cp.decode_tpdo1(buf) == (12, 150)
    assert cp.encode_tpdo1(buf, 0, -math.inf) == cp.SAT_VELOCITY
    assert cp.decode_tpdo1(buf).velocity == cp.INT32_MIN
    t = bytearray(4)
    assert cp.encode_tpdo2(t, 0x0637, 40000) == cp.SAT_TORQUE and cp.decode_tpdo2(t) == (0x0637, 32767)
    # integers and floats of the same value encode alike
    for v in (150, 250, -150, 3_276_749, 10**30):
        b1, b2 = bytearray(8), bytearray(8)
        assert cp.encode_tpdo1(b1, 0, v) == cp.encode_tpdo1(b2, 0, float(v))
        assert b1 == b2


@pytest.mark.parametrize("sw", [-1, 0x10000, 1.0, None])
def test_tpdo2_bad_statusword(sw):
    with pytest.raises(ConfigError):
        cp.encode_tpdo2(bytearray(4), sw, 0)


def test_decode_wrong_length():
    with pytest.raises(cp.ProtocolError):
        cp.decode_tpdo1(b"\x00" * 7)
    with pytest.raises(cp.ProtocolError):
        cp.decode_tpdo2(b"\x00" * 5)
    with pytest.raises(cp.ProtocolError):
        cp.decode_rpdo1(b"\x00" * 5)       # the old 5-byte private RxPDO1
    with pytest.raises(cp.ProtocolError):
        cp.decode_emcy(b"")
    with pytest.raises(ValueError):
        cp.encode_tpdo1(bytearray(7), 0, 0)


def test_pdo_codec_matches_the_fixed_codecs_and_refuses_over_8_bytes():
    c1 = cp.PdoCodec([cp.mapping_entry(0x6064), cp.mapping_entry(0x606C)])
    c2 = cp.PdoCodec([cp.mapping_entry(i) for i, _ in cp.STANDARD_TPDO[1]])
    r1 = cp.PdoCodec([cp.mapping_entry(i) for i, _ in cp.STANDARD_RPDO[0]])
    assert (c1.size, c2.size, r1.size) == (cp.TPDO1_DLC, cp.TPDO2_DLC, cp.RPDO1_DLC)
    b = bytearray(8)
    cp.encode_tpdo1(b, -123456, 789)
    assert c1.struct.unpack_from(b) == (-123456, 789)
    b = bytearray(4)
    cp.encode_rpdo1(b, -250, 0x000F)
    assert r1.struct.unpack_from(b) == (0x000F, -250) and r1.slot(0x6071) == 1
    assert c2.slot(0x6064) == -1
    with pytest.raises(ConfigError) as e:
        cp.PdoCodec([cp.mapping_entry(0x6064), cp.mapping_entry(0x606C), cp.mapping_entry(0x6041)])
    assert "at most 64 bits" in e.value.allowed
    with pytest.raises(ConfigError):
        cp.mapping_entry(0x1234)


# ---------------------------------------------------------------------------- RPDO1

@given(i16, u16)
def test_rpdo1_roundtrip(torque, cw):
    buf = bytearray(cp.RPDO1_DLC)
    assert cp.encode_rpdo1(buf, torque, cw) == 0
    assert cp.decode_rpdo1(buf) == (cw, torque)
    assert bytes(buf[:2]) == cw.to_bytes(2, "little")      # 0x6040 first, as mapped


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-(2**20), 2**20)))
def test_rpdo1_torque_saturation(t):
    buf = bytearray(cp.RPDO1_DLC)
    flags = cp.encode_rpdo1(buf, t, 0x000F)
    d = cp.decode_rpdo1(buf)
    assert d.controlword == 0x000F
    if isinstance(t, float) and math.isnan(t):
        assert d.torque == 0 and flags == cp.SAT_TORQUE | cp.SAT_NOT_FINITE
    elif math.isfinite(t) and -32768 <= round(t) <= 32767:  # round half to even, no clamp
        assert flags == 0 and d.torque == round(t)
    else:
        assert flags == cp.SAT_TORQUE and d.torque == (32767 if t > 0 else -32768)


# ---------------------------------------------------------------------------- EMCY / NMT / heartbeat

@given(u16, u8, st.binary(max_size=5))
def test_emcy_roundtrip(code, reg, mfr):
    buf = bytearray(8)
    cp.encode_emcy(buf, code, reg, mfr)
    e = cp.decode_emcy(buf)
    assert e == (code, reg, mfr.ljust(5, b"\x00"))
    assert e.is_reset == (code == 0)


def test_emcy_bad_fields_and_class():
    with pytest.raises(ConfigError):
        cp.encode_emcy(bytearray(8), 0x10000, 0)
    with pytest.raises(ConfigError):
        cp.encode_emcy(bytearray(8), 0, 0, b"123456")
    assert cp.emcy_error_class(cp.EMCY_OVERCURRENT) == "current"
    assert cp.emcy_error_class(cp.EMCY_DC_LINK_OVERVOLTAGE) == "voltage"
    assert cp.emcy_error_class(cp.EMCY_DRIVE_OVERTEMPERATURE) == "temperature"
    assert cp.emcy_error_class(cp.EMCY_HEARTBEAT_ERROR) == "monitoring/communication"
    assert cp.emcy_error_class(0xFF12) == "manufacturer specific"


@given(st.sampled_from(list(cp.NmtCommand)), st.integers(0, 127))
def test_nmt_roundtrip(cmd, node):
    buf = bytearray(2)
    cp.encode_nmt(buf, cmd, node)
    assert bytes(buf) == bytes([int(cmd), node])
    assert cp.decode_nmt(buf) == (cmd, node)


def test_nmt_bad():
    with pytest.raises(ConfigError):
        cp.encode_nmt(bytearray(2), 0x03, 1)
    with pytest.raises(ConfigError):
        cp.encode_nmt(bytearray(2), cp.NmtCommand.START, 200)
    with pytest.raises(cp.ProtocolError):
        cp.decode_nmt(b"\x03\x01")
    with pytest.raises(cp.ProtocolError):
        cp.decode_nmt(b"\x01\x80")


@given(st.sampled_from(list(cp.NmtState)))
def test_heartbeat_roundtrip(state):
    buf = bytearray(1)
    cp.encode_heartbeat(buf, state)
    assert cp.decode_heartbeat(buf) is state
    assert cp.decode_heartbeat(bytes([buf[0] | 0x80])) is state  # toggle bit ignored


def test_heartbeat_bad():
    with pytest.raises(ConfigError):
        cp.encode_heartbeat(bytearray(1), 0x06)
    with pytest.raises(cp.ProtocolError):
        cp.decode_heartbeat(b"\x06")


def test_nmt_slave():
    S, C = cp.NmtState, cp.NmtCommand
    n = cp.NmtSlave(2)
    assert n.state == S.BOOTUP and not n.pdo_enabled
    assert n.on_nmt(C.START, 2) == S.BOOTUP  # not initialised yet
    assert n.boot() == S.PRE_OPERATIONAL
    assert n.on_nmt(C.START, 1) == S.PRE_OPERATIONAL  # other node
    assert n.on_nmt(C.START, 0) == S.OPERATIONAL and n.pdo_enabled
    assert n.on_nmt(C.STOP, 2) == S.STOPPED and not n.pdo_enabled
    assert n.on_nmt(C.ENTER_PRE_OPERATIONAL, 2) == S.PRE_OPERATIONAL
    assert n.on_nmt(C.RESET_COMMUNICATION, 2) == S.BOOTUP
    assert n.boot() == S.PRE_OPERATIONAL
    n.on_nmt(C.START, 2)
    assert n.on_nmt(C.RESET_NODE, 0) == S.BOOTUP


def test_heartbeat_consumer():
    S, E = cp.NmtState, cp.HeartbeatEvent
    hb = cp.HeartbeatConsumer(1, timeout_s=0.1)
    assert not hb.alive and hb.poll(10.0) == E.NONE  # nothing seen yet: no timeout
    assert hb.on_heartbeat(S.BOOTUP, 0.0) == E.BOOTUP and hb.alive
    assert hb.on_heartbeat(S.PRE_OPERATIONAL, 0.05) == E.STATE_CHANGE
    assert hb.on_heartbeat(S.PRE_OPERATIONAL, 0.10) == E.NONE
    assert hb.poll(0.20) == E.NONE  # exactly timeout_s: still alive
    assert hb.poll(0.21) == E.TIMEOUT and not hb.alive
    assert hb.poll(0.50) == E.NONE and hb.timeouts == 1  # reported once
    assert hb.on_heartbeat(S.OPERATIONAL, 0.6) == E.RECOVERED and hb.alive
    assert hb.on_heartbeat(S.BOOTUP, 0.7) == E.BOOTUP and hb.bootups == 2
    hb2 = cp.HeartbeatConsumer(3, 0.1)
    assert hb2.on_heartbeat(S.OPERATIONAL, 0.0) == E.FIRST
    with pytest.raises(ConfigError):
        cp.HeartbeatConsumer(1, 0)


# ---------------------------------------------------------------------------- DBC agreement

def test_dbc_covers_every_frame(db):
    ids = {m.frame_id: m for m in db.messages}
    expected = {0x000: 2, 0x080: 0}
    for n in cp.JOINT_NODE_IDS:
        expected |= {cp.emcy_cob_id(n): 8, cp.tpdo1_cob_id(n): 8, cp.tpdo2_cob_id(n): 4,
                     cp.rpdo1_cob_id(n): 4, cp.heartbeat_cob_id(n): 1,
                     cp.SDO_TX_BASE + n: 8, cp.SDO_RX_BASE + n: 8}
    assert {k: ids[k].length for k in ids} == expected
    assert all(not m.is_extended_frame for m in db.messages)
    assert db.get_message_by_frame_id(0x080).length == cp.SYNC_DLC


@given(nodes, i32, i32, u16, i16)
def test_dbc_tpdos_agree(db, node, pos, vel, sw, tq):
    buf = bytearray(8)
    cp.encode_tpdo1(buf, pos, vel)
    msg = db.get_message_by_frame_id(cp.tpdo1_cob_id(node))
    assert msg.encode({"PositionActual": pos, "VelocityActual": vel}) == bytes(buf)
    d = msg.decode(bytes(buf))
    assert (d["PositionActual"], d["VelocityActual"]) == tuple(cp.decode_tpdo1(buf))
    b2 = bytearray(4)
    cp.encode_tpdo2(b2, sw, tq)
    msg = db.get_message_by_frame_id(cp.tpdo2_cob_id(node))
    assert msg.encode({"Statusword": sw, "TorqueActual": tq}) == bytes(b2)
    assert msg.decode(bytes(b2)) == {"Statusword": sw, "TorqueActual": tq}


@given(nodes, i16, u16)
def test_dbc_rpdo1_agrees(db, node, torque, cw):
    buf = bytearray(4)
    cp.encode_rpdo1(buf, torque, cw)
    msg = db.get_message_by_frame_id(cp.rpdo1_cob_id(node))
    assert msg.encode({"TargetTorque": torque, "Controlword": cw}) == bytes(buf)
    assert msg.decode(bytes(buf)) == {"TargetTorque": torque, "Controlword": cw}


@given(nodes, u16, u8, st.binary(min_size=5, max_size=5))
def test_dbc_emcy_agrees(db, node, code, reg, mfr):
    buf = bytearray(8)
    cp.encode_emcy(buf, code, reg, mfr)
    msg = db.get_message_by_frame_id(cp.emcy_cob_id(node))
    sig = {"EMCY_ErrorCode": code, "EMCY_ErrorRegister": reg,
           "EMCY_Manufacturer": int.from_bytes(mfr, "little")}
    assert msg.encode(sig) == bytes(buf)
    assert msg.decode(bytes(buf)) == sig


@given(st.sampled_from(list(cp.NmtCommand)), st.integers(0, 127), nodes, st.sampled_from(list(cp.NmtState)))
def test_dbc_nmt_heartbeat_agree(db, cmd, target, node, state):
    buf = bytearray(2)
    cp.encode_nmt(buf, cmd, target)
    d = db.decode_message(cp.NMT_COB_ID, bytes(buf), decode_choices=False)
    assert (d["NMT_Command"], d["NMT_NodeId"]) == (int(cmd), target)
    hb = bytearray(1)
    cp.encode_heartbeat(hb, state)
    msg = db.get_message_by_frame_id(cp.heartbeat_cob_id(node))
    assert msg.decode(bytes(hb), decode_choices=False) == {"NMTState": int(state)}
    assert msg.encode({"NMTState": int(state)}) == bytes(hb)


def test_dbc_choice_names(db):
    assert str(db.decode_message(0x000, b"\x01\x00")["NMT_Command"]) == "Start"
    assert str(db.decode_message(0x702, b"\x7f")["NMTState"]) == "PreOperational"


# ---------------------------------------------------------------------------- recorded log

def _recorded_frames():
    """A short bus session, every frame built by our codec: (message, expected decode)."""
    frames = []
    t = 0.0

    def add(cob, data, expect):
        nonlocal t
        t += 0.0005
        frames.append((can.Message(timestamp=t, arbitration_id=cob, data=bytes(data),
                                   is_extended_id=False), expect))

    b = bytearray(2)
    cp.encode_nmt(b, cp.NmtCommand.START, 0)
    add(cp.NMT_COB_ID, b, ("NMT", cp.decode_nmt(b)))
    for n in cp.JOINT_NODE_IDS:
        h = bytearray(1)
        cp.encode_heartbeat(h, cp.NmtState.OPERATIONAL)
        add(cp.heartbeat_cob_id(n), h, ("HB", cp.decode_heartbeat(h)))
    for k in range(4):
        for n in cp.JOINT_NODE_IDS:
            r = bytearray(4)
            cp.encode_rpdo1(r, (-1) ** n * 123 * k, 0x000F)
            add(cp.rpdo1_cob_id(n), r, ("RPDO", cp.decode_rpdo1(r)))
        add(cp.SYNC_COB_ID, b"", ("SYNC", None))
        for n in cp.JOINT_NODE_IDS:
            p = bytearray(8)
            cp.encode_tpdo1(p, 100_000 * n - 37 * k, -2_517 * k)
            add(cp.tpdo1_cob_id(n), p, ("TPDO", cp.decode_tpdo1(p)))
            p2 = bytearray(4)
            cp.encode_tpdo2(p2, 0x0627, 17 * k)
            add(cp.tpdo2_cob_id(n), p2, ("TPDO2", cp.decode_tpdo2(p2)))
    e = bytearray(8)
    cp.encode_emcy(e, cp.EMCY_OVERCURRENT, cp.ERR_REG_GENERIC | cp.ERR_REG_CURRENT, b"\x01\x02")
    add(cp.emcy_cob_id(2), e, ("EMCY", cp.decode_emcy(e)))
    return frames


def test_dbc_decodes_recorded_log(db, tmp_path):
    frames = _recorded_frames()
    path = tmp_path / "session.asc"
    with can.Logger(str(path)) as log:
        assert isinstance(log, can.ASCWriter)
        for msg, _ in frames:
            log.on_message_received(msg)
    read = [m for m in can.LogReader(str(path)) if not m.is_error_frame]
    assert len(read) == len(frames)
    for got, (sent, (kind, expect)) in zip(read, frames):
        assert got.arbitration_id == sent.arbitration_id and bytes(got.data) == bytes(sent.data)
        ftype, node = cp.classify_cob_id(got.arbitration_id)
        d = db.decode_message(got.arbitration_id, bytes(got.data), decode_choices=False)
        if kind == "TPDO":
            assert ftype == cp.FrameType.TPDO1
            assert (d["PositionActual"], d["VelocityActual"]) == tuple(expect)
        elif kind == "TPDO2":
            assert ftype == cp.FrameType.TPDO2
            assert (d["Statusword"], d["TorqueActual"]) == tuple(expect)
        elif kind == "RPDO":
            assert (d["Controlword"], d["TargetTorque"]) == tuple(expect)
        elif kind == "EMCY":
            assert ftype == cp.FrameType.EMCY and node == 2
            assert (d["EMCY_ErrorCode"], d["EMCY_ErrorRegister"]) == expect[:2]
            assert d["EMCY_Manufacturer"].to_bytes(5, "little") == expect.manufacturer
        elif kind == "HB":
            assert d == {"NMTState": int(expect)}
        elif kind == "NMT":
            assert (d["NMT_Command"], d["NMT_NodeId"]) == (int(expect.command), expect.node_id)
        else:
            assert ftype == cp.FrameType.SYNC and d == {}
