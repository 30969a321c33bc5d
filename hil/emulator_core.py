"""The HIL emulator's bus side: n CiA 402 drives on one CAN bus, the clock, the bus model.

n = 3 (node ids 1, 2, 3) for the thesis's arm (the closed-form plant of hil/plant.py, the
default); an arm from a URDF (:func:`load_arm`: ``--robot puma560|panda`` or ``--urdf``) has one
drive per joint, node ids 1..n, every node the same EDS and mapping, and the true plant
:class:`hil.plant_n.PlantN` with the robot's default payload and friction (the world of
``nnctl simulate --robot``).

:class:`Emulator` is transport-free: feed it received frames (:meth:`Emulator.on_frame`) and
the time (:meth:`Emulator.poll`), take the frames to transmit (:meth:`Emulator.pop_due`). Each
node is a :class:`hil.drive_node.DriveNode` (the object dictionary of the drive's EDS, the
``canopen`` library's SDO server, NMT, CiA 402 device control, PDOs compiled from the mapping
in force); the plant and the brakes are :class:`hil.mechanics.Mechanics`. Transports:
:mod:`hil.emulator_transports`; the process: :mod:`hil.emulator` (``nnctl emulate``).

Clocks:

* ``lockstep``: the physics advances exactly one period per SYNC, with the torque received
  since the previous SYNC held over it (ZOH), then the TPDOs report the state at the end of the
  period. The plant holds its initial state until the drives have been enabled at one SYNC (the
  first SYNC after that is sample 0, with no advance), so a run starts exactly like
  ``simulate`` and is deterministic: same seed, same frames, same bits.
* ``realtime``: the physics follows the wall clock (integrated up to every event), an RPDO
  takes effect when it arrives (ZOH from then on), a SYNC samples the state at its arrival.

An RPDO with a synchronous transmission type (0..240) is applied at the next SYNC instead (CiA
301); the master's default mapping uses 255 (on arrival). Every frame the emulator transmits
carries its bus timestamp (wall clock, ``time.time()``, when its last bit is on the bus): the
master's freshness window is measured with it (docs/protocols.md, "Freshness").

Classical CAN bit timing (:mod:`drivers.can_timing`) is enforced with ``enforce_timing`` (default:
on in real time): every frame occupies the bus for its exact stuffed bit time at ``bitrate``
and the emulator's transmissions wait for the bus. The bus load is reported either way.
"""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from drivers import can_protocol as cp
from drivers import cia402
from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import nominal, true_robot
from drivers.can_timing import BusModel, check_bitrate, frame_bits_array
from drivers.cia402 import STATUSWORD_INDEX_BIT
from hil.drive_node import EMCY_SOFTWARE_LIMIT, DriveNode, clamp16, clamp32
from hil.imperfections import Imperfections
from hil.mechanics import Mechanics

CLOCKS = ("lockstep", "realtime")
TRANSPORTS = ("socketcand", "slcan", "virtual")
#: emulated drives' serial numbers (0x1018:04): SERIAL_BASE + node id
SERIAL_BASE = 0x00010000
#: the robot names of ``--robot``: puma3 (the closed form, 3 drives) and the shipped URDF arms
ROBOTS = ("puma3", "puma560", "panda")
DEFAULT_ROBOT = "puma3"


class ArmSpec:
    """An arm from a URDF as the emulator serves it: ``name`` (robot name or the URDF path),
    ``arm`` (:class:`firmware_py.model.urdf.Arm`), ``unc`` (the true plant's payload and
    friction: :mod:`firmware_py.model.robots`), ``home`` (the default start pose)."""

    def __init__(self, name: str, arm, unc, home):
        self.name, self.arm, self.unc = name, arm, unc
        self.home = tuple(float(v) for v in home)

    @property
    def n(self) -> int:
        return self.arm.n


def _cob_id(frame) -> int:
    return frame[0]


def load_arm(robot: str | None = None, urdf_path=None) -> ArmSpec | None:
    """The arm of ``--robot`` / ``--urdf`` (None: the 3-link closed form, ``puma3``).
    ConfigError (exit 2) naming the flag: an unknown robot, both flags, a URDF the firmware
    cannot run (its named URDFError)."""
    robot = DEFAULT_ROBOT if robot is None else robot
    if robot not in ROBOTS:
        raise ConfigError("robot", robot, "one of " + ", ".join(ROBOTS))
    if urdf_path is not None:
        if robot != DEFAULT_ROBOT:
            raise ConfigError("urdf", urdf_path, f"either --robot {robot} or --urdf, not both")
        from firmware_py.model import robots, urdf

        arm = urdf.from_file(urdf_path)   # home: the middle of the joint ranges (as simulate)
        return ArmSpec(str(urdf_path), arm, robots.default_uncertainty(arm), arm.mid_range())
    if robot == DEFAULT_ROBOT:
        return None
    from firmware_py.model import robots
    from firmware_py.trajectories_n import HOME

    arm = robots.arm(robot)
    return ArmSpec(robot, arm, robots.uncertainty(robot, arm), HOME[robot])


def drive_factory(imp: Imperfections, j: int, node_id: int, period: float,
                  heartbeat_period: float, rpdo_timeout) -> dict:
    """Power-on values of drive j that differ from the EDS defaults (its 'DCF')."""
    rated = imp.rated_torque[j]
    lim = imp.torque_limit[j]
    max_pm = 65535 if not math.isfinite(lim) else max(1, min(65535, int(round(1000.0 * lim / rated))))
    f = {(0x1018, 4): SERIAL_BASE + node_id, (0x6076, 0): int(round(rated * 1000.0)),
         (0x6072, 0): max_pm, (0x1017, 0): int(round(heartbeat_period * 1000.0))}
    if rpdo_timeout is not None:
        f[(0x1400, 5)] = max(0, min(65535, int(round(rpdo_timeout * period * 1000.0))))
    return f


def _joint_vector(field: str, default, value, n: int) -> np.ndarray:
    """``value`` (None: ``default``) as n finite floats; ConfigError naming ``field``."""
    v = np.array(default if value is None else value, float).ravel()
    if v.size != n or not np.all(np.isfinite(v)):
        raise ConfigError(field, value, f"{n} finite numbers (one per joint)")
    return v


def arm_drive_overrides(arm: ArmSpec) -> dict:
    """The per-drive fields of an arm from a URDF (for :class:`hil.imperfections.Imperfections`):
    rated torque 0x6076 = effort / 3 (mN m), so that the drives' 3x peak (the amplifier's limit
    and 0x6072 = 3000 per mille in the default profile) is the URDF's effort limit, as the PUMA
    table's 100 / 200 / 100 N m and 3x peak are for the 3-link arm; the encoder index's gear
    ratios (hil.imperfections.GEAR_RATIOS, else 100). A joint without a finite effort limit is
    refused by name."""
    from hil.imperfections import DEFAULT_GEAR_RATIO, GEAR_RATIOS, TORQUE_LIMIT_X_RATED

    a = arm.arm
    rated = []
    for name, e in zip(a.joints, a.effort):
        e = float(e)
        if not (math.isfinite(e) and e > 0.0):
            raise ConfigError(f"urdf joint {name} limit effort", e, "a finite effort limit > 0 "
                              "(the drive's rated torque 0x6076 is effort / 3)")
        r = round(e / TORQUE_LIMIT_X_RATED * 1000.0) / 1000.0    # what 0x6076 (mN m) holds
        if not 0.001 <= r <= 4_294_967.295:
            raise ConfigError(f"urdf joint {name} limit effort", e, "0.003 .. 1.2e7 (0x6076: "
                              "effort / 3 in mN m, UNSIGNED32)")
        rated.append(r)
    gear = GEAR_RATIOS.get(arm.name, (DEFAULT_GEAR_RATIO,) * a.n)
    return {"rated_torque": tuple(rated), "gear_ratio": tuple(gear)}


#: arbitration id of an ``Emulator.out`` entry whose data is one raw transport line, sent as is
#: by the socketcand transport and skipped by the others (fault injection: ``can_garbage``)
RAW_LINE = -1

class Emulator:
    faults = None       # hil.faults.EmulatorFaults (fault injection hooks), None: no faults

    def __init__(self, *, period: float = 0.005, clock: str = "lockstep", node_ids=None,
                 q0=None, qd0=None, uncertainty: bool = True,
                 payload: float = 10.0, friction=(5.0, 8.0),
                 imperfections: Imperfections | None = None, bitrate: int = 1_000_000,
                 enforce_timing: bool | None = None, heartbeat_period: float = 0.1,
                 rpdo_timeout: int | None = 20, contact=None, ft=None,
                 truth_capacity: int = 1 << 17, time_fn=time.perf_counter,
                 ft_noise_pct: float = 0.0, seed: int | None = 0, wall_fn=time.time,
                 arm: ArmSpec | None = None):
        """``arm`` (:func:`load_arm`): an arm from a URDF, n drives; None: the 3-link arm
        (``payload``, ``friction``: its true plant's). ``node_ids``: joint j's node id
        (default 1..n); ``q0``/``qd0``: n values (default the arm's home pose / 0)."""
        if clock not in CLOCKS:
            raise ConfigError("clock", clock, "one of " + ", ".join(CLOCKS))
        self.period = check_positive("period", period)
        self.clock = clock
        self.lockstep = clock == "lockstep"
        self.arm = arm
        self.robot = DEFAULT_ROBOT if arm is None else arm.name
        nj = self.n = 3 if arm is None else arm.n
        if node_ids is None:
            node_ids = tuple(range(1, nj + 1))
        ids = tuple(cp.check_node_id(n, "node_id") for n in node_ids)
        if len(ids) != nj or len(set(ids)) != nj:
            raise ConfigError("node_ids", node_ids, "three different node ids (joints 1, 2, 3)"
                              if nj == 3 else f"{nj} different node ids (joints 1..{nj})")
        self.node_ids = ids
        self.imp = imperfections or (Imperfections.ideal() if arm is None else
                                     Imperfections.ideal(**arm_drive_overrides(arm)))
        if self.imp.joints != nj:
            raise ConfigError("imperfections", f"{self.imp.joints} joints", f"{nj} (the arm's)")
        if arm is None:
            self.params = true_robot(payload, *friction) if uncertainty else nominal()
            true_arm = None
        else:
            if contact is not None or ft is not None or self.imp.tool_mass > 0.0:
                raise ConfigError("contact" if contact is not None else "ft" if ft is not None
                                  else "tool", "on", f"off for {self.robot} ({nj} joints): the "
                                  "F/T sensor, tool and contact environment are the 3-link arm's")
            from hil.plant_n import true_arm as _true_arm

            self.params = None
            true_arm = _true_arm(arm.arm, arm.unc, uncertainty)
        self.uncertainty = bool(uncertainty)
        self.q0 = _joint_vector("q0", (0.0,) * 3 if arm is None else arm.home, q0, nj)
        self.qd0 = _joint_vector("qd0", (0.0,) * nj, qd0, nj)
        self.contact = contact
        self.ft = ft
        if not (isinstance(ft_noise_pct, (int, float)) and 0.0 <= ft_noise_pct <= 0.5):
            raise ConfigError("ft-noise-pct", ft_noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
        self.ft_noise_pct = float(ft_noise_pct)
        self.bitrate = check_bitrate(bitrate)
        self.enforce_timing = (not self.lockstep) if enforce_timing is None else bool(enforce_timing)
        self.heartbeat_period = check_positive("heartbeat_period", heartbeat_period)
        if rpdo_timeout is not None and (isinstance(rpdo_timeout, bool) or
                                         not isinstance(rpdo_timeout, int) or rpdo_timeout < 0):
            raise ConfigError("rpdo_timeout", rpdo_timeout, "periods >= 0 (0: off) or None")
        self.time_fn = time_fn
        self.wall_fn = wall_fn
        if isinstance(truth_capacity, bool) or not isinstance(truth_capacity, int) or truth_capacity < 1:
            raise ConfigError("truth_capacity", truth_capacity, "an integer >= 1")
        self.truth_capacity = truth_capacity
        self.mech = Mechanics(self.params, self.period, self.q0, self.qd0, contact=contact,
                              imperfections=self.imp, truth_capacity=truth_capacity,
                              ft_noise_pct=self.ft_noise_pct,
                              noise_seed=None if seed is None else [int(seed), 31337],
                              true_arm=true_arm)
        self._now = 0.0
        self.nodes = [DriveNode(n, j, self._send_now,
                                drive_factory(self.imp, j, n, self.period, heartbeat_period,
                                              rpdo_timeout))
                      for j, n in enumerate(ids)]
        for node in self.nodes:
            node.on_setpoint = self._on_setpoint
        self._by_sdo = {cp.SDO_RX_BASE + n: node for n, node in zip(ids, self.nodes)}
        self._rx: dict = {}                  # RPDO COB-ID -> (node, RxPdo) of operational nodes
        self.tpdo_ids: set = set()
        self._cpr = np.array(self.imp.counts_per_rad)
        self._vel_step = int(self.imp.velocity_step_counts_s)   # the drive's velocity resolution
        self._zero = np.array(self.imp.zero_offset_counts, dtype=np.int64)
        self._gear = np.array(self.imp.gear_ratio)
        self._gain = np.array(self.imp.amp_gain)
        self._offset = np.array(self.imp.amp_offset)
        self._limit = np.array(self.imp.torque_limit)
        self._bits_buf = np.zeros(8, np.uint8)
        self.sessions = 0
        self.connected = False
        self.new_session(self.time_fn())

    # the mechanical state (tests and the fault injector read these)
    plant = property(lambda self: self.mech.plant)
    tau = property(lambda self: self.mech.tau)
    braked = property(lambda self: self.mech.braked)
    wrench = property(lambda self: self.mech.wrench)
    truth_tau = property(lambda self: self.mech.truth_tau)

    def warmup(self) -> None:
        """Compile (or load from numba's cache) the kernels a SYNC needs, before serving: on a
        fresh machine the first plant step would otherwise take seconds inside a cycle."""
        self.mech.warmup()
        b = np.zeros(8, np.uint8)
        frame_bits_array(0x181, b, 8)
        frame_bits_array(0x1ABCDEF, b, 8, True)

    # ---------------------------------------------------------------------------- sessions
    def new_session(self, now: float) -> None:
        """Power-cycle: plant at its initial state, drives rebooted, counters cleared."""
        self.mech.reset()
        self.started = False
        self.t_start_wall = None
        self._t_phys = now
        self.t_session = now
        self.emu_time = 0.0                  # lockstep: periods of SYNCs; realtime: wall
        self.out: deque = deque()            # (release time, arb_id, bytes, burst, bus ts)
        self._burst = 0
        self._arbitrate: list | None = None  # a SYNC's frames of all nodes, sorted by id
        self._rx_on_wire: deque = deque()    # (wire end, (node, RxPdo), data): RPDOs to come
        self.bus = BusModel(self.bitrate)
        self.bus_bits_running = 0
        self.syncs = self.syncs_running = 0
        self.frames_rx = self.frames_tx = self.nmt_rx = self.unknown_rx = 0
        self.rpdo_timeouts = self.tpdo_saturated = self.rpdo_lost = self.rpdo_dup = 0
        if self.ft is not None:          # the F/T sensor free-runs until a lockstep run starts
            self.ft.free_run()
        for node in self.nodes:
            node.reboot()
            node.rpdo_rx = node.rpdo_bad_length = node.saturated = node.emcy_tx = 0
            node.sdo_rx = 0
            node.faults = []
        self._rebuild_pdo_tables()
        self.sessions += 1

    def connect(self, now: float) -> None:
        """A master connected: new session; every node sends its boot-up heartbeat."""
        self.new_session(now)
        self.connected = True
        self._now = now
        for node in self.nodes:
            self._boot(node)

    def disconnect(self, now: float) -> None:
        self._advance_to(now)
        self.connected = False

    def _boot(self, node: DriveNode) -> None:
        node.heartbeat()                  # state BOOTUP (0x00)
        node.nmt.boot()                   # -> pre-operational

    def _rebuild_pdo_tables(self) -> None:
        self._rx = {cob: (node, rx) for node in self.nodes if node.nmt.pdo_enabled
                    for cob, rx in node.rpdos.items()}
        self.tpdo_ids = {t.cob_id for node in self.nodes for t in node.tpdos}

    # ------------------------------------------------------------------------------ output
    def bus_time(self, now: float) -> float:
        """The wall-clock bus timestamp of the emulator's instant ``now``."""
        return self.wall_fn() + (now - self.time_fn()) if self.enforce_timing else self.wall_fn()

    def _send_now(self, arb_id: int, data) -> None:
        if self._arbitrate is not None:       # a SYNC's frames: queued, then in priority order
            self._arbitrate.append((arb_id, bytes(data)))
            return
        self._emit(arb_id, data, self._now)

    def _emit(self, arb_id: int, data, now: float, ts: float | None = None) -> None:
        if self.faults is not None and ts is None and self.faults.on_emit(self, arb_id, data, now):
            return
        n = len(data)
        b = self._bits_buf
        b[:n] = np.frombuffer(bytes(data), np.uint8)
        bits = frame_bits_array(arb_id, b, n)
        if self.enforce_timing:
            free = self.bus.free_at
            t = self.bus.occupy(now, bits)
            # one burst: back to back and of one kind (a SYNC's TPDO1s, then its TPDO2s)
            contiguous = bool(self.out) and t - bits * self.bus.bit_time <= free + 1e-9 and \
                (arb_id & 0x780) == (self.out[-1][1] & 0x780)
        else:
            self.bus.account(bits)
            t = now
            contiguous = False
        if ts is None:
            ts = self.wall_fn() + (t - now if self.enforce_timing else 0.0)
        if self.started:
            self.bus_bits_running += bits
        if not contiguous:
            self._burst += 1
        self.out.append((t, arb_id, bytes(data), self._burst, ts))
        self.frames_tx += 1

    def _burst_end(self) -> tuple[float, int]:
        """(release of the last frame, number of frames) of the burst at the queue's head."""
        out = self.out
        b = out[0][3]
        n = 0
        t = out[0][0]
        for e in out:
            if e[3] != b:
                break
            t = e[0]
            n += 1
        return t, n

    def pop_due(self, now: float, stamps: bool = False) -> list:
        """Frames on the bus by ``now``: [(arb_id, data), ...] (``stamps``: (arb_id, data, bus
        timestamp)). Back-to-back frames (one burst: e.g. the TPDOs of a SYNC) are handed over
        together when the last one is complete: the master needs all of them anyway, and it
        saves wake-ups per cycle."""
        out = self.out
        due = []
        while out:
            t, n = self._burst_end()
            if t > now:
                break
            for _ in range(n):
                e = out.popleft()
                due.append((e[1], e[2], e[4]) if stamps else (e[1], e[2]))
        return due

    def next_release(self) -> float | None:
        return self._burst_end()[0] if self.out else None

    # ------------------------------------------------------------------------------ physics
    def _update_torque(self, j: int) -> None:
        node = self.nodes[j]
        if node.torque_enabled:
            t = self._gain[j] * node.target_torque * node.rated_nm / 1000.0 + self._offset[j]
            # the motor's torque is limited by 0x6072 (max torque) and the amplifier's peak
            lim = min(self._limit[j], node.max_permille * node.rated_nm / 1000.0)
            sat = t > lim or t < -lim
            if sat:
                t = lim if t > 0 else -lim
                node.saturated += 1
            node.drive.internal_limit = bool(sat)
            self.mech.set_torque(j, t)
            node.torque_actual = clamp16(int(round(t * 1000.0 / node.rated_nm)))
        else:
            self.mech.hold(j, self.started)
            node.torque_actual = 0

    def _advance_to(self, now: float) -> None:
        """Real time: integrate the plant up to ``now`` with the torque held since the last event."""
        if self.lockstep:
            return
        if not self.started:
            self._t_phys = now
            return
        dt = now - self._t_phys
        if dt <= 0.0:
            return
        self.mech.advance(dt)
        self._t_phys = now

    def _check_start(self, now: float) -> None:
        if not self.started and all(n.torque_enabled for n in self.nodes):
            self.started = True
            self.t_start_wall = now
            self._t_phys = now
            for j in range(self.n):
                self._update_torque(j)

    # ------------------------------------------------------------------------------ input
    def on_frame(self, arb_id: int, data, now: float, extended: bool = False) -> None:
        """One frame from the bus (the master or another node)."""
        if self.faults is not None and self.faults.on_rx(self, arb_id, now):
            return
        self._now = now
        self.frames_rx += 1
        n = len(data)
        b = self._bits_buf
        b[:n] = np.frombuffer(bytes(data), np.uint8)
        bits = frame_bits_array(arb_id, b, n, extended)
        t_end = now
        if self.enforce_timing:
            t_end = self.bus.observed(now, bits)
        else:
            self.bus.account(bits)
        if self.started:
            self.bus_bits_running += bits
        if extended:
            self.unknown_rx += 1
            return
        if arb_id == cp.SYNC_COB_ID:
            self._on_sync(now)
            return
        hit = self._rx.get(arb_id)
        if hit is not None:
            if t_end > now + 1e-6:       # still on the wire behind earlier frames: acts then
                self._rx_on_wire.append((t_end, hit, bytes(data)))
            else:
                self._on_rpdo(hit[0], hit[1], data, now)
            return
        if arb_id == cp.NMT_COB_ID:
            self._on_nmt(data, now)
            return
        node = self._by_sdo.get(arb_id)
        if node is not None:
            node.on_sdo(data)
            return
        self.unknown_rx += 1

    def _on_setpoint(self, node: DriveNode) -> None:
        """A controlword / target torque / mode / limit written over SDO."""
        self._advance_to(self._now)
        self._apply(node, self._now)

    def _apply(self, node: DriveNode, now: float) -> None:
        was_fault = node.drive.state == cia402.State.FAULT
        node.drive.apply_controlword(node.controlword)
        if was_fault and node.drive.last_transition == "15":
            node.emcy(cp.EMCY_NO_ERROR, 0)
        self._update_torque(node.joint)
        if not self.lockstep:
            self._check_start(now)

    def _on_nmt(self, data, now: float) -> None:
        try:
            cmd = cp.decode_nmt(data)
        except cp.ProtocolError:
            self.unknown_rx += 1
            return
        self.nmt_rx += 1
        self._advance_to(now)
        for node in self.nodes:
            prev = node.nmt.state
            new = node.nmt.on_nmt(cmd.command, cmd.node_id)
            if new == cp.NmtState.BOOTUP:       # reset node / communication
                node.reboot(communication_only=cmd.command == cp.NmtCommand.RESET_COMMUNICATION)
                self._boot(node)
                self._update_torque(node.joint)
            elif prev == cp.NmtState.OPERATIONAL and new != cp.NmtState.OPERATIONAL and \
                    node.drive.torque_enabled:
                node.drive.apply_controlword(cia402.CONTROLWORD_QUICK_STOP)
                self._update_torque(node.joint)
            if new == cp.NmtState.OPERATIONAL and prev != cp.NmtState.OPERATIONAL:
                node.start_pdos()               # the cyclic codecs of the mapping in force
        self._rebuild_pdo_tables()

    def _on_rpdo(self, node: DriveNode, rx, data, now: float) -> None:
        if not node.on_rpdo(rx, data):
            return
        node.last_rpdo_time = now
        if not rx.synchronous:      # a synchronous one waits for the SYNC: torque held till then
            self._advance_to(now)
            self._apply(node, now)

    def _on_sync(self, now: float) -> None:
        if self._rx_on_wire:
            self._rx_due(now)            # RPDOs on the bus before this SYNC act before it
            self._now = now
        self.syncs += 1
        if self.lockstep:
            self.emu_time += self.period
            if self.started:
                self.mech.step(self.period)
            elif all(n.torque_enabled for n in self.nodes):
                # first SYNC with every drive enabled: sample 0, no advance
                self.started = True
                self.t_start_wall = now
                self.mech.restart_noise()
                for j in range(self.n):
                    self._update_torque(j)
        else:
            self._advance_to(now)
        for node in self.nodes:
            self._sync_node(node, now)
        if self.started:
            self.syncs_running += 1
            self.mech.record()
        self.mech.update_wrench()
        self._send_tpdos()
        if self.faults is not None:
            self.faults.after_tpdos(self, now)
        if self.ft is not None and self.started and self.lockstep:
            self.ft.wrench[:] = self.mech.wrench
            self.ft.sample(now, lockstep=True)
        if self.lockstep:
            self._heartbeats_due(self.emu_time)

    def _sync_node(self, node: DriveNode, now: float) -> None:
        """One drive at a SYNC: stop ramps complete, RPDO deadline and counts, synchronous RPDOs."""
        d = node.drive
        if d.state == cia402.State.FAULT_REACTION_ACTIVE:
            d.fault_reaction_complete()
            self._update_torque(node.joint)
        elif d.state == cia402.State.QUICK_STOP_ACTIVE:
            d.quick_stop_complete()
            self._update_torque(node.joint)
        if self.started and node.torque_enabled:
            if node.rpdo_since_sync == 0:
                self.rpdo_lost += 1
            elif node.rpdo_since_sync > 1:
                self.rpdo_dup += node.rpdo_since_sync - 1
            if self.lockstep and node.deadline > 0.0:
                if node.rpdo_since_sync == 0:
                    node.syncs_without_rpdo += 1
                    if node.syncs_without_rpdo >= max(1, round(node.deadline / self.period)):
                        self._rpdo_timeout(node, now)
                else:
                    node.syncs_without_rpdo = 0
        node.rpdo_since_sync = 0
        if node.nmt.pdo_enabled and node.apply_pending():
            self._apply(node, now)

    def _send_tpdos(self) -> None:
        """Every node samples at the SYNC and queues its TPDOs; they leave in CAN arbitration
        order (lowest id first: all TPDO1s, then the TPDO2s), as on a bus."""
        self._arbitrate = []
        try:
            self._sample_nodes()
        finally:
            frames, self._arbitrate = self._arbitrate, None
        frames.sort(key=_cob_id)
        for arb_id, data in frames:
            self._emit(arb_id, data, self._now)

    def _sample_nodes(self) -> None:
        p = self.mech.plant
        for node in self.nodes:
            j = node.joint
            pos = int(round(p.q[j] * self._cpr[j])) + int(self._zero[j])
            if self.faults is not None:
                pos += self.faults.pos_offset[j]
            node.position = clamp32(pos)
            step = self._vel_step
            vel = int(round(p.qd[j] * self._cpr[j] / step)) * step
            node.velocity = clamp32(vel)
            if node.position != pos or node.velocity != vel:
                self.tpdo_saturated += 1
            sw = node.drive.statusword()
            if int(math.floor(p.q[j] * self._gear[j] / math.pi)) % 2 == 0:
                sw |= STATUSWORD_INDEX_BIT        # motor encoder index signal (homing)
            node.statusword = sw
            lo, hi = node.limits
            if node.torque_enabled and not lo <= node.position <= hi:
                self.fault(j, EMCY_SOFTWARE_LIMIT, cp.ERR_REG_DEVICE_PROFILE, self._now)
                node.statusword = node.drive.statusword()
            if node.nmt.pdo_enabled:
                node.send_tpdos()

    def _rpdo_timeout(self, node: DriveNode, now: float) -> None:
        self.rpdo_timeouts += 1
        self.fault(node.joint, cp.EMCY_RPDO_TIMEOUT, cp.ERR_REG_COMMUNICATION, now)

    def fault(self, joint: int, code: int = cp.EMCY_OVERCURRENT,
              register: int = cp.ERR_REG_GENERIC | cp.ERR_REG_CURRENT, now: float | None = None) -> None:
        """Raise a drive fault on ``joint`` (0-based): EMCY, fault reaction, brake (tests, faults)."""
        now = self.time_fn() if now is None else now
        self._now = now
        node = self.nodes[joint]
        self._advance_to(now)
        node.drive.fault(code)
        node.faults.append(code)
        node.syncs_without_rpdo = 0
        self._update_torque(joint)
        node.emcy(code, register)

    def _heartbeats_due(self, t: float) -> None:
        for node in self.nodes:
            if node.hb_s > 0.0 and node.nmt.state != cp.NmtState.BOOTUP and \
                    t + 1e-12 >= node.next_hb:
                node.heartbeat()
                node.next_hb = t + node.hb_s

    # ------------------------------------------------------------------------------ time
    def _rx_due(self, now: float) -> float | None:
        """RPDOs whose last bit is on the bus by ``now`` act (at that instant); the next one's."""
        q = self._rx_on_wire
        while q and q[0][0] <= now:
            t, (node, rx), data = q.popleft()
            self._now = t
            self._on_rpdo(node, rx, data, t)
        return q[0][0] if q else None

    def poll(self, now: float) -> float:
        """Time-driven work (real time: physics, heartbeats, RPDO deadline); next wake-up time."""
        if not self.connected:
            return now + 0.05
        nxt = now + 0.05
        t_rx = self._rx_due(now)
        if t_rx is not None:
            nxt = min(nxt, t_rx)
        self._now = now
        if not self.lockstep:
            self._advance_to(now)
            if (self.contact is not None or self.imp.tool_mass > 0.0) and self.started:
                self.mech.update_wrench()  # the free-running F/T sensor samples the present
            t = now - self.t_session
            self._heartbeats_due(t)
            for node in self.nodes:
                if node.hb_s > 0.0:
                    nxt = min(nxt, self.t_session + node.next_hb)
            if self.started:
                for node in self.nodes:
                    if node.torque_enabled and node.deadline > 0.0 and \
                            node.last_rpdo_time is not None:
                        due = node.last_rpdo_time + node.deadline
                        if now > due:
                            self._rpdo_timeout(node, now)
                        else:
                            nxt = min(nxt, due + 1e-6)
                if self.contact is not None or self.imp.tool_mass > 0.0:
                    nxt = min(nxt, now + self.period)   # the free-running F/T samples the present
        r = self.next_release()
        if r is not None:
            nxt = min(nxt, r)
        return nxt

    # ------------------------------------------------------------------------------ report
    def stats(self, now: float | None = None) -> dict:
        now = self.time_fn() if now is None else now
        if self.lockstep:
            duration = self.syncs_running * self.period
        else:
            duration = (now - self.t_start_wall) if self.t_start_wall is not None else 0.0
        load = self.bus_bits_running / self.bitrate / duration if duration > 0 else 0.0
        return {
            "robot": self.robot, "joints": self.n, "node_ids": list(self.node_ids),
            "clock": self.clock, "period": self.period, "session": self.sessions,
            "started": self.started, "syncs": self.syncs, "syncs_running": self.syncs_running,
            "frames_rx": self.frames_rx, "frames_tx": self.frames_tx, "nmt_rx": self.nmt_rx,
            "unknown_rx": self.unknown_rx,
            "rpdo_rx": sum(n.rpdo_rx for n in self.nodes),
            "rpdo_lost": self.rpdo_lost, "rpdo_dup": self.rpdo_dup,
            "rpdo_bad_length": sum(n.rpdo_bad_length for n in self.nodes),
            "rpdo_timeouts": self.rpdo_timeouts,
            "sdo_rx": sum(n.sdo_rx for n in self.nodes),
            "torque_saturated": [n.saturated for n in self.nodes],
            "tpdo_saturated": self.tpdo_saturated,
            "emcy_tx": sum(n.emcy_tx for n in self.nodes),
            "states": [n.drive.state.value for n in self.nodes],
            "modes": [n.mode for n in self.nodes],
            "faults": [[f"0x{c:04X}" for c in n.faults] for n in self.nodes],
            "bus": {"bitrate": self.bitrate, "enforce_timing": self.enforce_timing,
                    "bits": self.bus.bits, "frames": self.bus.frames,
                    "bits_running": self.bus_bits_running, "duration_s": duration,
                    "load_pct": 100.0 * load,
                    "max_queue_delay_us": self.bus.max_queue_delay * 1e6},
            "imperfections": self.imp.as_dict(),
            "ft": self.ft.stats() if self.ft is not None else None,
            "contact": self.contact_truth(),
        }

    def contact_truth(self) -> dict | None:
        return self.mech.contact_truth()

    def truth(self) -> dict:
        return self.mech.truth()
