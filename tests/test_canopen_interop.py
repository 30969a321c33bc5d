"""Standard CANopen end to end, against code we did not write (python-can's in-process
``virtual`` bus; no vcan here):

* the EDS loads with ``canopen.import_od``;
* the emulated drive's SDO server (canopen's LocalNode on our OD): expedited and segmented
  transfers, abort codes, access refused in the wrong NMT state, PDO remapping in
  pre-operational that the cyclic frames follow, modes, RPDO deadline, EMCY on a wrong-length
  RPDO;
* ``canopen.BaseNode402`` (from the EDS alone) arms the emulator's drives and runs cyclic torque;
* our master arms drives simulated by ``canopen.LocalNode`` objects built only from the EDS (no
  code shared with the emulator), reaches operation enabled and exchanges PDOs;
* bad input: an EDS that does not parse, an identity that differs, a mapping over 8 bytes, a
  mode the EDS does not list: named errors.
"""
from __future__ import annotations

import itertools
import os
import struct
import threading
import time

import can
import canopen
import numpy as np
import pytest
from conftest import base_node_402, canopen_master_on
from canopen.sdo.exceptions import SdoAbortedError

from drivers import can_protocol as cp
from drivers import canopen_config as cc
from drivers import cia402
from drivers.can_drives import CanDriveSet, DriveCalibration
from firmware_py.errors import ConfigError
from hil.emulator import EmulatorThread, make_emulator

EDS = cc.DRIVE_EDS
_chan = itertools.count()


def _channel(tag):
    return f"test-canopen-{tag}-{os.getpid()}-{next(_chan)}"


@pytest.fixture
def emulator():
    """The emulator (lockstep, no imperfections) on a virtual bus, and a canopen Network on it."""
    emu, _ = make_emulator(clock="lockstep", imperfections="none")
    with canopen_master_on(emu, _channel("emu")) as net:
        yield emu, net


def _remote(net, node_id=1):
    node = canopen.RemoteNode(node_id, canopen.import_od(EDS, node_id))
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    return node


# ------------------------------------------------------------------------------ the EDS
def test_eds_loads_with_canopen_and_holds_the_objects():
    od = canopen.import_od(EDS, 2)
    for index in (0x1000, 0x1001, 0x1017, 0x1018, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064,
                  0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x6502, 0x607D):
        assert index in od, hex(index)
    for m in range(4):
        for base in (0x1400, 0x1600, 0x1800, 0x1A00):
            assert base + m in od
    assert od[0x1000].default == 0x00020192                 # CiA 402 servo drive
    assert od[0x1800][1].default == 0x182 and od[0x1400][1].default == 0x202   # $NODEID
    assert od[0x1802][1].default & 0x80000000                # TPDO3 not valid by default
    assert od[0x6502].default & (1 << 9)                      # cyclic synchronous torque
    assert od.device_information.nr_of_RXPDO == 4 and od.device_information.nr_of_TXPDO == 4
    # the default mapping is the master's standard one
    assert od[0x1A00][1].default == 0x60640020 and od[0x1A00][2].default == 0x606C0020
    assert od[0x1A01][1].default == 0x60410010 and od[0x1A01][2].default == 0x60770010
    assert od[0x1600][1].default == 0x60400010 and od[0x1600][2].default == 0x60710010
    assert od[0x607D][1].data_type == canopen.objectdictionary.INTEGER32


def test_eds_is_package_data():
    import tomllib

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "pyproject.toml"), "rb") as f:
        pp = tomllib.load(f)
    data = pp["tool"]["setuptools"].get("package-data", {})
    assert any("eds" in p for p in data.get("drivers", [])), data


# ------------------------------------------------------------------------------ SDO server
def test_sdo_expedited_segmented_and_abort_codes(emulator):
    emu, net = emulator
    node = _remote(net, 1)
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo[0x1018][1].raw == 0x4E4E4354 and node.sdo[0x1018][4].raw == 0x00010001
    assert node.sdo[0x1008].raw == "firmware_py emulated CiA 402 joint drive"    # segmented
    assert node.sdo[0x6076].raw == 100_000 and _remote(net, 2).sdo[0x6076].raw == 200_000
    node.sdo[0x1017].raw = 250                                  # expedited download
    assert node.sdo[0x1017].raw == 250 and emu.nodes[0].hb_s == 0.25
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.upload(0x2345, 0)
    assert e.value.code == 0x06020000                          # no such object
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.upload(0x1018, 9)
    assert e.value.code == 0x06090011                          # no such sub-index
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.download(0x6041, 0, b"\x00\x00")
    assert e.value.code == 0x06010002                          # read-only
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.download(0x6060, 0, struct.pack("<b", 8))     # CSP: not supported
    assert e.value.code == 0x06090030
    with pytest.raises(SdoAbortedError) as e:
        node.sdo.download(0x1017, 0, b"\x01")                  # 1 byte into a UNSIGNED16
    assert e.value.code == 0x06070010
    node.sdo[0x6060].raw = 0
    assert node.sdo[0x6061].raw == 0 and emu.nodes[0].mode == 0
    node.sdo[0x6060].raw = 10
    assert node.sdo[0x6061].raw == 10


def test_pdo_parameters_only_in_pre_operational_and_the_frames_follow_the_mapping(emulator):
    emu, net = emulator
    node = _remote(net, 1)
    # remap in pre-operational (canopen's CiA 301 procedure): TPDO1 = statusword + position
    node.tpdo.read()
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6064)
    node.tpdo[1].trans_type = 1
    node.tpdo[1].save()
    node.tpdo[2].enabled = False
    node.tpdo[2].save()
    node.nmt.send_command(0x01)                                # start node 1
    time.sleep(0.05)
    with pytest.raises(SdoAbortedError) as e:                  # operational: refused
        node.sdo[0x1800][2].raw = 2
    assert e.value.code == 0x08000022
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][0].raw = 0
    assert e.value.code == 0x08000022
    got = []
    net.subscribe(0x181, lambda cid, data, ts: got.append(bytes(data)))
    seen2 = []
    net.subscribe(0x281, lambda cid, data, ts: seen2.append(bytes(data)))
    net.sync.transmit()
    t_end = time.monotonic() + 2
    while not got and time.monotonic() < t_end:
        time.sleep(0.01)
    assert len(got[0]) == 6                                     # u16 + i32: the new mapping
    sw, pos = struct.unpack("<Hi", got[0])
    assert cia402.decode_statusword(sw) == cia402.State.SWITCH_ON_DISABLED
    assert pos == emu.nodes[0].position and not seen2           # TPDO2 disabled
    # back to pre-operational: writes accepted again; bad mappings refused with their codes
    node.nmt.send_command(0x80)
    time.sleep(0.05)
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][1].raw = 0x60640020                   # PDO still valid
    assert e.value.code == 0x08000022
    node.sdo[0x1800][1].raw = 0x80000181
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][1].raw = 0x60640020                   # sub-index 0 not 0
    assert e.value.code == 0x08000022
    node.sdo[0x1A00][0].raw = 0
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][1].raw = 0x60400010                   # controlword into a TPDO
    assert e.value.code == 0x06040041
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][1].raw = 0x60640010                   # wrong length
    assert e.value.code == 0x06040041
    for k, v in enumerate((0x60640020, 0x606C0020, 0x60410010), 1):
        node.sdo[0x1A00][k].raw = v
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1A00][0].raw = 3                            # 80 bits
    assert e.value.code == 0x06040042
    with pytest.raises(SdoAbortedError) as e:
        node.sdo[0x1800][2].raw = 254                          # only synchronous TPDOs
    assert e.value.code == 0x06090030


def test_wrong_length_rpdo_sends_emcy_8210_and_is_not_processed(emulator):
    emu, net = emulator
    node = _remote(net, 3)
    codes = []
    net.subscribe(0x083, lambda cid, data, ts: codes.append(cp.decode_emcy(bytes(data))))
    node.nmt.send_command(0x01)
    time.sleep(0.05)
    net.send_message(0x203, b"\x06\x00\x00")                   # 3 bytes, mapping has 4
    net.send_message(0x203, b"\x06\x00\x00\x00\x00")           # 5 bytes
    t_end = time.monotonic() + 2
    while len(codes) < 2 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert [c.error_code for c in codes] == [0x8210, 0x8220]
    assert codes[0].error_register & cp.ERR_REG_COMMUNICATION
    assert emu.nodes[2].drive.state == cia402.State.SWITCH_ON_DISABLED   # shutdown not applied
    assert emu.stats()["rpdo_bad_length"] == 2
    net.send_message(0x203, b"\x06\x00\x00\x00")               # a good one clears it
    t_end = time.monotonic() + 2
    while len(codes) < 3 and time.monotonic() < t_end:
        time.sleep(0.01)
    assert codes[2].is_reset and emu.nodes[2].drive.state == cia402.State.READY_TO_SWITCH_ON


def test_rpdo_deadline_is_the_rpdo1_event_timer(emulator):
    """0x1400:05 (ms) is the RPDO timeout: the master writes 10 ms (rpdo_timeout_ms); at
    T = 5 ms two SYNC periods without a set-point in operation enabled fault the drive, EMCY
    0x8250."""
    emu, net = emulator
    ch = net.bus.channel_id
    nodes = [cc.node_spec({"node_id": n, "rpdo_timeout_ms": 10}, f"drivers.can.nodes[{n - 1}]")
             for n in (1, 2, 3)]
    ds = CanDriveSet(interface="virtual", channel=ch, nodes=nodes, read_timeout=0.5)
    try:
        ds.enable()
        assert [n.deadline for n in emu.nodes] == [0.010] * 3
        assert _remote(net, 2).sdo[0x1400][5].raw == 10
        q, qd = np.zeros(3), np.zeros(3)
        ds.write(np.zeros(3))
        ds.read(q, qd)
        assert emu.stats()["rpdo_timeouts"] == 0
        for _ in range(2):
            net.sync.transmit()                    # SYNCs, no set-point
        t_end = time.monotonic() + 2
        while emu.stats()["rpdo_timeouts"] < 3 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert emu.stats()["rpdo_timeouts"] == 3
        assert all(n.faults == [cp.EMCY_RPDO_TIMEOUT] for n in emu.nodes)
    finally:
        ds.close()


# ------------------------------------------------------------------------------ interop (a)
def test_canopen_basenode402_arms_the_emulated_drives_and_runs_cyclic_torque(emulator):
    """A master we did not write: canopen.BaseNode402 from the EDS alone."""
    emu, net = emulator
    drives = [base_node_402(net, n, EDS) for n in (1, 2, 3)]
    for d in drives:
        d.nmt.state = "PRE-OPERATIONAL"
        # RPDO deadline off (0x1400:05 = 0): this test thread may stall longer than 100 ms
        # between set-points on the shared machine while the SYNC thread goes on
        d.sdo[0x1400][5].raw = 0
        d.setup_402_state_machine()                 # reads the PDO configuration over SDO
        d.op_mode = "CYCLIC SYNCHRONOUS TORQUE"     # SDO 0x6060, checked against 0x6502
    for d in drives:
        d.nmt.state = "OPERATIONAL"
    net.sync.start(0.005)                           # lockstep: each SYNC is one period
    try:
        for d in drives:
            d.state = "OPERATION ENABLED"
        assert all(d.state == "OPERATION ENABLED" for d in drives)
        assert all(d.op_mode == "CYCLIC SYNCHRONOUS TORQUE" for d in drives)
        assert emu.started
        q0 = emu.plant.q.copy()
        for _ in range(40):                          # cyclic torque through RPDO1
            for d, tq in zip(drives, (0, 400, -300)):
                d.rpdo[1]["Target torque"].raw = tq
                d.rpdo[1].transmit()
            drives[0].check_statusword()
        assert emu.tau[1] == pytest.approx(0.4 * 200.0) and emu.tau[2] == pytest.approx(-30.0)
        assert not np.allclose(emu.plant.q[1:], q0[1:])
        assert drives[1].tpdo[2]["Torque actual value"].raw == 400
        pos = drives[1].tpdo[1]["Position actual value"].raw
        assert abs(pos - emu.nodes[1].position) < 2000
    finally:
        net.sync.stop()


# ------------------------------------------------------------------------------ interop (b)
class LocalDrives:
    """Three drives made of canopen.LocalNode objects built only from the EDS: a minimal CiA 402
    drive written against the library (its own state machine: shutdown / switch on / enable
    operation per the profile; TPDOs on SYNC from its own data store). No emulator code."""

    SW = {"disabled": 0x0240, "ready": 0x0221, "on": 0x0233, "enabled": 0x0237}

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.net = canopen.Network(self.bus)
        self.net.connect()
        self.nodes, self.state, self.rx, self.tx = {}, {}, {}, {}
        for n in (1, 2, 3):
            node = canopen.LocalNode(n, canopen.import_od(EDS, n))
            self.net.add_node(node)
            self.nodes[n] = node
            self.state[n] = "disabled"
            self.tx[n] = 0
            node.sdo[0x6041].raw = self.SW["disabled"]
            self.net.subscribe(0x200 + n, self._on_rpdo)
        self.net.subscribe(0x80, self._on_sync)
        for n in (1, 2, 3):
            self.nodes[n].nmt.state = "PRE-OPERATIONAL"
        self.torque = {n: 0 for n in (1, 2, 3)}

    def _mapping(self, n, base):
        node = self.nodes[n]
        k = node.sdo[base][0].raw
        return [node.sdo[base][i].raw for i in range(1, k + 1)]

    def _on_rpdo(self, cob, data, ts):
        n = cob - 0x200
        if self.nodes[n].nmt.state != "OPERATIONAL":
            return
        fmt = "<" + "".join("H" if (v >> 16) == 0x6040 else "h" for v in self._mapping(n, 0x1600))
        vals = dict(zip([v >> 16 for v in self._mapping(n, 0x1600)], struct.unpack(fmt, data)))
        cw, self.torque[n] = vals[0x6040], vals[0x6071]
        st = self.state[n]
        nxt = {("disabled", 0x06): "ready", ("ready", 0x07): "on", ("ready", 0x0F): "enabled",
               ("on", 0x0F): "enabled", ("enabled", 0x0F): "enabled"}.get((st, cw & 0x8F))
        if cw & 0x02 == 0:
            nxt = "disabled"
        self.state[n] = nxt or st
        self.nodes[n].sdo[0x6041].raw = self.SW[self.state[n]]
        self.nodes[n].sdo[0x6077].raw = self.torque[n] if self.state[n] == "enabled" else 0

    def _on_sync(self, cob, data, ts):
        for n, node in self.nodes.items():
            if node.nmt.state != "OPERATIONAL":
                continue
            for m in range(4):
                cob_id = node.sdo[0x1800 + m][1].raw
                if cob_id & 0x80000000:
                    continue
                raw = b"".join(node.sdo.upload(v >> 16, (v >> 8) & 0xFF)
                               for v in self._mapping(n, 0x1A00 + m))
                self.tx[n] += 1
                self.net.send_message(cob_id & 0x7FF, raw)

    def close(self):
        # the LocalNodes' heartbeat producers are python-can periodic-send threads that
        # disconnect() leaves running (stop() only flags them); stop and join them, or they
        # allocate during later tests' allocation proofs
        for node in self.nodes.values():
            node.nmt.stop_heartbeat()
        self.net.disconnect()
        for t in threading.enumerate():
            if t.name.startswith("Cyclic send task"):
                t.join(timeout=5.0)


def test_our_master_arms_drives_simulated_by_canopen_localnodes():
    ch = _channel("local")
    drives = LocalDrives(ch)
    try:
        ds = CanDriveSet(interface="virtual", channel=ch, read_timeout=0.5, probe_timeout=0.3,
                         calibration=DriveCalibration(rated_torque=(100.0, 100.0, 100.0)),
                         bus_timestamps=False)
        try:
            ds.enable()
            assert ds.operation_enabled and all(s == "enabled" for s in drives.state.values())
            assert ds.identity[0]["vendor_id"] == 0x4E4E4354
            assert list(ds.rated_torque) == [100.0, 100.0, 100.0]
            assert list(ds.max_torque) == [300.0, 300.0, 300.0]       # 0x6072 = 3000 per mille
            # the standard mapping was written over SDO into the LocalNodes' data stores
            assert drives.nodes[2].sdo[0x1A00][2].raw == 0x606C0020
            assert drives.nodes[2].sdo[0x6060].raw == 10
            # an SDO upload between cycles with the canopen library's client (calibration's)
            assert ds.sdo_read(0, 0x1018, 1) == 0x4E4E4354
            assert ds.sdo_read(1, 0x6060) == 10
            q, qd = np.zeros(3), np.zeros(3)
            for k in range(5):
                ds.write(np.array([1.0, -2.5, 30.0]))
                assert ds.read(q, qd) == k + 1
            assert drives.torque == {1: 10, 2: -25, 3: 300}
            assert list(ds.torque_actual) == [1.0, -2.5, 30.0]        # TPDO2 0x6077 back
            assert ds.stats.tpdo_missing == 0 and ds.fault is None
        finally:
            ds.close()
    finally:
        drives.close()


# ------------------------------------------------------------------------------ bad input
def test_eds_that_does_not_parse_is_a_named_error(tmp_path):
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000]\nParameterName=Device type\nObjectType=0x7\nDataType=oops\n")
    with pytest.raises(cc.EdsError) as e:
        cc.node_spec({"node_id": 1, "eds": str(bad)}, "drivers.can.nodes[0]")
    assert e.value.field == "drivers.can.nodes[0].eds" and "parses" in e.value.allowed
    with pytest.raises(cc.EdsError):
        cc.node_spec({"node_id": 1, "eds": str(tmp_path / "missing.eds")})


def test_mapping_over_8_bytes_and_unmappable_objects_are_named_errors():
    with pytest.raises(ConfigError) as e:
        cc.node_spec({"node_id": 1, "tpdo": [["0x6064", "0x606C", "0x6041"], ["0x6077"]]})
    assert e.value.field == "drivers.can.nodes[0].tpdo[0]" and "8 bytes" in e.value.allowed
    with pytest.raises(ConfigError) as e:
        cc.node_spec({"node_id": 1, "rpdo": [["0x6040", "0x6071", "0x6060"]]})
    assert e.value.field == "drivers.can.nodes[0].rpdo[0]" and "RPDO" in e.value.allowed
    with pytest.raises(ConfigError) as e:
        cc.node_spec({"node_id": 1, "tpdo": [["0x6064", "0x606C"]]})    # no statusword
    assert "0x6041" in e.value.allowed


def test_mode_the_eds_does_not_list_is_a_named_error():
    with pytest.raises(ConfigError) as e:
        cc.node_spec({"node_id": 1, "mode": "csp"})
    assert e.value.field == "drivers.can.nodes[0].mode" and "0x6502" in e.value.allowed
    with pytest.raises(ConfigError):
        cc.node_spec({"node_id": 1, "mode": "warp"})
    assert cc.node_spec({"node_id": 1, "mode": 10}).mode == 10


def test_identity_that_differs_from_the_config_is_refused(tmp_path):
    emu, _ = make_emulator(clock="lockstep", imperfections="none")
    ch = _channel("ident")
    th = EmulatorThread(emu, ch).start()
    try:
        nodes = [cc.node_spec({"node_id": n, **({"identity": {"product_code": "0x1234"}}
                                                 if n == 2 else {})}, f"drivers.can.nodes[{n - 1}]")
                 for n in (1, 2, 3)]
        ds = CanDriveSet(interface="virtual", channel=ch, nodes=nodes, read_timeout=0.5)
        try:
            with pytest.raises(cc.IdentityMismatch) as e:
                ds.enable()
            assert e.value.field == "drivers.can.nodes[1].identity.product_code"
            assert e.value.value == "0x00000402" and "0x00001234" in e.value.allowed
            assert not ds.operation_enabled
        finally:
            ds.close()
    finally:
        th.stop()


def test_config_bus_description_and_old_keys(tmp_path):
    from firmware_py.config import parse_config

    base = '[robot]\nid = "r"\n[controller]\nname = "pd"\n'
    old = parse_config(base + "[drivers.can]\nnode_ids = [4, 5, 6]\n")
    assert old.drivers_can.nodes is None and old.hil_options()["node_ids"] == (4, 5, 6)
    txt = base + "[drivers.can]\n" + "".join(
        f'[[drivers.can.nodes]]\nnode_id = {n}\nheartbeat_ms = 50\nmode = "cst"\n'
        f'tpdo = [["0x6064", "0x606C"], ["0x6041", "0x6077"]]\n' for n in (7, 8, 9))
    cfg = parse_config(txt)
    assert cfg.hil_options()["node_ids"] == (7, 8, 9)
    assert cfg.drivers_can.nodes[1].heartbeat_ms == 50
    bad = txt.replace('"0x6041", "0x6077"', '"0x6041", "0x6077", "0x6064", "0x606C"', 1)
    with pytest.raises(ConfigError) as e:
        parse_config(bad)
    assert e.value.field == "drivers.can.nodes[0].tpdo[1]"
    with pytest.raises(ConfigError) as e:
        parse_config(txt.replace('mode = "cst"', 'mode = "pp"', 1))
    assert e.value.field == "drivers.can.nodes[0].mode"
    with pytest.raises(ConfigError) as e:
        parse_config(txt.replace("[drivers.can]\n", "[drivers.can]\nnode_ids = [1, 2, 3]\n"))
    assert e.value.field == "drivers.can.node_ids"
    with pytest.raises(ConfigError) as e:
        parse_config(txt.replace("node_id = 9", "node_id = 8"))
    assert e.value.field == "drivers.can.nodes"


def test_nnctl_hil_config_with_a_wrong_identity_exits_2(tmp_path, capsys):
    from nnctl.main import main

    cfg = tmp_path / "bus.toml"
    cfg.write_text('[robot]\nid = "r"\n[controller]\nname = "pd"\ntrajectory = "circle"\n'
                   'cycles = 1\n[drivers.can]\ninterface = "virtual"\n' + "".join(
                       f'[[drivers.can.nodes]]\nnode_id = {n}\n' for n in (1, 2)) +
                   '[[drivers.can.nodes]]\nnode_id = 3\nidentity = { vendor_id = 7 }\n')
    assert main(["hil", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "drivers.can.nodes[2].identity.vendor_id" in err and "0x00000007" in err
