"""HIL emulator: bit timing, drive/NMT behaviour, lockstep determinism, transports, process life."""
from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest
from hypothesis import given, strategies as st
from types import SimpleNamespace

from drivers import can_protocol as cp
from drivers import cia402
from firmware_py.errors import ConfigError
from drivers import can_timing as ct
from hil.emulator import Emulator
from hil.imperfections import Imperfections
from hil.procs import alive, children, wait_gone

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ------------------------------------------------------------------------------ bit timing
def _reference_bits(arb_id: int, data: bytes) -> int:
    """Independent construction: the bit list, CRC-15 by long division, explicit stuffing."""
    bits = [0] + [(arb_id >> i) & 1 for i in range(10, -1, -1)] + [0, 0, 0]
    bits += [(len(data) >> i) & 1 for i in range(3, -1, -1)]
    for b in data:
        bits += [(b >> i) & 1 for i in range(7, -1, -1)]
    # CRC: remainder of bits * x^15 divided by the generator x^15+x^14+x^10+x^8+x^7+x^4+x^3+1
    gen = [1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0, 1, 1, 0, 0, 1]
    work = bits + [0] * 15
    for i in range(len(bits)):
        if work[i]:
            for k in range(16):
                work[i + k] ^= gen[k]
    crc = work[-15:]
    region = bits + crc
    out, run, last = [], 0, None
    for b in region:
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out.append(1 - b)
            last, run = 1 - b, 1
    return len(out) + 10 + 3


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_frame_bits_match_reference(arb_id, data):
    n = ct.frame_bits(arb_id, data)
    assert n == _reference_bits(arb_id, data)
    assert ct.nominal_bits(len(data)) <= n <= ct.worst_case_bits(len(data))


def test_frame_bits_known_values():
    assert ct.nominal_bits(0) == 47 and ct.nominal_bits(8) == 111
    assert ct.frame_bits(0x080) == _reference_bits(0x080, b"")
    # all-zero data stuffs as much as it can: a run of 5 zeros every 5 bits
    assert ct.frame_bits(0x000, bytes(8)) > ct.frame_bits(0x155, bytes([0x55] * 8))
    with pytest.raises(ConfigError):
        ct.frame_bits(0x100, bytes(9))
    with pytest.raises(ConfigError):
        ct.check_bitrate(123)


def test_bus_model_serialises_and_load_at_1khz():
    bus = ct.BusModel(1_000_000)
    t1 = bus.occupy(0.0, 100)
    t2 = bus.occupy(0.0, 100)           # ready at the same time: waits for the first
    assert t1 == pytest.approx(100e-6) and t2 == pytest.approx(200e-6)
    assert bus.max_queue_delay == pytest.approx(100e-6)
    # one 1 kHz cycle of the standard mapping: SYNC + 3 x (TPDO1 + TPDO2 + RPDO1), realistic data
    rng = np.random.default_rng(1)
    bits = []
    for _ in range(200):
        b = ct.frame_bits(0x080)
        for n in (1, 2, 3):
            t1, t2, rp = bytearray(8), bytearray(4), bytearray(4)
            cp.encode_tpdo1(t1, int(rng.integers(-10**5, 10**5)), int(rng.integers(-10**5, 10**5)))
            cp.encode_tpdo2(t2, 0x1637, int(rng.integers(-2000, 2000)))
            cp.encode_rpdo1(rp, int(rng.integers(-2000, 2000)), 0x0F)
            b += ct.frame_bits(0x180 + n, t1) + ct.frame_bits(0x280 + n, t2) + \
                ct.frame_bits(0x200 + n, rp)
        bits.append(b)
    load = np.mean(bits) * 1000 / 1e6
    nominal = (ct.nominal_bits(0) + 3 * (ct.nominal_bits(8) + 2 * ct.nominal_bits(4))) / 1000
    worst = (ct.worst_case_bits(0) + 3 * (ct.worst_case_bits(8) + 2 * ct.worst_case_bits(4))) / 1000
    assert nominal == 0.854 and worst == 1.030
    assert nominal <= load <= worst          # between no stuffing and worst-case stuffing
    assert 0.87 < load < 0.93                # what these frames actually cost: ~90 %


def test_bus_budget_of_the_standard_mapping():
    b = ct.bus_budget((200.0, 1000.0))
    assert b["frames_per_cycle"] == 10
    assert b["bits_per_cycle"]["nominal"] == 854 and b["bits_per_cycle"]["worst"] == 1030
    assert 854 < b["bits_per_cycle"]["typical"] < 1030
    r200, r1k = b["rates"]["200"], b["rates"]["1000"]
    assert r200["nominal_pct"] < r200["typical_pct"] < r200["worst_pct"] < 21.0
    assert r1k["worst_pct"] > 100.0 > r1k["typical_pct"] > 85.0     # 1 kHz: no worst-case margin
    assert 960 < b["max_rate_hz"]["100pct_worst"] < 1000
    # the SYNC and six TPDOs alone, worst case: 55 + 3 (135 + 95) bits = 745 us at 1 Mbit/s
    assert b["read_phase_us_worst"] == pytest.approx(745.0)
    assert ct.main(["--rates", "200"]) == 0 and ct.main(["--bitrate", "7"]) == 2


# ------------------------------------------------------------------------------ core
class Bus:
    """Drive an Emulator directly: frames in, frames out (no transport)."""

    def __init__(self, emu: Emulator, t0: float = 0.0):
        self.emu, self.t = emu, t0
        emu.connect(t0)

    def send(self, arb, data=b"", dt=1e-4):
        self.t += dt
        self.emu.on_frame(arb, bytes(data), self.t)
        return self.take()

    def take(self):
        return self.emu.pop_due(self.t + 1.0)

    def nmt_start(self):
        b = bytearray(2)
        cp.encode_nmt(b, cp.NmtCommand.START, 0)
        return self.send(0, b)

    def rpdo(self, node, torque, cw):
        b = bytearray(4)
        cp.encode_rpdo1(b, torque, cw)
        return self.send(cp.rpdo1_cob_id(node), b)

    def sync(self):
        return self.send(cp.SYNC_COB_ID)


def tpdos(frames):
    """{node: TPDO1 + TPDO2 fields} of the nodes that sent both."""
    one = {a - 0x180: cp.decode_tpdo1(d) for a, d in frames if 0x181 <= a <= 0x183}
    two = {a - 0x280: cp.decode_tpdo2(d) for a, d in frames if 0x281 <= a <= 0x283}
    return {n: SimpleNamespace(position=one[n].position, velocity=one[n].velocity,
                               statusword=two[n].statusword, torque=two[n].torque)
            for n in one if n in two}


def arm(bus: Bus):
    for _ in range(6):
        st = tpdos(bus.sync())
        if all(cia402.decode_statusword(p.statusword) == cia402.State.OPERATION_ENABLED
               for p in st.values()) and len(st) == 3:
            return
        for n, p in st.items():
            bus.rpdo(n, 0, cia402.arming_controlword(cia402.decode_statusword(p.statusword)))
    raise AssertionError("drives did not arm")


def test_bootup_heartbeat_then_pdos_only_when_operational():
    emu = Emulator(q0=(0.1, 0.5, -0.5))
    bus = Bus(emu)
    boot = bus.take()
    assert sorted(boot) == [(0x701, b"\x00"), (0x702, b"\x00"), (0x703, b"\x00")]
    assert tpdos(bus.sync()) == {}                  # pre-operational: no PDOs
    bus.nmt_start()
    st = tpdos(bus.sync())
    assert sorted(st) == [1, 2, 3]
    assert all(cia402.decode_statusword(p.statusword) == cia402.State.SWITCH_ON_DISABLED for p in st.values())
    cpr = emu.imp.counts_per_rad[0]
    assert st[1].position == round(0.1 * cpr)


def test_lockstep_first_enabled_sync_is_sample_zero_and_each_sync_one_period():
    q0 = (0.0, 0.6, -0.6)
    emu = Emulator(q0=q0, period=0.005)
    bus = Bus(emu)
    bus.nmt_start()
    arm(bus)
    assert emu.started and emu.plant.t == 0.0           # no advance at sample 0
    assert np.allclose(emu.plant.q, q0)
    bus.rpdo(1, 0, 0x0F)
    bus.rpdo(2, 300, 0x0F)
    bus.rpdo(3, 100, 0x0F)
    bus.sync()
    assert emu.plant.t == pytest.approx(0.005)
    assert np.allclose(emu.tau, [0.0, 60.0, 10.0])       # per mille of 200 / 100 N m
    assert emu.stats()["rpdo_lost"] == 0


def test_lockstep_is_deterministic_with_imperfections():
    def run():
        emu = Emulator(q0=(0.0, 0.6, -0.6), imperfections=Imperfections.seeded(7))
        bus = Bus(emu)
        bus.nmt_start()
        arm(bus)
        out = []
        for k in range(50):
            for n in (1, 2, 3):
                bus.rpdo(n, (37 * k * n) % 900 - 450, 0x0F)
            out += bus.sync()
        return out, emu.plant.x.copy()

    a, xa = run()
    b, xb = run()
    assert a == b and np.array_equal(xa, xb)


def test_rpdo_periods_without_set_point_and_extra_set_points_counted():
    """No sequence byte: the drive counts SYNC periods without an RPDO (lost) and RPDOs beyond
    one per period (dup) while running."""
    emu = Emulator()
    bus = Bus(emu)
    bus.nmt_start()
    arm(bus)
    bus.rpdo(1, 0, 0x0F)
    bus.rpdo(1, 0, 0x0F)                             # node 1 twice, nodes 2 and 3 silent
    bus.sync()
    st = emu.stats()
    assert st["rpdo_dup"] == 1 and st["rpdo_lost"] == 2


def test_rpdo_timeout_faults_with_emcy_and_fault_reset_clears():
    emu = Emulator(rpdo_timeout=3)
    bus = Bus(emu)
    bus.nmt_start()
    arm(bus)
    frames = []
    for _ in range(4):
        frames += bus.sync()
    emcy = [(a, cp.decode_emcy(d)) for a, d in frames if 0x081 <= a <= 0x083]
    assert {a for a, _ in emcy} == {0x081, 0x082, 0x083}
    assert all(e.error_code == cp.EMCY_RPDO_TIMEOUT for _, e in emcy)
    st = tpdos(bus.sync())
    assert all(cia402.decode_statusword(p.statusword) == cia402.State.FAULT for p in st.values())
    assert emu.braked.all()
    # fault reset (rising edge of bit 7) -> switch on disabled, EMCY 0x0000
    out = bus.rpdo(2, 0, 0x00) + bus.rpdo(2, 0, 0x80)
    assert any(a == 0x082 and cp.decode_emcy(d).is_reset for a, d in out)
    assert emu.nodes[1].drive.state == cia402.State.SWITCH_ON_DISABLED


def test_injected_fault_brakes_joint_and_others_continue():
    emu = Emulator(q0=(0.0, 0.6, -0.6))
    bus = Bus(emu)
    bus.nmt_start()
    arm(bus)
    out = []
    emu.fault(0, now=bus.t)
    out += bus.take()
    q1 = emu.plant.q[0]
    for k in range(5):
        for n in (1, 2, 3):
            bus.rpdo(n, 500, 0x0F)
        out += bus.sync()
    assert any(a == 0x081 and cp.decode_emcy(d).error_code == cp.EMCY_OVERCURRENT for a, d in out)
    assert emu.plant.q[0] == q1 and emu.plant.qd[0] == 0.0      # held by its brake
    assert emu.plant.qd[1] != 0.0


def test_imperfections_applied_to_counts_and_torque():
    imp = Imperfections.seeded(3)
    emu = Emulator(q0=(0.2, 0.5, -0.4), imperfections=imp)
    bus = Bus(emu)
    bus.nmt_start()
    st = tpdos(bus.sync())
    cpr = imp.counts_per_rad
    for j, n in enumerate((1, 2, 3)):
        assert st[n].position == round(emu.q0[j] * cpr[j]) + imp.zero_offset_counts[j]
    arm(bus)
    bus.rpdo(2, 32767, 0x0F)                         # far beyond the amplifier's limit
    assert emu.tau[1] == pytest.approx(imp.torque_limit[1])
    assert emu.nodes[1].drive.internal_limit
    assert Imperfections.seeded(3) == imp and Imperfections.seeded(4) != imp
    with pytest.raises(ConfigError):
        Imperfections.seeded(0, "bogus")


def test_emulator_rejects_bad_config():
    with pytest.raises(ConfigError) as e:
        Emulator(node_ids=(1, 2, 200))
    assert e.value.field == "node_id"
    with pytest.raises(ConfigError):
        Emulator(clock="fast")
    with pytest.raises(ConfigError):
        Emulator(bitrate=1234)


# ------------------------------------------------------------------------------ transports
def _serve_in_thread(emu, **kw):
    import threading

    from hil.emulator import serve

    emu.warmup()      # as EmulatorThread and the emulator process do: no compile mid-exchange
    stop = threading.Event()
    th = threading.Thread(target=serve, args=(emu,), kwargs=dict(stop=stop, **kw), daemon=True)
    th.start()
    return stop, th


def test_socketcand_server_with_python_can_client():
    from hil.socketcand_server import SocketcandServer

    srv = SocketcandServer(port=0)
    emu = Emulator()
    stop, th = _serve_in_thread(emu, socketcand=srv)
    try:
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0",
                      tcp_tune=True)
        try:
            got = [bus.recv(10.0) for _ in range(3)]          # generous: a loaded machine
            assert sorted(m.arbitration_id for m in got if m) == [0x701, 0x702, 0x703]
            bus.send(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False))
            t_sync = time.time()                # before the SYNC leaves: its TPDOs come after
            bus.send(can.Message(arbitration_id=0x80, data=[], is_extended_id=False))
            ids = set()
            t_end = time.monotonic() + 10
            while len(ids) < 6 and time.monotonic() < t_end:
                m = bus.recv(0.5)
                if m is not None and m.arbitration_id & 0x780 in (0x180, 0x280):
                    ids.add(m.arbitration_id)
                    assert m.dlc == (8 if m.arbitration_id < 0x200 else 4)
                    assert not m.is_extended_id
                    assert t_sync <= m.timestamp <= time.time()   # the emulator's bus time
            assert ids == {0x181, 0x182, 0x183, 0x281, 0x282, 0x283}
            # several clients at once (a bus monitor): tests/test_socketcand.py
        finally:
            bus.shutdown()
        with pytest.raises(can.CanError):
            can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="vcan9")
        assert srv.frames_rx >= 2 and emu.nmt_rx == 1
    finally:
        stop.set()
        th.join(2)
        srv.close()


def test_socketcand_server_loopback_only():
    from hil.socketcand_server import SocketcandServer

    with pytest.raises(ConfigError):
        SocketcandServer(host="0.0.0.0")


def test_slcan_pty_with_python_can_slcan_driver():
    from hil.slcan_pty import SlcanPty

    pty = SlcanPty()
    emu = Emulator()
    stop, th = _serve_in_thread(emu, slcan=pty)
    try:
        t0 = time.monotonic()
        bus = can.Bus(interface="slcan", channel=pty.path, bitrate=500_000, sleep_after_open=0)
        assert time.monotonic() - t0 < 1.0
        try:
            bus.send(can.Message(arbitration_id=0, data=[1, 0], is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x80, data=[], is_extended_id=False))
            ids = set()
            t_end = time.monotonic() + 3
            while len(ids) < 3 and time.monotonic() < t_end:
                m = bus.recv(0.2)
                if m is not None and 0x181 <= m.arbitration_id <= 0x183:
                    ids.add(m.arbitration_id)
            assert ids == {0x181, 0x182, 0x183}
            assert pty.bitrate == 500_000
        finally:
            bus.shutdown()
        time.sleep(0.1)
        assert not pty.is_open            # python-can's shutdown sends C
    finally:
        stop.set()
        th.join(2)
        pty.close()


def test_pty_writes_never_block_when_the_client_does_not_read():
    from hil.slcan_pty import SlcanPty

    pty = SlcanPty()
    try:
        pty.is_open = True
        t0 = time.monotonic()
        for i in range(20000):           # ~440 kB into a pty nobody reads
            pty.send_frame(0x181, bytes(8))
        assert time.monotonic() - t0 < 2.0
        assert pty.frames_dropped > 0 and pty.out.pending
    finally:
        pty.close()


# ------------------------------------------------------------------------------ process
def _start(*extra):
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.Popen([sys.executable, "-m", "nnctl", "emulate", "--port", "0",
                          *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env, start_new_session=True)
    r, _, _ = select.select([p.stdout], [], [], 20)
    assert r, "emulator did not print its endpoints"
    return p, json.loads(p.stdout.readline())


def test_nnctl_emulate_start_stop_leaves_no_process(tmp_path):
    report = tmp_path / "r.json"
    p, info = _start("--transport", "socketcand,slcan", "--report", str(report))
    try:
        assert info["pid"] == p.pid
        ep = info["endpoints"]
        assert os.path.exists(ep["slcan"]) and os.path.exists(ep["ft"])
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=ep["socketcand"]["port"],
                      channel="can0")
        assert bus.recv(2.0).arbitration_id in (0x701, 0x702, 0x703)
        bus.shutdown()
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
        st = json.loads(report.read_text())
        assert st["reason"] == "stopped" and st["frames_tx"] >= 3
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)
        p.stdout.close(), p.stderr.close(), p.stdin.close()
    assert not alive(p.pid) and p.pid not in children()


def test_emulator_exits_when_its_parent_dies():
    # a parent that starts the emulator (stdin pipe, as nnctl hil does) and is then SIGKILLed
    code = ("import subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-m', 'hil.emulator', '--port', '0', '--no-ft',"
            " '--exit-on-stdin-eof'], stdin=subprocess.PIPE, stdout=subprocess.PIPE,"
            " start_new_session=True)\n"
            "print(p.stdout.readline().decode().strip(), flush=True)\n"
            "time.sleep(60)\n")
    env = dict(os.environ, PYTHONPATH=ROOT)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env)
    try:
        r, _, _ = select.select([parent.stdout], [], [], 20)
        assert r
        info = json.loads(parent.stdout.readline())
        pid = info["pid"]
        assert alive(pid)
        parent.kill()
        parent.wait(5)
        assert wait_gone(pid, 10), "emulator outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(5)
        parent.stdout.close()


@pytest.mark.parametrize("args, field", [
    (["--transport", "vcan"], "transport"), (["--clock", "fast"], "clock"),
    (["--bitrate", "42"], "bitrate"), (["--ft-baud", "1234"], "baud"),
    (["--host", "0.0.0.0"], "host"), (["--q0", "1,2"], "q0"), (["--imperfections", "x"], "imperf")])
def test_nnctl_emulate_bad_input_exit_2(args, field, capsys):
    from nnctl.main import main

    assert main(["emulate", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nnctl emulate: error: ") and field in err
    assert children() == []


def test_contact_hook_feeds_the_force_sensor():
    import inspect

    from hil.plant import Plant

    if "contact" not in inspect.signature(Plant).parameters:
        pytest.skip("plant without contact support")
    from firmware_py.model import RobotModel, nominal
    from hil.environment import Environment

    env = Environment("flat", ke=1000.0)                 # wall x = 0.55 m, pushed along +x
    q0 = RobotModel(nominal()).ik(np.array([0.56, 0.0, 0.5]))
    from hil.ft_pty import FtSensorPty

    ft = FtSensorPty()
    try:
        emu = Emulator(q0=q0, contact=env, ft=ft)
        bus = Bus(emu)
        bus.nmt_start()
        arm(bus)
        # 1000 N/m x 10 mm along +x (base), streamed in the sensor frame (x along link 3)
        from firmware_py.model.kinematics import sensor_rotation

        f_base = sensor_rotation(emu.plant.q) @ emu.wrench[0:3]
        assert f_base == pytest.approx([10.0, 0.0, 0.0], rel=1e-3, abs=1e-9)
        assert emu.stats()["contact"]["ke_n_per_m"] == 1000.0      # the hidden truth
        n = ft.frames_sent
        bus.sync()
        assert ft.frames_sent == n + 1                  # one F/T frame per SYNC in lockstep
    finally:
        ft.close()


@pytest.mark.parametrize("step", [1, 100, 250])
def test_velocity_actual_moves_in_the_drive_resolution(step):
    """0x606C is an i32 in counts/s on the wire; the emulated drive's estimate moves in steps of
    ``velocity_step_counts_s`` (default 100 counts/s, the resolution lockstep figures rely on)."""
    emu = Emulator(q0=(0.1, 0.5, -0.5), qd0=(0.3, -0.7, 1.1),
                   imperfections=Imperfections.ideal(velocity_step_counts_s=step))
    bus = Bus(emu)
    bus.take()
    bus.nmt_start()
    st = tpdos(bus.sync())
    cpr = emu.imp.counts_per_rad
    for node, qd in zip((1, 2, 3), (0.3, -0.7, 1.1)):
        v = st[node].velocity
        assert v % step == 0
        assert abs(v - qd * cpr[node - 1]) <= step / 2


def test_velocity_resolution_default_and_range():
    assert Imperfections.ideal().velocity_step_counts_s == 100
    assert Imperfections.seeded(3).velocity_step_counts_s == 100
    for bad in (0, -5, 1.5, 20_000, True):
        with pytest.raises(ConfigError, match="velocity_step_counts_s"):
            Imperfections.ideal(velocity_step_counts_s=bad)
