"""The emulator serving an n-joint arm from a URDF (issue 19 item 4, "HIL with n CiA 402 nodes").

Against ``--robot panda`` (7 joints, lockstep) with a master we did not write (the ``canopen``
library, as tests/test_canopen_interop.py does for the 3-link arm's 3 nodes):

* the library's node scanner finds exactly nodes 1..7; identity, rated torque 0x6076 (the URDF's
  effort / 3, mN m) and max torque 0x6072 over SDO;
* ``canopen.BaseNode402`` runs every node's state machine to operation enabled in cyclic
  synchronous torque; PDOs under SYNC;
* a torque commanded on node k acts on joint k of the true plant with the drive's scale and
  sign: after m SYNCs the emulator's true state equals a replica of the true plant (the world of
  ``nnctl simulate --robot panda``) driven by the torques the test expects, and joint k moved
  the way the push says against the same replica without the push; every node's TPDO reports
  its own joint's encoder counts.

And: the process (``python -m hil.emulator --robot panda``) over socketcand with the library's
socketcand interface, its report and truth file with 7-joint arrays; ``--urdf``; bad
combinations refused by name with exit status 2; the 3-link default unchanged (3 nodes, the
PUMA table).
"""
from __future__ import annotations

import itertools
import json
import os
import struct
import threading
import time

import canopen
import numpy as np
import pytest
from conftest import base_node_402, canopen_master_on

from drivers import canopen_config as cc
from firmware_py.errors import ConfigError
from firmware_py.model import chain, robots
from hil.emulator import EmulatorThread, main, make_emulator
from hil.plant_n import PlantN, true_arm

EDS = cc.DRIVE_EDS
_chan = itertools.count()
PANDA_T = 0.001
PUSH_PERMILLE = 300            # per mille of the drive's rated torque, on one joint at a time
STEPS = 20                     # SYNCs the push is held


def _channel(tag):
    return f"test-emu-n-{tag}-{os.getpid()}-{next(_chan)}"


def _wait(pred, timeout=5.0):
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.002)
    return True


def _panda_world():
    """The true Panda of nnctl simulate --robot panda, built here from the robot's table."""
    arm = robots.arm("panda")
    return arm, true_arm(arm, robots.uncertainty("panda", arm))


@pytest.fixture(scope="module")
def panda():
    emu, _ = make_emulator(robot="panda", period=PANDA_T, clock="lockstep", seed=0)
    with canopen_master_on(emu, _channel("panda")) as net:
        yield emu, net


class SyncedMaster:
    """Every node's TPDO1 (position, velocity) as it arrives; :meth:`sync` sends one SYNC and
    waits for every node's answer (lockstep: one period of physics per SYNC)."""

    def __init__(self, net, ids):
        self.net, self.ids = net, ids
        self.count = {n: 0 for n in ids}
        self.tpdo1 = {}
        self.lock = threading.Lock()
        for n in ids:
            net.subscribe(0x180 + n, self._on_tpdo1)

    def _on_tpdo1(self, cob, data, ts):
        with self.lock:
            n = cob - 0x180
            self.tpdo1[n] = struct.unpack("<ii", bytes(data))
            self.count[n] += 1

    def sync(self):
        with self.lock:
            before = dict(self.count)
        self.net.sync.transmit()
        assert _wait(lambda: all(self.count[n] > before[n] for n in self.ids)), "TPDO1 missing"


def _arm_drives(net, ids, hold_permille):
    drives = [base_node_402(net, n, EDS) for n in ids]
    for d, tq in zip(drives, hold_permille):
        d.nmt.state = "PRE-OPERATIONAL"
        d.sdo[0x1400][5].raw = 0       # RPDO deadline off: this thread may stall on a busy machine
        d.setup_402_state_machine()
        d.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        d.rpdo[1]["Target torque"].raw = int(tq)     # gravity hold from the first enabled SYNC
    for d in drives:
        d.nmt.state = "OPERATIONAL"
    return drives


def _hold(P, q, qd, W, out):
    """Torque that holds the true arm's gravity and Coriolis terms at (q, qd)."""
    chain.rnea(P, q, qd, np.zeros(len(q)), W, out)
    return out


def test_panda_seven_nodes_identity_state_machine_pdos_and_joint_mapping(panda):
    emu, net = panda
    arm, (P, F) = _panda_world()
    n = arm.n
    ids = list(range(1, n + 1))
    assert n == 7 and emu.n == 7 and emu.node_ids == tuple(ids)
    # the world of nnctl simulate --robot panda: same true arm, same friction
    assert np.array_equal(emu.mech.true_arm[0], P) and np.array_equal(emu.mech.true_arm[1], F)

    # -- the library's scanner finds exactly the seven nodes
    net.scanner.reset()
    net.scanner.search()
    assert _wait(lambda: len(net.scanner.nodes) >= n, 5.0)
    time.sleep(0.2)
    assert sorted(set(net.scanner.nodes)) == ids

    # -- identity and the drive scaling over SDO: rated torque = effort / 3 (mN m), peak 3x
    rated = []
    for k, node_id in enumerate(ids):
        node = canopen.RemoteNode(node_id, canopen.import_od(EDS, node_id))
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        assert node.sdo[0x1000].raw == 0x00020192
        assert node.sdo[0x1018][1].raw == 0x4E4E4354
        assert node.sdo[0x1018][4].raw == 0x00010000 + node_id
        r = node.sdo[0x6076].raw
        assert r == round(float(arm.effort[k]) / 3.0 * 1000.0)
        assert node.sdo[0x6072].raw == 3000
        rated.append(r / 1000.0)
        net.nodes.pop(node_id)
    assert rated == [29.0] * 4 + [4.0] * 3           # Panda: 87 N m and 12 N m efforts
    rated = np.array(rated)
    imp = emu.imp           # the hidden truth: amplifier gain and offset per joint, encoder zero

    def expected_tau(cmd):
        t = np.array(imp.amp_gain) * cmd * rated / 1000.0 + np.array(imp.amp_offset)
        return np.clip(t, -np.array(imp.torque_limit), np.array(imp.torque_limit))

    W, h = np.zeros((n, chain.WCOLS)), np.zeros(n)
    q0 = np.array(emu.q0)
    hold0 = np.round(_hold(P, q0, np.zeros(n), W, h) / rated * 1000.0)

    # -- state machine to operation enabled (SYNCs running: the library checks TPDOs)
    drives = _arm_drives(net, ids, hold0)
    net.sync.start(0.005)
    try:
        for d in drives:
            d.state = "OPERATION ENABLED"
        assert all(d.state == "OPERATION ENABLED" for d in drives)
        assert all(d.op_mode == "CYCLIC SYNCHRONOUS TORQUE" for d in drives)
    finally:
        net.sync.stop()
    time.sleep(0.1)
    assert emu.started and emu.stats()["states"] == ["operation enabled"] * n
    assert np.max(np.abs(emu.plant.q - q0)) < 0.05      # the hold kept the arm near home

    # -- one joint at a time: the push on node k acts on joint k, with the drive's scale and sign
    master = SyncedMaster(net, ids)
    master.sync()
    moved = []
    for k in range(n):
        i0 = emu.mech.truth_n - 1
        q_s, qd_s = emu.mech.truth_q[i0].copy(), emu.mech.truth_qd[i0].copy()
        cmd = np.round(_hold(P, q_s, qd_s, W, h) / rated * 1000.0)
        push = PUSH_PERMILLE if k % 2 == 0 else -PUSH_PERMILLE
        cmd[k] += push
        for _ in range(STEPS):
            for d, c in zip(drives, cmd):
                d.rpdo[1]["Target torque"].raw = int(c)
                d.rpdo[1].transmit()
            master.sync()
        i1 = emu.mech.truth_n - 1
        assert i1 == i0 + STEPS
        tau = expected_tau(cmd)
        np.testing.assert_allclose(emu.mech.truth_tau[i0 + 1:i1 + 1], np.tile(tau, (STEPS, 1)),
                                   rtol=0, atol=1e-12)
        replica = PlantN(P, F, PANDA_T, q0=q_s, qd0=qd_s)
        without = PlantN(P, F, PANDA_T, q0=q_s, qd0=qd_s)
        tau0 = tau.copy()
        tau0[k] = expected_tau(cmd - push * (np.arange(n) == k))[k]
        for _ in range(STEPS):
            replica.command(tau)
            replica.advance()
            without.command(tau0)
            without.advance()
        q_true = emu.mech.truth_q[i1]
        np.testing.assert_allclose(q_true, replica.q, rtol=0, atol=1e-10)
        np.testing.assert_allclose(emu.mech.truth_qd[i1], replica.qd, rtol=0, atol=1e-8)
        dq = q_true - without.q
        assert dq[k] * push > 0, (k, dq)                   # joint k moved the push's way
        assert abs(dq[k]) > 20.0 / imp.counts_per_rad[k], (k, dq)   # by many encoder counts
        moved.append(abs(dq[k]) * imp.counts_per_rad[k])
        # every node's TPDO1 is its own joint's encoder
        for j, node_id in enumerate(ids):
            pos, vel = master.tpdo1[node_id]
            assert pos == round(q_true[j] * imp.counts_per_rad[j]) + imp.zero_offset_counts[j]
    print("counts moved by the push, per joint:", np.round(moved))
    st = emu.stats()
    assert st["joints"] == n and st["robot"] == "panda" and st["rpdo_bad_length"] == 0
    assert st["faults"] == [[]] * n and len(st["torque_saturated"]) == n
    tr = emu.truth()
    assert tr["q"].shape[1] == n and tr["tau"].shape[1] == n


def test_realtime_clock_serves_the_puma560():
    """Real time: the physics follows the wall clock between events, six drives enabled."""
    emu, _ = make_emulator(robot="puma560", clock="realtime", imperfections="none")
    ch = _channel("rt")
    th = EmulatorThread(emu, ch).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=ch, receive_own_messages=False)
    try:
        ids = list(range(1, 7))
        drives = _arm_drives(net, ids, [0] * 6)
        net.sync.start(0.005)
        try:
            for d in drives:
                d.state = "OPERATION ENABLED"
            assert all(d.state == "OPERATION ENABLED" for d in drives)
            assert _wait(lambda: emu.mech.truth_n > 20)
        finally:
            net.sync.stop()
        time.sleep(0.05)
        tr = emu.truth()
        assert tr["q"].shape[1] == 6 and np.all(np.diff(tr["t"]) > 0)
        assert emu.plant.t > 0.05                      # wall-clock physics, not per SYNC
        assert np.max(np.abs(tr["q"][-1] - emu.q0)) > 1e-6   # unheld, the arm moves
        assert emu.stats()["faults"] == [[]] * 6
    finally:
        net.disconnect()
        th.stop()


def test_emulator_process_over_socketcand_report_and_truth_have_n_joints(tmp_path):
    from hil.emulator_process import EmulatorProcess

    report, truth = tmp_path / "r.json", tmp_path / "t.npz"
    proc = EmulatorProcess(["--robot", "panda", "--port", "0", "--exit-on-stdin-eof",
                            "--report", str(report), "--truth", str(truth)],
                           ready_timeout=900.0)
    try:
        info = proc.info
        assert info["robot"] == "panda" and info["joints"] == 7 and info["period"] == 0.001
        assert info["node_ids"] == list(range(1, 8)) and "ft" not in info["endpoints"]
        ep = info["endpoints"]["socketcand"]
        net = canopen.Network()
        net.connect(interface="socketcand", host=ep["host"], port=ep["port"],
                    channel=ep["channel"])
        try:
            net.scanner.search()
            assert _wait(lambda: len(set(net.scanner.nodes)) >= 7, 10.0)
            time.sleep(0.3)
            assert sorted(set(net.scanner.nodes)) == list(range(1, 8))
            node = canopen.RemoteNode(7, canopen.import_od(EDS, 7))
            net.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = 2.0
            assert node.sdo[0x6076].raw == 4000
        finally:
            net.disconnect()
    finally:
        proc.stop()
    st = json.loads(report.read_text())
    assert st["joints"] == 7 and len(st["states"]) == 7
    assert len(st["imperfections"]["rated_torque"]) == 7
    z = np.load(truth)
    assert z["q"].shape == (0, 7) and z["tau"].shape == (0, 7)


def test_urdf_file_serves_its_joints(tmp_path):
    path = os.path.join(os.path.dirname(robots.__file__), "puma560.urdf")
    emu, ft = make_emulator(urdf=path, imperfections="none")
    assert ft is None and emu.n == 6 and emu.node_ids == tuple(range(1, 7))
    assert emu.robot == path
    assert [n.rated_nm for n in emu.nodes] == [333.333] * 6     # effort 1000 N m / 3
    assert emu.plant.q.shape == (6,) and emu.mech.truth_q.shape[1] == 6
    emu6, _ = make_emulator(robot="puma560", node_ids=(11, 12, 13, 14, 15, 16))
    assert [n.node_id for n in emu6.nodes] == [11, 12, 13, 14, 15, 16]
    assert emu6.imp.gear_ratio[:3] == (62.61, 107.36, 53.69)


def test_a_joint_without_a_positive_effort_limit_is_refused_by_name(tmp_path):
    import re

    text = robots.urdf_text("puma560")
    bad = tmp_path / "noeffort.urdf"
    bad.write_text(re.sub(r'effort="[^"]*"', 'effort="0"', text, count=1))   # no drive scale
    with pytest.raises(ConfigError) as e:
        make_emulator(urdf=str(bad))
    assert "effort" in e.value.field and "0x6076" in e.value.allowed


def test_three_link_default_is_unchanged():
    emu, _ = make_emulator()
    assert emu.n == 3 and emu.node_ids == (1, 2, 3) and emu.robot == "puma3"
    assert emu.mech.true_arm is None and emu.params is not None
    assert [n.rated_nm for n in emu.nodes] == [100.0, 200.0, 100.0]
    assert list(emu.q0) == [0.0, 0.0, 0.0]
    with pytest.raises(ConfigError) as e:
        make_emulator(node_ids=(1, 2))
    assert e.value.field == "node_ids" and "three" in e.value.allowed


def test_robot_names_agree_with_the_light_argument_module():
    from hil import emulator_args, emulator_core

    assert emulator_args.ROBOTS == emulator_core.ROBOTS == robots.ROBOTS


@pytest.mark.parametrize("argv, field, allowed", [
    (["--robot", "panda", "--contact", "flat"], "contact", "3-link"),
    (["--robot", "puma560", "--contact", "crack"], "contact", "3-link"),
    (["--robot", "panda", "--q0", "0,0,0"], "q0", "7 comma-separated"),
    (["--robot", "puma560", "--qd0", "0,0,0,0,0,0,0"], "qd0", "6 comma-separated"),
    (["--robot", "panda", "--ft"], "ft", "off for panda"),
    (["--robot", "panda", "--tool", "1,0,0,0.05"], "tool", "3-link"),
    (["--robot", "panda", "--trajectory", "circle"], "trajectory", "--q0"),
    (["--robot", "panda", "--node-ids", "1,2,3"], "node-ids", "7 different"),
    (["--robot", "kuka"], "robot", "puma3, puma560, panda"),
    (["--robot", "panda", "--urdf", "x.urdf"], "urdf", "not both"),
    (["--q0", "0,0,0,0"], "q0", "three"),
])
def test_bad_combinations_exit_2_naming_the_flag(argv, field, allowed, capsys):
    assert main(argv + ["--port", "0"]) == 2
    err = capsys.readouterr().err
    assert f"error: {field}" in err and allowed in err, err


def test_imperfections_sized_by_the_arm_and_the_3_link_draws_unchanged():
    from hil.imperfections import Imperfections

    three = Imperfections.seeded(0)
    assert three.joints == 3 and three.zero_offset_counts == (70, 28, 2)     # every earlier run's
    assert three.amp_gain[0] == 0.9816389409574477 and three.ft_bias[0] == 0.17449996586169148
    seven = Imperfections.seeded(0, rated_torque=(29.0,) * 4 + (4.0,) * 3)
    assert seven.joints == 7
    for name in ("counts_per_rad", "zero_offset_counts", "amp_gain", "amp_offset",
                 "torque_limit", "gear_ratio"):
        assert len(getattr(seven, name)) == 7, name
    assert seven.torque_limit == (87.0,) * 4 + (12.0,) * 3
    assert len(seven.ft_bias) == 6 and len(Imperfections.ideal(rated_torque=(1.0,) * 6).amp_gain) == 6
    with pytest.raises(ConfigError) as e:
        Imperfections.seeded(0, rated_torque=(1.0,) * 7, amp_gain=(1.0,) * 3)
    assert e.value.field == "amp_gain" and "7" in e.value.allowed
