"""The HIL emulator: true plant + drives (CANopen / CiA 402) + F/T sensor behind real transports.

:class:`Emulator` is transport-free: feed it received frames (:meth:`Emulator.on_frame`) and
the time (:meth:`Emulator.poll`), take the frames to transmit (:meth:`Emulator.pop_due`).
:func:`serve` runs it behind the transports: a socketcand server on 127.0.0.1
(:mod:`hil.socketcand_server`), an SLCAN adapter on a pty (:mod:`hil.slcan_pty`), python-can's
in-process ``virtual`` bus, and the serial F/T sensor on a pty (:mod:`hil.ft_pty`).
``nnctl emulate`` / ``python -m hil.emulator`` run it as a process (see :func:`main`).

Per node (joint j = node j): an NMT slave (boot-up heartbeat, PDOs only when operational,
heartbeat every ``heartbeat_period``), a CiA 402 drive (:class:`drivers.cia402.Cia402Drive`,
quick stop option 2; a fault sends EMCY, a successful fault reset sends EMCY 0x0000), TPDO1
answering every SYNC (position counts with the encoder's zero offset, velocity, statusword),
RxPDO1 (target torque per mille, controlword, sequence: gaps and repeats are counted). The
torque only acts in operation enabled; otherwise the joint's holding brake holds it. No RxPDO
for ``rpdo_timeout`` periods while enabled -> fault 0x8250 (RPDO timeout).

Clocks:

* ``lockstep``: the physics advances exactly one period per SYNC, with the torque received
  since the previous SYNC held over it (ZOH), then the TPDOs report the state at the end of the
  period. The plant holds its initial state until the drives have been enabled at one SYNC (the
  first SYNC after that is sample 0, with no advance), so a run starts exactly like
  ``simulate`` and is deterministic: same seed, same frames, same bits.
* ``realtime``: the physics follows the wall clock (integrated up to every event), an RxPDO
  takes effect when it arrives (ZOH from then on), a SYNC samples the state at its arrival.

Classical CAN bit timing (:mod:`drivers.can_timing`) is enforced with ``enforce_timing`` (default:
on in real time): every frame occupies the bus for its exact stuffed bit time at ``bitrate``
and the emulator's transmissions wait for the bus. The bus load is reported either way.

Contact: ``contact`` (e.g. :class:`hil.environment.Environment`; ``nnctl emulate --contact``)
is handed to the plant, which evaluates the contact force in every RK4 stage. The F/T sensor
streams the true contact force in the *sensor frame* (:func:`firmware_py.model.kinematics.sensor_rotation`
of the true joint angles: x along link 3) with a relative noise (``ft_noise_pct``, uniform
+-, per component and sample) and then the sensor's own bias and white noise (tared in free
space by the master). In lockstep it is sampled at each SYNC; in real time the wrench follows
the physics at every event and the sensor free-runs. The hidden truth (surface, k_e) is in
``stats()["contact"]`` and the true force per SYNC in ``truth()["f_contact"]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import threading
import time
from collections import deque

import numpy as np

from drivers import can_protocol as cp
from drivers import cia402
from drivers.can_timing import BusModel, check_bitrate, frame_bits_array
from drivers.cia402 import STATUSWORD_INDEX_BIT
from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import nominal, true_robot
from hil.imperfections import Imperfections
from hil.plant import Plant

CLOCKS = ("lockstep", "realtime")
TRANSPORTS = ("socketcand", "slcan", "virtual")


class DriveNode:
    """One emulated drive: NMT slave + CiA 402 device control + set-point register."""

    def __init__(self, node_id: int, joint: int):
        self.node_id = node_id
        self.joint = joint
        self.reboot()
        self.rpdo_rx = 0
        self.rpdo_lost = 0
        self.rpdo_dup = 0
        self.saturated = 0
        self.emcy_tx = 0
        self.faults: list[int] = []

    def reboot(self) -> None:
        self.nmt = cp.NmtSlave(self.node_id)
        self.drive = cia402.Cia402Drive(quick_stop_option=2)
        self.torque_permille = 0
        self.last_seq: int | None = None
        self.rpdo_since_sync = 0
        self.syncs_without_rpdo = 0
        self.last_rpdo_time = None


class Emulator:
    faults = None       # hil.faults.EmulatorFaults (fault injection hooks), None: no faults

    def __init__(self, *, period: float = 0.005, clock: str = "lockstep", node_ids=(1, 2, 3),
                 q0=(0.0, 0.0, 0.0), qd0=(0.0, 0.0, 0.0), uncertainty: bool = True,
                 payload: float = 10.0, friction=(5.0, 8.0),
                 imperfections: Imperfections | None = None, bitrate: int = 1_000_000,
                 enforce_timing: bool | None = None, heartbeat_period: float = 0.1,
                 rpdo_timeout: int = 20, contact=None, ft=None, truth_capacity: int = 1 << 17,
                 time_fn=time.perf_counter, ft_noise_pct: float = 0.0, seed: int | None = 0):
        if clock not in CLOCKS:
            raise ConfigError("clock", clock, "one of " + ", ".join(CLOCKS))
        self.period = check_positive("period", period)
        self.clock = clock
        self.lockstep = clock == "lockstep"
        ids = tuple(cp.check_node_id(n, "node_id") for n in node_ids)
        if len(ids) != 3 or len(set(ids)) != 3:
            raise ConfigError("node_ids", node_ids, "three different node ids (joints 1, 2, 3)")
        self.node_ids = ids
        self.imp = imperfections or Imperfections.ideal()
        self.params = true_robot(payload, *friction) if uncertainty else nominal()
        self.q0 = np.array(q0, float)
        self.qd0 = np.array(qd0, float)
        self.contact = contact
        self.ft = ft
        if not (isinstance(ft_noise_pct, (int, float)) and 0.0 <= ft_noise_pct <= 0.5):
            raise ConfigError("ft-noise-pct", ft_noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
        self.ft_noise_pct = float(ft_noise_pct)
        self._noise_seed = None if seed is None else [int(seed), 31337]
        self._noise_rng = np.random.default_rng(self._noise_seed)
        self._nrel = np.zeros(3)
        self._R = np.zeros((3, 3))
        self.bitrate = check_bitrate(bitrate)
        self.enforce_timing = (not self.lockstep) if enforce_timing is None else bool(enforce_timing)
        self.heartbeat_period = check_positive("heartbeat_period", heartbeat_period)
        self.rpdo_timeout = int(rpdo_timeout)
        self.time_fn = time_fn
        if isinstance(truth_capacity, bool) or not isinstance(truth_capacity, int) or truth_capacity < 1:
            raise ConfigError("truth_capacity", truth_capacity, "an integer >= 1")
        self.truth_capacity = truth_capacity
        self.nodes = [DriveNode(n, j) for j, n in enumerate(ids)]
        self._by_rpdo = {cp.rpdo1_cob_id(n): node for n, node in zip(ids, self.nodes)}
        self._by_sdo = {0x600 + n: node for n, node in zip(ids, self.nodes)}   # SDO rx (calibration)
        self._cpr = np.array(self.imp.counts_per_rad)
        self._zero = np.array(self.imp.zero_offset_counts, dtype=np.int64)
        self._gear = np.array(self.imp.gear_ratio)
        self._nm_per_permille = np.array(self.imp.rated_torque) / 1000.0
        self._gain = np.array(self.imp.amp_gain)
        self._offset = np.array(self.imp.amp_offset)
        self._limit = np.array(self.imp.torque_limit)
        self._tx = bytearray(8)
        self._bits_buf = np.zeros(8, np.uint8)
        self.sessions = 0
        self.connected = False
        self.new_session(self.time_fn())

    def warmup(self) -> None:
        """Compile (or load from numba's cache) the kernels a SYNC needs, before serving: on a
        fresh machine the first plant step would otherwise take seconds inside a cycle."""
        kwargs = {"q0": self.q0, "qd0": self.qd0}
        if self.contact is not None:
            kwargs["contact"] = self.contact
        p = Plant(self.params, self.period, **kwargs)
        p.advance()
        p.advance(0.37 * self.period)
        b = np.zeros(8, np.uint8)
        frame_bits_array(0x181, b, 8)
        frame_bits_array(0x1ABCDEF, b, 8, True)

    # ---------------------------------------------------------------------------- sessions
    def new_session(self, now: float) -> None:
        """Power-cycle: plant at its initial state, drives rebooted, counters cleared."""
        kwargs = {"q0": self.q0, "qd0": self.qd0}
        if self.contact is not None:
            kwargs["contact"] = self.contact
        self.plant = Plant(self.params, self.period, **kwargs)
        self.tau = np.zeros(3)               # torque acting on the plant, N m
        self.braked = np.zeros(3, dtype=bool)
        self.q_hold = np.zeros(3)
        self.started = False
        self.t_start_wall = None
        self._t_phys = now
        self.t_session = now
        self.emu_time = 0.0                  # lockstep: periods of SYNCs; realtime: wall
        self._next_hb = 0.0
        self.out: deque = deque()            # (release time, arb_id, bytes, burst)
        self._burst = 0
        self.bus = BusModel(self.bitrate)
        self.bus_bits_running = 0
        self.syncs = 0
        self.syncs_running = 0
        self.frames_rx = 0
        self.frames_tx = 0
        self.nmt_rx = 0
        self.unknown_rx = 0
        self.rpdo_timeouts = 0
        self.tpdo_saturated = 0
        self.truth_t = np.zeros(self.truth_capacity)
        self.truth_q = np.zeros((self.truth_capacity, 3))
        self.truth_qd = np.zeros((self.truth_capacity, 3))
        self.truth_tau = np.zeros((self.truth_capacity, 3))
        self.truth_f = np.zeros((self.truth_capacity, 3)) if self.contact is not None else None
        self.truth_n = 0
        self.wrench = np.zeros(6)
        if self.ft is not None:          # the F/T sensor free-runs until a lockstep run starts
            self.ft.free_run()
        if self.imp.tool_mass > 0.0:     # a tool weighs on the sensor before the first SYNC too
            self._update_wrench()        # (a start-up tare must see it)
        for node in self.nodes:
            node.reboot()
            node.rpdo_rx = node.rpdo_lost = node.rpdo_dup = node.saturated = node.emcy_tx = 0
            node.faults = []
        self.sessions += 1

    def connect(self, now: float) -> None:
        """A master connected: new session; every node sends its boot-up heartbeat."""
        self.new_session(now)
        self.connected = True
        for node in self.nodes:
            self._boot(node, now)

    def disconnect(self, now: float) -> None:
        self._advance_to(now)
        self.connected = False

    def _boot(self, node: DriveNode, now: float) -> None:
        self._heartbeat(node, now)        # state BOOTUP (0x00)
        node.nmt.boot()                   # -> pre-operational

    # ------------------------------------------------------------------------------ output
    def _emit(self, arb_id: int, data, now: float) -> None:
        if self.faults is not None and self.faults.on_emit(self, arb_id, data, now):
            return
        n = len(data)
        b = self._bits_buf
        b[:n] = np.frombuffer(bytes(data), np.uint8)
        bits = frame_bits_array(arb_id, b, n)
        if self.enforce_timing:
            free = self.bus.free_at
            t = self.bus.occupy(now, bits)
            contiguous = bool(self.out) and t - bits * self.bus.bit_time <= free + 1e-9
        else:
            self.bus.account(bits)
            t = now
            contiguous = False
        if self.started:
            self.bus_bits_running += bits
        if not contiguous:
            self._burst += 1
        self.out.append((t, arb_id, bytes(data), self._burst))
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

    def pop_due(self, now: float) -> list:
        """Frames on the bus by ``now``: [(arb_id, data), ...]. Back-to-back frames (one burst:
        e.g. the three TPDOs of a SYNC) are handed over together when the last one is complete:
        the master needs all of them anyway, and it saves two wake-ups per cycle."""
        out = self.out
        due = []
        while out:
            t, n = self._burst_end()
            if t > now:
                break
            for _ in range(n):
                e = out.popleft()
                due.append((e[1], e[2]))
        return due

    def next_release(self) -> float | None:
        return self._burst_end()[0] if self.out else None

    def _heartbeat(self, node: DriveNode, now: float) -> None:
        cp.encode_heartbeat(self._tx, node.nmt.state)
        self._emit(cp.heartbeat_cob_id(node.node_id), self._tx[:1], now)

    def _emcy(self, node: DriveNode, code: int, register: int, now: float) -> None:
        if node.nmt.state not in (cp.NmtState.OPERATIONAL, cp.NmtState.PRE_OPERATIONAL):
            return
        cp.encode_emcy(self._tx, code, register)
        self._emit(cp.emcy_cob_id(node.node_id), self._tx[:8], now)
        node.emcy_tx += 1

    # ------------------------------------------------------------------------------ physics
    def _update_torque(self, j: int) -> None:
        node = self.nodes[j]
        if node.drive.torque_enabled:
            t = self._gain[j] * node.torque_permille * self._nm_per_permille[j] + self._offset[j]
            lim = self._limit[j]
            sat = t > lim or t < -lim
            if sat:
                t = lim if t > 0 else -lim
                node.saturated += 1
            node.drive.internal_limit = bool(sat)
            self.tau[j] = t
            if self.braked[j]:
                self.braked[j] = False
        else:
            self.tau[j] = 0.0
            if self.started and not self.braked[j]:
                self.braked[j] = True
                self.q_hold[j] = self.plant.q[j]

    def _step_physics(self, h: float) -> None:
        p = self.plant
        if self.braked.all():
            p.t += h
            p.qd[:] = 0.0
            return
        p.command(self.tau)
        p.advance(h)
        if self.braked.any():
            for j in range(3):
                if self.braked[j]:
                    p.q[j] = self.q_hold[j]
                    p.qd[j] = 0.0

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
        while dt > 1e-9:
            h = dt if dt < self.period else self.period
            self._step_physics(h)
            dt -= h
        self._t_phys = now

    def _check_start(self, now: float) -> None:
        if not self.started and all(n.drive.torque_enabled for n in self.nodes):
            self.started = True
            self.t_start_wall = now
            self._t_phys = now
            for j in range(3):
                self._update_torque(j)

    # ------------------------------------------------------------------------------ input
    def on_frame(self, arb_id: int, data, now: float, extended: bool = False) -> None:
        """One frame from the bus (the master or another node)."""
        if self.faults is not None and self.faults.on_rx(self, arb_id, now):
            return
        self.frames_rx += 1
        n = len(data)
        b = self._bits_buf
        b[:n] = np.frombuffer(bytes(data), np.uint8)
        bits = frame_bits_array(arb_id, b, n, extended)
        if self.enforce_timing:
            self.bus.observed(now, bits)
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
        node = self._by_rpdo.get(arb_id)
        if node is not None:
            self._on_rpdo(node, data, now)
            return
        if arb_id == cp.NMT_COB_ID:
            self._on_nmt(data, now)
            return
        sdo_node = self._by_sdo.get(arb_id)
        if sdo_node is not None:
            self._on_sdo(sdo_node, data, now)
            return
        self.unknown_rx += 1

    def _on_sdo(self, node: DriveNode, data, now: float) -> None:
        """Expedited SDO upload (calibration): 0x6077 torque actual value (int16, per mille of
        rated torque: the torque the amplifier produces, from its current loop); 0x6064
        position actual (int32 counts). Anything else: abort 0x06020000 (no such object)."""
        d = bytes(data)
        if len(d) != 8 or d[0] != 0x40:
            return
        index, sub = d[1] | (d[2] << 8), d[3]
        j = node.joint
        out = bytearray(8)
        out[1:4] = d[1:4]
        if index == 0x6077 and sub == 0:
            v = int(round(self.tau[j] / self._nm_per_permille[j]))
            v = max(-32768, min(32767, v))
            out[0] = 0x4B
            out[4:6] = (v & 0xFFFF).to_bytes(2, "little")
        elif index == 0x6064 and sub == 0:
            v = int(round(self.plant.q[j] * self._cpr[j])) + int(self._zero[j])
            out[0] = 0x43
            out[4:8] = (v & 0xFFFFFFFF).to_bytes(4, "little")
        else:
            out[0] = 0x80
            out[4:8] = (0x06020000).to_bytes(4, "little")
        self._emit(0x580 + node.node_id, out, now)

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
                node.reboot()
                self._boot(node, now)
                self._update_torque(node.joint)
            elif prev == cp.NmtState.OPERATIONAL and new != cp.NmtState.OPERATIONAL and \
                    node.drive.torque_enabled:
                node.drive.apply_controlword(cia402.CONTROLWORD_QUICK_STOP)
                self._update_torque(node.joint)

    def _on_rpdo(self, node: DriveNode, data, now: float) -> None:
        if not node.nmt.pdo_enabled:
            return
        try:
            r = cp.decode_rpdo1(data)
        except cp.ProtocolError:
            self.unknown_rx += 1
            return
        self._advance_to(now)
        node.rpdo_rx += 1
        node.rpdo_since_sync += 1
        node.last_rpdo_time = now
        if node.last_seq is not None:
            step = (r.sequence - node.last_seq) & 0xFF
            if step == 0:
                node.rpdo_dup += 1
            elif step > 1:
                node.rpdo_lost += step - 1
        node.last_seq = r.sequence
        was_fault = node.drive.state == cia402.State.FAULT
        node.drive.apply_controlword(r.controlword)
        if was_fault and node.drive.last_transition == "15":
            self._emcy(node, cp.EMCY_NO_ERROR, 0, now)
        node.torque_permille = r.torque
        self._update_torque(node.joint)
        if not self.lockstep:
            self._check_start(now)

    def _on_sync(self, now: float) -> None:
        self.syncs += 1
        if self.lockstep:
            self.emu_time += self.period
            if self.started:
                self._step_physics(self.period)
            elif all(n.drive.torque_enabled for n in self.nodes):
                # first SYNC with every drive enabled: sample 0, no advance
                self.started = True
                self.t_start_wall = now
                # the run's F/T noise from draw 0, however many SYNCs the set-up took
                self._noise_rng = np.random.default_rng(self._noise_seed)
                for j in range(3):
                    self._update_torque(j)
        else:
            self._advance_to(now)
        for node in self.nodes:
            d = node.drive
            if d.state == cia402.State.FAULT_REACTION_ACTIVE:
                d.fault_reaction_complete()
                self._update_torque(node.joint)
            elif d.state == cia402.State.QUICK_STOP_ACTIVE:
                d.quick_stop_complete()
                self._update_torque(node.joint)
            if self.lockstep and self.started and d.torque_enabled and self.rpdo_timeout > 0:
                if node.rpdo_since_sync == 0:
                    node.syncs_without_rpdo += 1
                    if node.syncs_without_rpdo >= self.rpdo_timeout:
                        self._rpdo_timeout(node, now)
                else:
                    node.syncs_without_rpdo = 0
            node.rpdo_since_sync = 0
        if self.started:
            self.syncs_running += 1
            self._record()
        self._update_wrench()
        p = self.plant
        tx = self._tx
        for node in self.nodes:
            if not node.nmt.pdo_enabled:
                continue
            j = node.joint
            pos = int(round(p.q[j] * self._cpr[j])) + int(self._zero[j])
            if self.faults is not None:
                pos += self.faults.pos_offset[j]
            vel = p.qd[j] * self._cpr[j]
            sw = node.drive.statusword()
            if int(math.floor(p.q[j] * self._gear[j] / math.pi)) % 2 == 0:
                sw |= STATUSWORD_INDEX_BIT        # motor encoder index signal (homing)
            if cp.encode_tpdo1(tx, pos, vel, sw):
                self.tpdo_saturated += 1
            self._emit(cp.tpdo1_cob_id(node.node_id), tx, now)
        if self.faults is not None:
            self.faults.after_tpdos(self, now)
        if self.ft is not None and self.started and self.lockstep:
            self.ft.wrench[:] = self.wrench
            self.ft.sample(now, lockstep=True)
        if self.lockstep:
            self._heartbeats_due(self.emu_time, now)

    def _update_wrench(self) -> None:
        """The wrench at the sensor now (sensor frame): contact force (+ relative noise) and the
        tool's weight; the sensor adds its bias and white noise when it samples."""
        w = self.wrench
        if self.contact is not None:
            from firmware_py.model.kinematics import sensor_rotation

            R = sensor_rotation(self.plant.q, self._R)
            np.dot(R.T, self.plant.f_contact, out=w[0:3])
            if self.ft_noise_pct > 0.0:
                n = self._nrel
                self._noise_rng.random(out=n)
                n *= 2.0 * self.ft_noise_pct
                n += 1.0 - self.ft_noise_pct
                w[0:3] *= n
            w[3:6] = 0.0          # the contact acts at the sensor origin (the tool tip)
        if self.imp.tool_mass > 0.0:     # a tool on the sensor: its weight, in the sensor frame
            from hil.imperfections import add_tool_wrench

            if self.contact is None:
                w[0:3] = 0.0
            w[3:6] = 0.0
            add_tool_wrench(self.plant.q, self.imp.tool_mass, self.imp.tool_cog,
                            self.params.g, w)

    def _record(self) -> None:
        k = self.truth_n
        if k < self.truth_capacity:
            p = self.plant
            self.truth_t[k] = p.t
            self.truth_q[k] = p.q
            self.truth_qd[k] = p.qd
            self.truth_tau[k] = self.tau
            if self.truth_f is not None:
                self.truth_f[k] = p.f_contact
            self.truth_n = k + 1

    def _rpdo_timeout(self, node: DriveNode, now: float) -> None:
        self.rpdo_timeouts += 1
        self.fault(node.joint, cp.EMCY_RPDO_TIMEOUT, cp.ERR_REG_COMMUNICATION, now)

    def fault(self, joint: int, code: int = cp.EMCY_OVERCURRENT,
              register: int = cp.ERR_REG_GENERIC | cp.ERR_REG_CURRENT, now: float | None = None) -> None:
        """Raise a drive fault on ``joint`` (0-based): EMCY, fault reaction, brake (tests, faults)."""
        now = self.time_fn() if now is None else now
        node = self.nodes[joint]
        self._advance_to(now)
        node.drive.fault(code)
        node.faults.append(code)
        node.syncs_without_rpdo = 0
        self._update_torque(joint)
        self._emcy(node, code, register, now)

    def _heartbeats_due(self, t: float, now: float) -> None:
        if t + 1e-12 >= self._next_hb:
            for node in self.nodes:
                if node.nmt.state != cp.NmtState.BOOTUP:
                    self._heartbeat(node, now)
            self._next_hb = t + self.heartbeat_period

    # ------------------------------------------------------------------------------ time
    def poll(self, now: float) -> float:
        """Time-driven work (real time: physics, heartbeats, RPDO timeout); next wake-up time."""
        if not self.connected:
            return now + 0.05
        nxt = now + 0.05
        if not self.lockstep:
            self._advance_to(now)
            if (self.contact is not None or self.imp.tool_mass > 0.0) and self.started:
                self._update_wrench()      # the free-running F/T sensor samples the present
            self._heartbeats_due(now - self.t_session, now)
            nxt = min(nxt, self.t_session + self._next_hb)
            if self.started and self.rpdo_timeout > 0:
                limit = self.rpdo_timeout * self.period
                for node in self.nodes:
                    if node.drive.torque_enabled and node.last_rpdo_time is not None and \
                            now - node.last_rpdo_time > limit:
                        self._rpdo_timeout(node, now)
            if self.started:
                nxt = min(nxt, now + self.period)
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
            "clock": self.clock, "period": self.period, "session": self.sessions,
            "started": self.started, "syncs": self.syncs, "syncs_running": self.syncs_running,
            "frames_rx": self.frames_rx, "frames_tx": self.frames_tx, "nmt_rx": self.nmt_rx,
            "unknown_rx": self.unknown_rx,
            "rpdo_rx": sum(n.rpdo_rx for n in self.nodes),
            "rpdo_lost": sum(n.rpdo_lost for n in self.nodes),
            "rpdo_dup": sum(n.rpdo_dup for n in self.nodes),
            "rpdo_timeouts": self.rpdo_timeouts,
            "torque_saturated": [n.saturated for n in self.nodes],
            "tpdo_saturated": self.tpdo_saturated,
            "emcy_tx": sum(n.emcy_tx for n in self.nodes),
            "states": [n.drive.state.value for n in self.nodes],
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
        """The hidden environment (for scoring an identification; the master never sees it)."""
        env = self.contact
        if env is None:
            return None
        d = env.describe()
        d = {k: (v.tolist() if isinstance(v, np.ndarray) else
                 float(v) if isinstance(v, np.floating) else v) for k, v in d.items()}
        d["ke_n_per_m"] = env.ke(self.plant.t)
        d["ft_noise_pct"] = self.ft_noise_pct
        d["max_fe"] = float(np.max(np.linalg.norm(self.truth_f[:self.truth_n], axis=1))) \
            if self.truth_f is not None and self.truth_n else 0.0
        return d

    def truth(self) -> dict:
        n = self.truth_n
        out = {"t": self.truth_t[:n].copy(), "q": self.truth_q[:n].copy(),
               "qd": self.truth_qd[:n].copy(), "tau": self.truth_tau[:n].copy()}
        if self.truth_f is not None:
            out["f_contact"] = self.truth_f[:n].copy()
        return out


# ================================================================================ transports
class VirtualPort:
    """The emulator on python-can's in-process ``virtual`` bus (a thread of the test process)."""

    name = "virtual"

    def __init__(self, channel: str):
        import can

        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._can = can
        self.frames_rx = 0
        self.frames_tx = 0

    def recv(self, timeout: float):
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        self.frames_rx += 1
        return msg

    def send_frame(self, arb_id: int, data, ts=None) -> None:
        self.bus.send(self._can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        self.frames_tx += 1

    def stats(self) -> dict:
        return {"channel": str(self.channel), "frames_rx": self.frames_rx, "frames_tx": self.frames_tx}

    def close(self) -> None:
        self.bus.shutdown()


def serve(emu: Emulator, *, socketcand=None, slcan=None, virtual: VirtualPort | None = None,
          ft=None, stop: threading.Event | None = None, exit_on_disconnect: bool = False,
          watch_fd: int | None = None, busy_poll: bool = False) -> str:
    """Run the emulator behind its transports until ``stop`` is set (or a disconnect/EOF).

    Returns the reason it stopped. ``watch_fd``: stop when this fd reaches EOF (the parent's
    pipe: the emulator never outlives the process that started it). ``busy_poll``: poll the
    fds without sleeping while a master is connected (waking a halted virtual CPU from select()
    can take milliseconds; costs a whole CPU, and starves everything else under SCHED_FIFO).
    """
    stop = stop or threading.Event()
    clock = emu.time_fn
    can_ports = [p for p in (socketcand, slcan, virtual) if p is not None]
    if virtual is not None:
        emu.connect(clock())

    def sink_from(port):
        def sink(arb_id, data, extended=False):
            now = clock()
            emu.on_frame(arb_id, data, now, extended)
            for other in can_ports:      # a bus: the other attachments see the frame too
                if other is not port and other is not virtual:
                    other.send_frame(arb_id, data)
        return sink

    sinks = {id(p): sink_from(p) for p in can_ports}

    why = {"reason": None}

    def on_event(name):
        if name == "open":
            emu.connect(clock())
        elif name == "close":
            emu.disconnect(clock())
            if exit_on_disconnect:
                why["reason"] = why["reason"] or "disconnected"
                stop.set()

    for port in (socketcand, slcan):
        if port is not None:
            port.on_event = on_event
            for ev in port.take_events():
                on_event(ev)
    while not stop.is_set():
        now = clock()
        t_next = emu.poll(now)
        if ft is not None:
            ft.wrench[:] = emu.wrench
            t_next = min(t_next, ft.poll(now))
        for a, d in emu.pop_due(now):
            for p in can_ports:
                p.send_frame(a, d)
        rel = emu.next_release()
        if rel is not None:
            t_next = min(t_next, rel)
        if socketcand is not None:
            socketcand.poll()
        if stop.is_set():
            break
        timeout = max(0.0, min(0.05, t_next - clock()))
        if busy_poll and emu.connected:
            timeout = 0.0
        rlist, wlist = [], []
        if socketcand is not None:
            rlist += socketcand.read_fds()
            wlist += socketcand.write_fds()
        for dev in (slcan, ft):
            if dev is not None:
                rlist.append(dev.fileno())
                if dev.wants_write:
                    wlist.append(dev.fileno())
        if watch_fd is not None:
            rlist.append(watch_fd)
        if virtual is not None:
            if rlist or wlist:
                r, w, _ = select.select(rlist, wlist, [], 0)
                _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop)
                timeout = min(timeout, 0.002)
            msg = virtual.recv(timeout)
            while msg is not None:
                emu.on_frame(msg.arbitration_id, msg.data, clock(), msg.is_extended_id)
                for a, d in emu.pop_due(clock()):
                    virtual.send_frame(a, d)
                msg = virtual.recv(0.0)
            continue
        try:
            r, w, _ = select.select(rlist, wlist, [], timeout)
        except InterruptedError:
            continue
        if _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop):
            why["reason"] = why["reason"] or "parent gone"
    return why["reason"] or "stopped"


def _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop) -> bool:
    for fd in r:
        if watch_fd is not None and fd == watch_fd:
            try:
                data = os.read(watch_fd, 4096)
            except OSError:
                data = b""
            if not data:
                stop.set()
                return True
        elif socketcand is not None and fd in socketcand.read_fds():
            socketcand.handle_readable(fd, sinks[id(socketcand)])
        elif slcan is not None and fd == slcan.fileno():
            slcan.handle_read(sinks[id(slcan)])
        elif ft is not None and fd == ft.fileno():
            ft.handle_read()
    for fd in w:
        if socketcand is not None and fd in socketcand.write_fds():
            socketcand.handle_writable(fd)
        elif slcan is not None and fd == slcan.fileno():
            slcan.handle_write()
        elif ft is not None and fd == ft.fileno():
            ft.handle_write()
    return False


class EmulatorThread:
    """The emulator on the ``virtual`` bus in a background thread (tests, ``--transport virtual``)."""

    def __init__(self, emu: Emulator, channel: str, ft=None):
        self.emu = emu
        self.port = VirtualPort(channel)
        self.ft = ft
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, name="hil-emulator", daemon=True)
        self.error: BaseException | None = None

    def _run(self):
        try:
            serve(self.emu, virtual=self.port, ft=self.ft, stop=self.stop_event)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller
            self.error = exc

    def start(self) -> "EmulatorThread":
        self.emu.warmup()
        self.thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)
        self.port.close()
        if self.ft is not None:
            self.ft.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


# ================================================================================ process
def _floats3(field: str, text: str | None):
    if text is None:
        return (0.0, 0.0, 0.0)
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(field, text, "three comma-separated numbers") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(field, text, "three comma-separated finite numbers")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", default="socketcand",
                   help="socketcand, slcan or both (socketcand,slcan); default socketcand")
    p.add_argument("--host", default="127.0.0.1", help="socketcand address (loopback only)")
    p.add_argument("--port", type=int, default=29536,
                   help="socketcand TCP port (default 29536, socketcand's; 0: any free port)")
    p.add_argument("--channel", default="can0", help="socketcand bus name (default can0)")
    p.add_argument("--token-file", default=None,
                   help="socketcand clients must present this file's token (< open can0 TOKEN >;"
                        " default: $NNCTL_SOCKETCAND_TOKEN if set, else no token)")
    p.add_argument("--clock", default="lockstep", help="lockstep or realtime")
    p.add_argument("--period", type=float, default=0.005, help="control period T in s")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate (default 1 Mbit/s)")
    p.add_argument("--enforce-timing", choices=["auto", "on", "off"], default="auto",
                   help="serialise frames at the bit rate (auto: on in realtime)")
    p.add_argument("--seed", type=int, default=0, help="seed of the imperfections and noise")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--trajectory", default=None,
                   help="start on this trajectory (q0, qd0 of its first sample)")
    p.add_argument("--chapter", type=int, default=4, help="chapter variant of the trajectory")
    p.add_argument("--q0", default=None, help="initial joint angles q1,q2,q3 (rad)")
    p.add_argument("--qd0", default=None, help="initial joint velocities (rad/s)")
    p.add_argument("--no-uncertainty", action="store_true", help="plant = nominal model")
    p.add_argument("--ft", dest="ft", action="store_true", default=True,
                   help="serve the F/T sensor on a pty (default)")
    p.add_argument("--no-ft", dest="ft", action="store_false")
    p.add_argument("--ft-rate", type=int, default=1000, help="F/T output rate, Hz")
    p.add_argument("--ft-baud", type=int, default=921_600, help="F/T sensor baud rate")
    p.add_argument("--report", default=None, help="write the statistics JSON here on exit")
    p.add_argument("--truth", default=None, help="write the true joint states (.npz) on exit")
    p.add_argument("--truth-capacity", type=int, default=1 << 17,
                   help="SYNCs of true states kept (default 131072)")
    p.add_argument("--exit-on-disconnect", action="store_true",
                   help="exit when the master disconnects")
    p.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="exit when stdin reaches EOF (the parent died)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run under SCHED_FIFO at this priority (1..99; 0: normal scheduling)")
    p.add_argument("--busy-poll", action="store_true",
                   help="poll without sleeping while connected (uses a whole CPU)")
    p.add_argument("--faults-json", default=None,
                   help="fault scenario (hil.faults.Scenario JSON) to inject")
    p.add_argument("--tool", default=None, metavar="KG,X,Y,Z",
                   help="a tool on the F/T sensor: mass (kg) and centre of gravity (m, sensor "
                        "frame); its weight is in the sensed wrench (nnctl calibrate tool)")
    add_contact_arguments(p)


def add_contact_arguments(p: argparse.ArgumentParser) -> None:
    """The contact environment in the emulator (hil/environment.py; docs/hil.md)."""
    from hil.environment import ALL_SURFACES, PROFILES

    g = p.add_argument_group("contact environment (hidden from the master)")
    g.add_argument("--contact", default="none",
                   help="surface kind: none (default), " + ", ".join(ALL_SURFACES))
    g.add_argument("--contact-p0", default=None, metavar="X,Y,Z",
                   help="a point of the surface, m (default: the kind's)")
    g.add_argument("--contact-normal", default=None, metavar="NX,NY,NZ",
                   help="surface normal pointing into the environment (the push direction)")
    g.add_argument("--contact-tangent", default=None, metavar="TX,TY,TZ",
                   help="tangent along which the profile varies (crack, sine, curved)")
    g.add_argument("--contact-ke", default="10000",
                   help="stiffness, N/m, or a profile: " + ", ".join(PROFILES))
    g.add_argument("--contact-be", type=float, default=0.0, help="contact damping, N s/m")
    g.add_argument("--contact-radius", type=float, default=1.0,
                   help="curved sheet: radius of curvature, m (default 1)")
    g.add_argument("--contact-centre", type=float, default=0.0,
                   help="tangential coordinate of the curved apex / crack / sine phase, m")
    g.add_argument("--ft-noise-pct", type=float, default=0.0,
                   help="relative F/T noise on the contact force, uniform +-, fraction (0.01 = 1 %%)")


def _tool_from_args(args) -> dict:
    """Imperfection overrides of ``--tool KG,X,Y,Z`` ({} without it)."""
    text = getattr(args, "tool", None)
    if text is None:
        return {}
    try:
        v = [float(x) for x in str(text).split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not all(math.isfinite(x) for x in v) or not 0 < v[0] <= 50:
        raise ConfigError("tool", text, "KG,X,Y,Z: a mass in (0, 50] kg and a centre of gravity (m)")
    return {"tool_mass": v[0], "tool_cog": tuple(v[1:])}


def contact_from_args(args):
    """The Environment of ``--contact ...`` (None for ``none``); ConfigError on bad input."""
    kind = getattr(args, "contact", "none")
    if kind in (None, "none"):
        return None
    from hil.environment import ALL_SURFACES, Environment

    if kind not in ALL_SURFACES:
        raise ConfigError("contact", kind, "none or one of " + ", ".join(ALL_SURFACES))
    ke = args.contact_ke
    try:
        ke = float(ke)
    except (TypeError, ValueError):
        pass                                  # a profile name: Environment checks it
    kw = {}
    for name, attr in (("p0", "contact_p0"), ("normal", "contact_normal"),
                       ("tangent", "contact_tangent")):
        v = getattr(args, attr)
        if v is not None:
            kw[name] = _floats3("contact-" + name, v)
    if kind == "curved":
        kw["radius"] = args.contact_radius
    if kind in ("curved", "crack", "sine"):
        kw["centre"] = args.contact_centre
    try:
        return Environment(kind, ke, args.contact_be, **kw)
    except ConfigError as exc:
        raise ConfigError("contact-" + exc.field.replace("_", "-"), exc.value, exc.allowed) from None


def make_emulator(*, clock="lockstep", period=0.005, q0=(0.0, 0.0, 0.0), qd0=(0.0, 0.0, 0.0),
                  seed=0, imperfections="default", bitrate=1_000_000, enforce_timing=None,
                  uncertainty=True, ft=False, ft_rate=1000, ft_baud=921_600, contact=None,
                  truth_capacity=1 << 17, imperfection_overrides: dict | None = None,
                  ft_noise_pct: float = 0.0):
    """An Emulator with seeded imperfections and (optionally) its F/T sensor pty.
    ``imperfection_overrides``: fields replacing the seeded ones (e.g. a tool, calibration)."""
    imp = Imperfections.seeded(seed, imperfections, **(imperfection_overrides or {}))
    sensor = None
    if ft:
        from hil.ft_pty import FtSensorPty

        sensor = FtSensorPty(rate_hz=ft_rate, baud=ft_baud, bias=imp.ft_bias, noise=imp.ft_noise,
                             seed=seed)
    try:
        emu = Emulator(period=period, clock=clock, q0=q0, qd0=qd0, uncertainty=uncertainty,
                       imperfections=imp, bitrate=bitrate, enforce_timing=enforce_timing,
                       ft=sensor, contact=contact, truth_capacity=truth_capacity,
                       ft_noise_pct=ft_noise_pct, seed=seed)
    except BaseException:
        if sensor is not None:
            sensor.close()
        raise
    return emu, sensor


def build(args):
    """Emulator and its transports from parsed arguments (validated; ConfigError on bad input)."""
    from drivers import ft_protocol as ftp

    if args.clock not in CLOCKS:
        raise ConfigError("clock", args.clock, "one of " + ", ".join(CLOCKS))
    kinds = [k.strip() for k in str(args.transport).split(",") if k.strip()]
    for k in kinds:
        if k not in ("socketcand", "slcan"):
            raise ConfigError("transport", k, "socketcand, slcan or socketcand,slcan "
                              "(virtual runs in-process: nnctl hil --transport virtual)")
    if not kinds:
        raise ConfigError("transport", args.transport, "socketcand, slcan or socketcand,slcan")
    if args.imperfections not in ("default", "none"):
        raise ConfigError("imperfections", args.imperfections, "default or none")
    check_positive("period", args.period)
    check_bitrate(args.bitrate)
    if args.ft:
        ftp.check_stream_config(args.ft_rate, args.ft_baud)
    q0, qd0 = _floats3("q0", args.q0), _floats3("qd0", args.qd0)
    if args.trajectory is not None:
        from firmware_py import trajectories

        table = trajectories.make(args.trajectory, chapter=args.chapter).table(args.period)
        q0, qd0 = tuple(table.q[0]), tuple(table.qd[0])
    enforce = {"auto": None, "on": True, "off": False}[args.enforce_timing]
    contact = contact_from_args(args)
    noise_pct = getattr(args, "ft_noise_pct", 0.0)
    if not (math.isfinite(noise_pct) and 0.0 <= noise_pct <= 0.5):
        raise ConfigError("ft-noise-pct", noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
    emu, ft = make_emulator(clock=args.clock, period=args.period, q0=q0, qd0=qd0, seed=args.seed,
                            imperfections=args.imperfections, bitrate=args.bitrate,
                            enforce_timing=enforce, uncertainty=not args.no_uncertainty,
                            ft=args.ft, ft_rate=args.ft_rate, ft_baud=args.ft_baud,
                            truth_capacity=args.truth_capacity, contact=contact,
                            ft_noise_pct=noise_pct, imperfection_overrides=_tool_from_args(args))
    if getattr(args, "faults_json", None):
        from hil.faults import attach_emulator_faults

        attach_emulator_faults(emu, ft, args.faults_json)
    server = slcan = None
    try:
        if "socketcand" in kinds:
            from hil.socketcand_server import SocketcandServer

            from drivers.can_bus import socketcand_token

            server = SocketcandServer(args.host, args.port, args.channel,
                                      token=socketcand_token(getattr(args, "token_file", None)))
        if "slcan" in kinds:
            from hil.slcan_pty import SlcanPty

            slcan = SlcanPty(args.bitrate)
    except BaseException:
        if ft is not None:
            ft.close()
        raise
    return emu, server, slcan, ft


def endpoints(server, slcan, ft) -> dict:
    ep = {}
    if server is not None:
        ep["socketcand"] = {"host": server.host, "port": server.port, "channel": server.channel}
    if slcan is not None:
        ep["slcan"] = slcan.path
    if ft is not None:
        ep["ft"] = ft.path
    return ep


def set_rt_priority(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for this process if allowed; returns what is in effect."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ConfigError("rt-priority", priority, "an integer 0..99 (0: normal scheduling)")
    if priority == 0:
        return "SCHED_OTHER"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (OSError, AttributeError) as exc:
        return f"SCHED_OTHER (SCHED_FIFO refused: {exc})"


def _die_with_parent() -> None:
    """Linux: get SIGTERM when the parent process dies (belt and braces with stdin EOF)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run(args) -> int:
    emu, server, slcan, ft = build(args)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    if args.exit_on_stdin_eof:
        _die_with_parent()
    reason = "stopped"
    try:
        emu.warmup()
        sched = set_rt_priority(args.rt_priority)
        import gc

        gc.collect()
        gc.freeze()     # everything allocated so far is permanent: later collections stay short
        info = {"event": "ready", "pid": os.getpid(), "clock": emu.clock, "period": emu.period,
                "bitrate": emu.bitrate, "sched": sched, "endpoints": endpoints(server, slcan, ft)}
        sys.stdout.write(json.dumps(info) + "\n")
        sys.stdout.flush()
        reason = serve(emu, socketcand=server, slcan=slcan, ft=ft, stop=stop,
                       exit_on_disconnect=args.exit_on_disconnect,
                       watch_fd=0 if args.exit_on_stdin_eof else None, busy_poll=args.busy_poll)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        st = emu.stats()
        st["reason"] = reason
        if emu.faults is not None:
            st["fault_injection"] = emu.faults.report()
        st["sched"] = sched if "sched" in locals() else None
        st["transports"] = {k: v.stats() for k, v in (("socketcand", server), ("slcan", slcan))
                            if v is not None}
        if args.report:
            tmp = args.report + ".tmp"
            with open(tmp, "w") as f:
                json.dump(st, f)
            os.replace(tmp, args.report)
        if args.truth:
            tmp = args.truth + ".tmp.npz"
            np.savez(tmp, **emu.truth())
            os.replace(tmp, args.truth)
        for dev in (server, slcan, ft):
            if dev is not None:
                dev.close()
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.emulator", description=__doc__.split("\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"emulate: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
