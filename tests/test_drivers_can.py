"""CanDriveSet (CiA 402 drives over python-can) against the emulator on the virtual bus."""
from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest

from drivers import base, can_protocol as cp, cia402
from drivers.can_drives import CanDriveSet, DriveCalibration, DriveError
from firmware_py.errors import ConfigError
from hil.emulator import Emulator, EmulatorThread
from hil.imperfections import Imperfections

_ids = itertools.count()


@pytest.fixture
def rig():
    """(emulator, drive set) on a fresh virtual channel; everything closed afterwards."""
    made = []

    def make(emu_kwargs=None, **ds_kwargs):
        ch = f"test-drivers-{next(_ids)}"
        emu = Emulator(**(emu_kwargs or {}))
        th = EmulatorThread(emu, ch)
        ds_kwargs.setdefault("read_timeout", 1.0)
        ds = CanDriveSet(interface="virtual", channel=ch, **ds_kwargs)
        made.append((th, ds))
        th.start()                    # after the master's bus exists: it sees the boot-ups
        return emu, ds

    yield make
    for th, ds in made:
        ds.close()
        th.stop()
        assert not th.thread.is_alive()


def test_enable_runs_nmt_start_and_arming(rig):
    emu, ds = rig(dict(q0=(0.1, 0.6, -0.6)))
    ds.enable()
    assert ds.operation_enabled and ds.mode == "enabled" and ds.fault is None
    assert all(n.nmt.state == cp.NmtState.OPERATIONAL for n in emu.nodes)
    # switch on disabled -> ready -> switched on -> enabled: 4 SYNCs, 3 arming RxPDO sets
    assert ds.stats.syncs == 4 and ds.stats.rpdo_tx == 9
    assert ds.stats.bootups == 3
    q, qd = np.zeros(3), np.zeros(3)
    seq = ds.read(q, qd)
    assert seq == 0 and np.allclose(q, (0.1, 0.6, -0.6), atol=2e-5)
    assert ds.read(q, qd) == 0          # no write since: same sample, no new SYNC
    assert ds.stats.syncs == 4


def test_torque_and_position_conversions(rig):
    cal = DriveCalibration(rated_torque=(50.0, 100.0, 80.0))
    imp = Imperfections.ideal(rated_torque=(50.0, 100.0, 80.0))
    emu, ds = rig(dict(q0=(0.0, 0.6, -0.6), imperfections=imp), calibration=cal)
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    ds.read(q, qd)
    ds.write(np.array([1.25, -20.0, 8.0]))
    seq = ds.read(q, qd)
    assert seq == 1
    assert np.allclose(emu.truth_tau[1], [1.25, -20.0, 8.0])      # per mille: 25, -200, 100
    assert np.allclose(q, emu.plant.q, atol=1.0 / cal.counts_per_rad[0])
    assert np.allclose(qd, emu.plant.qd, atol=100.0 / cal.counts_per_rad[0])


def test_zero_offsets_and_calibration(rig):
    imp = Imperfections.ideal(zero_offset_counts=(1000, -2000, 50))
    emu, ds = rig(dict(q0=(0.0, 0.5, -0.5), imperfections=imp))
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    ds.read(q, qd)
    cpr = ds.calibration.counts_per_rad[0]
    assert q[0] == pytest.approx(1000 / cpr) and q[1] == pytest.approx(0.5 - 2000 / cpr, abs=1e-4)
    # a calibrated master removes them
    cal = DriveCalibration.from_dict({"zero_offset_counts": [1000, -2000, 50]})
    assert DriveCalibration.from_dict(cal.to_dict()) == cal
    with pytest.raises(ConfigError):
        DriveCalibration.from_dict({"gain": 2})
    with pytest.raises(ConfigError):
        DriveCalibration(counts_per_rad=(1.0, 0.0, 1.0))


def test_torque_saturation_flag(rig):
    emu, ds = rig()
    ds.enable()
    ds.write(np.array([1e6, 0.0, -1e6]))     # beyond +-32.767 x rated
    assert ds.stats.torque_saturated == 2
    ds.write(np.array([math.nan, 0.0, 0.0]))
    assert ds.stats.torque_saturated == 3


def test_read_never_blocks_without_emulator():
    bus = can.Bus(interface="virtual", channel=f"nobody-{next(_ids)}")
    ds = CanDriveSet(bus, read_timeout=0.02)
    try:
        q, qd = np.zeros(3), np.zeros(3)
        t0 = time.perf_counter()
        assert ds.read(q, qd) == -1
        assert time.perf_counter() - t0 < 0.5
        assert ds.stats.tpdo_missing == 3 and ds.stats.stale_reads == 1
    finally:
        ds.close()
        bus.shutdown()


def test_absent_node_is_a_named_error(rig):
    emu, ds = rig(node_ids=(1, 2, 4), enable_timeout=0.3, probe_timeout=0.02)
    with pytest.raises(ConfigError) as e:
        ds.enable()
    assert e.value.field == "node_id" and e.value.value == 4


@pytest.mark.parametrize("ids", [(1, 2, 200), (0, 1, 2), (1, 1, 2), (1, 2)])
def test_bad_node_ids_rejected(ids):
    bus = can.Bus(interface="virtual", channel=f"bad-{next(_ids)}")
    try:
        with pytest.raises(ConfigError) as e:
            CanDriveSet(bus, node_ids=ids)
        assert e.value.field in ("node_id", "node_ids")
    finally:
        bus.shutdown()


def test_unknown_interface_and_missing_tty():
    with pytest.raises(ConfigError) as e:
        CanDriveSet(interface="udp_multicast", channel="x")
    assert e.value.field == "interface"
    with pytest.raises(ConfigError) as e:
        CanDriveSet(interface="slcan", channel="/dev/does-not-exist")
    assert e.value.field == "channel"
    with pytest.raises(ConfigError) as e:
        CanDriveSet(interface="socketcand", channel="can0",
                    bus_kwargs={"host": "127.0.0.1", "port": 1})
    assert e.value.field == "channel"


def test_emcy_sets_fault_and_enable_resets_it(rig):
    emu, ds = rig()
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    emu.fault(1, cp.EMCY_OVERCURRENT)
    for _ in range(3):
        ds.write(np.zeros(3))
        ds.read(q, qd)
    assert ds.fault is not None and "EMCY 0x2310" in ds.fault
    assert ds.state[1] == cia402.State.FAULT
    assert ds.emcy[0][1:3] == (2, cp.EMCY_OVERCURRENT)
    # the master never re-arms on its own: the faulted drive gets disable voltage
    ds.write(np.ones(3))
    assert ds.masters[1].last_controlword == cia402.CONTROLWORD_DISABLE_VOLTAGE
    ds.enable()                                   # fault reset + arming
    assert ds.operation_enabled and ds.fault is None
    assert any(c == cp.EMCY_NO_ERROR for _, _, c, _ in ds.emcy)


def test_persistent_fault_that_does_not_reset_times_out(rig):
    emu, ds = rig(enable_timeout=0.3, probe_timeout=0.05)
    t_end = time.monotonic() + 2
    while not emu.connected and time.monotonic() < t_end:
        time.sleep(0.01)
    time.sleep(0.05)
    emu.nodes[2].drive.fault(cp.EMCY_MOTOR_OVERTEMPERATURE, persistent=True)
    with pytest.raises(DriveError):
        ds.enable()


def test_heartbeat_timeout_detected(rig):
    t = [0.0]
    emu, ds = rig(heartbeat_timeout=0.3, time_fn=lambda: t[0])
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    assert all(h.alive for h in ds.heartbeats)
    t[0] = 1.0                                    # nothing heard for 1 s (the time base is ours)
    ds.write(np.zeros(3))
    ds.read(q, qd)
    assert ds.stats.heartbeat_timeouts == 3 and "heartbeat lost" in ds.fault


def test_brake_and_disable_controlwords(rig):
    emu, ds = rig()
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    ds.brake()
    assert all(m.last_controlword == cia402.CONTROLWORD_QUICK_STOP for m in ds.masters)
    ds.read(q, qd)          # drives: quick stop -> ramp done -> switch on disabled
    ds.write(np.ones(3))    # writes after a brake stay at zero torque
    ds.read(q, qd)
    assert all(n.drive.state == cia402.State.SWITCH_ON_DISABLED for n in emu.nodes)
    assert emu.braked.all() and np.all(emu.tau == 0)
    ds.enable()
    ds.disable()
    ds.read(q, qd)
    assert all(n.drive.state == cia402.State.SWITCH_ON_DISABLED for n in emu.nodes)


def test_close_is_idempotent_and_stops_pdos(rig):
    emu, ds = rig()
    ds.enable()
    ds.close()
    ds.close()
    time.sleep(0.05)
    assert all(n.nmt.state == cp.NmtState.STOPPED for n in emu.nodes)
    assert all(n.drive.state == cia402.State.SWITCH_ON_DISABLED for n in emu.nodes)
    q, qd = np.zeros(3), np.zeros(3)
    ds.write(np.zeros(3))                         # no-ops after close
    assert ds.read(q, qd) == ds.seq


def test_registry_and_hardware(rig):
    emu, _ = rig()
    bus = can.Bus(interface="virtual", channel="registry-only")
    try:
        ds = base.create("encoder", "can", bus=bus)
        assert isinstance(ds, CanDriveSet) and isinstance(ds, base.Amplifier)
        assert base.create("amplifier", "can", bus=bus).bus is bus
        hw = base.Hardware(ds, ds)
        hw.close()                                # encoder and amplifier are one object
        assert ds._closed
    finally:
        bus.shutdown()
    with pytest.raises(ConfigError):
        base.create("encoder", "canopen")


def test_listeners_see_every_frame(rig, tmp_path):
    path = tmp_path / "x.asc"
    logger = can.Logger(str(path))
    emu, ds = rig(listeners=[logger])
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    for _ in range(5):
        ds.write(np.ones(3))
        ds.read(q, qd)
    n = ds.stats.frames_tx + ds.stats.frames_rx
    logger.stop()
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) == n
    assert sum(m.arbitration_id == cp.SYNC_COB_ID for m in msgs) == ds.stats.syncs


class _ScriptedBus:
    """A python-can-like bus that answers each SYNC with a scripted list of TPDO sets:
    ``script[k]`` = [(stamp cycle, position counts), ...] delivered after SYNC k, each set
    stamped with the bus time of the SYNC it answers (a late delivery keeps its stamp)."""

    def __init__(self, script):
        self.script, self.k, self.queue, self.sync_time = script, -1, [], {}

    def send(self, msg, timeout=None):
        if msg.arbitration_id != cp.SYNC_COB_ID:
            return
        time.sleep(0.001)              # windows at least 1 ms apart
        self.k += 1
        self.sync_time[self.k] = time.time()
        for stamp, pos in self.script[self.k]:
            for n in (1, 2, 3):
                t1, t2 = bytearray(8), bytearray(4)
                cp.encode_tpdo1(t1, pos + n, 0)
                cp.encode_tpdo2(t2, 0x0627, 0)
                for cob, data in ((0x180 + n, t1), (0x280 + n, t2)):
                    self.queue.append(can.Message(arbitration_id=cob, data=data,
                                                  is_extended_id=False,
                                                  timestamp=self.sync_time[stamp]))

    def recv(self, timeout=None):
        return self.queue.pop(0) if self.queue else None

    def shutdown(self):
        pass


@pytest.mark.parametrize("bus_timestamps", [True, False])
def test_a_tpdo_set_stamped_before_this_sync_is_never_fresh(bus_timestamps):
    """The real-time can_delay / can_reorder case, deterministic: cycle 1's window receives
    only cycle 0's set (delivered late); cycle 2's receives cycle 1's late set before its own.
    By bus timestamp both late sets are discarded (tpdo_late): cycle 1 is stale, cycle 2 uses
    its own data. By arrival alone (bus_timestamps=False) cycle 1 would take cycle 0's set."""
    script = [[(0, 1000)], [(0, 1000)], [(1, 2000), (2, 3000)]]
    bus = _ScriptedBus(script)
    ds = CanDriveSet(bus, configure=False, read_timeout=0.02, bus_timestamps=bus_timestamps)
    q, qd = np.zeros(3), np.zeros(3)
    cpr = ds.calibration.counts_per_rad[0]
    assert ds.read(q, qd) == 0 and q[0] * cpr == pytest.approx(1001)
    ds.write(np.zeros(3))
    seq1 = ds.read(q, qd)
    ds.write(np.zeros(3))
    seq2 = ds.read(q, qd)
    if bus_timestamps:
        assert seq1 == 0 and ds.stats.stale_reads == 1           # cycle 1: stale, seen as such
        assert seq2 == 1 and q[0] * cpr == pytest.approx(3001)   # cycle 2: its own set
        assert ds.stats.tpdo_late == 12
    else:
        assert seq1 == 1                                          # the old set taken as fresh
        assert seq2 == 2 and q[0] * cpr == pytest.approx(2001)   # and one period old again


def test_statusword_tpdo_on_every_10th_sync_at_1_khz(rig):
    """The mapping planned for 1 kHz (drivers.canopen_config.default_nodes: TPDO2, statusword
    and torque actual, on every 10th SYNC): the start-up writes transmission type 10, every
    cycle's sample is fresh with TPDO1 alone, the statusword still arrives; a drive whose
    TPDO2 stops coming is stale after 10 + 1 SYNCs (its statusword too old to act on)."""
    from drivers.canopen_config import default_nodes

    emu, ds = rig({"period": 0.001}, nodes=default_nodes((1, 2, 3), 1000.0))
    ds.enable()
    assert [t.every for t in emu.nodes[0].tpdos] == [1, 10]      # written over SDO
    q, qd = np.zeros(3), np.zeros(3)
    seq0 = ds.read(q, qd)
    for k in range(1, 31):
        ds.write(np.zeros(3))
        assert ds.read(q, qd) == seq0 + k
    assert ds.stats.stale_reads == 0 and ds.stats.tpdo_late == 0
    assert all(s == cia402.State.OPERATION_ENABLED for s in ds.state)
    emu.nodes[1].tpdos[1].every = 10_000          # node 2's statusword TPDO stops coming
    fresh = 0
    for _ in range(15):
        ds.write(np.zeros(3))
        s = ds.seq
        fresh += ds.read(q, qd) != s
    assert 8 <= fresh <= 11 and ds.stats.stale_reads == 15 - fresh


def _first_change(rig, mode, rate, k0=10, n=25):
    """Index of the first sample that differs from a zero-torque run when a torque step is
    written in cycle k0, and the ids of the last write."""
    from drivers.canopen_config import default_nodes

    runs = []
    for step in (False, True):
        emu, ds = rig({"period": 1.0 / rate, "q0": (0.1, 0.6, -0.6)},
                      nodes=default_nodes((1, 2, 3), rate), sync_at=mode)
        sent = []

        class Tap(can.Listener):
            def on_message_received(self, msg):
                if not msg.is_rx:
                    sent.append(msg.arbitration_id)
        ds.listeners.append(Tap())
        ds.enable()
        q, qd = np.zeros(3), np.zeros(3)
        out = []
        for k in range(n):
            ds.read(q, qd)
            out.append(np.concatenate([q, qd]))
            ds.write(np.full(3, 100.0) if step and k >= k0 else np.zeros(3))
        assert ds.stats.stale_reads == 0
        runs.append(np.array(out))
    diff = np.nonzero(np.any(runs[0] != runs[1], axis=1))[0]
    return int(diff[0]) - k0, sent[-4:]


@pytest.mark.parametrize("rate", [200.0, 1000.0])
def test_sync_at_write_sends_the_sync_first_and_acts_one_period_later(rig, rate):
    """sync_at "read": the torque written in cycle k acts from SYNC k on (lockstep: over the
    period it was computed in, the first sample to show it is k + 1). sync_at "write": the
    write is SYNC k+1 then RPDO1 x 3 (the SYNC wins arbitration; the drives sample, then the
    set-points arrive), so in lockstep it acts one period later (sample k + 2), as over a real
    bus where it arrives about a period after its sample."""
    lag_read, ids_read = _first_change(rig, "read", rate)
    lag_write, ids_write = _first_change(rig, "write", rate)
    assert (lag_read, lag_write) == (1, 2)
    assert ids_write == [cp.SYNC_COB_ID, 0x201, 0x202, 0x203]
    assert ids_read[-3:] == [0x201, 0x202, 0x203] and cp.SYNC_COB_ID in ids_read[:1]


class _LateBurstBus(_ScriptedBus):
    """The whole TPDO set arrives together exactly at the read deadline: a blocking recv
    sleeps its timeout and returns the first frame, the others are already there."""

    def recv(self, timeout=None):
        if timeout and self.queue:
            time.sleep(timeout)
        return super().recv(timeout)


def test_frames_already_received_at_the_deadline_count():
    """A burst parsed at the deadline is taken whole (frames already received are not left for
    the next window to discard as late)."""
    bus = _LateBurstBus([[(0, 1000)], [(1, 2000)], [(2, 3000)]])
    ds = CanDriveSet(bus, configure=False, read_timeout=0.01)
    q, qd = np.zeros(3), np.zeros(3)
    assert ds.read(q, qd) == 0
    for k in (1, 2):
        ds.write(np.zeros(3))
        assert ds.read(q, qd) == k
    assert ds.stats.stale_reads == 0 and ds.stats.tpdo_late == 0


def test_bad_sync_at_is_a_named_error():
    with pytest.raises(ConfigError) as e:
        CanDriveSet(_ScriptedBus([]), configure=False, sync_at="later")
    assert e.value.field == "sync_at" and "read or write" in str(e.value)


def test_tpdos_leave_in_arbitration_order(rig):
    """At a SYNC every node's TPDOs leave lowest COB-ID first, as CAN arbitration sends them:
    all TPDO1s (0x181..0x183), then the TPDO2s on their 10th SYNC (not node by node)."""
    from drivers.canopen_config import default_nodes

    emu, ds = rig({"period": 0.001}, nodes=default_nodes((1, 2, 3), 1000.0))
    got = []

    class Tap(can.Listener):
        def on_message_received(self, msg):
            if msg.is_rx:
                got.append(msg.arbitration_id)
            elif msg.arbitration_id == cp.SYNC_COB_ID:
                got.append(-1)
    ds.listeners.append(Tap())
    ds.enable()
    q, qd = np.zeros(3), np.zeros(3)
    for _ in range(25):
        ds.write(np.zeros(3))
        ds.read(q, qd)
    windows, cur = [], None
    for cid in got:
        if cid == -1:
            cur = []
            windows.append(cur)
        elif cur is not None and 0x180 < cid < 0x300:
            cur.append(cid)
    full = [w for w in windows if len(w) == 6]
    assert len(full) >= 2
    assert all(w == [0x181, 0x182, 0x183, 0x281, 0x282, 0x283] for w in full)
