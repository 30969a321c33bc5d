"""Fault injection for the HIL: scenario files, injectors, the expected reactions, the report.

A scenario (TOML) lists faults, each scripted by cycle (``at``, ``duration`` in control cycles)
or by time (``at_s``, ``duration_s``)::

    seed = 1
    [[fault]]
    kind = "can_drop"
    at = 100
    duration = 2
    rate = 1.0          # kind-specific parameters, see KINDS

Where each kind is injected:

* emulator side (:class:`EmulatorFaults`, hooked into ``hil.emulator.Emulator`` and
  ``hil.ft_pty.FtSensorPty``; the cycle is the emulator's SYNC count since the drives were
  enabled, so it equals the executive's cycle index): CAN drop / delay / duplicate /
  out-of-order / bus-off, serial corruption / truncation / disconnect / frozen sensor, encoder
  jump, amplifier fault (statusword fault bit + EMCY);
* controller side (:class:`MasterFaults`, a wrapper of the encoder driver in the master
  process): NaN/Inf in a measured value (the CAN and serial frames carry integers: a NaN can
  only appear at the driver boundary), a forced deadline overrun (the cycle's work is made
  longer), NN divergence (the learning rate is raised far beyond the stable region), the
  emulator process killed (SIGKILL to its group, or the emulator thread stopped).

:data:`KINDS` is the reaction table (docs/reliability.md is generated from the same data):
detection, reaction, reason code, recovery. :func:`episode_report` turns one run's result into
the per-fault report line.
"""
from __future__ import annotations

import json
import math
import os
import time
import tomllib
from dataclasses import asdict, dataclass, field

import numpy as np

from drivers import ft_protocol as ftp
from firmware_py.errors import ConfigError


@dataclass(frozen=True)
class Kind:
    side: str            # "emulator" or "controller"
    detection: str
    reaction: str        # hold | safe stop | fallback | count | ignore
    reason: str          # Reason name (firmware_py.safety) or runner code
    recovery: str
    rearm: bool          # drives re-armed (enable()) after the fault clears
    params: dict = field(default_factory=dict)   # name -> (default, lo, hi)
    needs: str = ""      # "ft", "nn", "process", "socketcand" (the campaign's transport)


_RESUMED = ("re-armed (5 fresh samples, enable()) and resumed: controller re-initialised, "
            "NN weights kept, 1 s quintic blend back onto the trajectory")

KINDS: dict[str, Kind] = {
    "can_drop": Kind("emulator", "TPDO missing at the read deadline: sequence unchanged",
                     "hold", "SENSOR_STALE",
                     "next complete TPDO set: controller runs again (<= stale_hold cycles held); "
                     "longer: safe stop, " + _RESUMED, True,
                     {"rate": (1.0, 0.0, 1.0)}),
    "can_delay": Kind("emulator", "TPDOs delivered late, in a later SYNC window: their bus "
                      "timestamp precedes that window's SYNC, so they are discarded (tpdo_late) "
                      "and the sequence stays unchanged", "hold", "SENSOR_STALE", "as can_drop",
                      True,
                      {"delay_cycles": (1, 1, 100)}),
    "can_duplicate": Kind("emulator", "second copy arrives after the cycle's set is complete: "
                          "counted as tpdo_late, never applied", "ignore", "NONE",
                          "nothing to recover", True),
    "can_reorder": Kind("emulator", "this cycle's TPDOs held back and sent after the next "
                        "cycle's: the older set's bus timestamp precedes the window's SYNC, so "
                        "it is discarded as tpdo_late",
                        "hold", "SENSOR_STALE", "as can_drop", True),
    "can_bus_off": Kind("emulator", "no frame in either direction: TPDOs missing",
                        "safe stop", "SENSOR_STALE", "after bus-on: " + _RESUMED, True),
    "serial_corrupt": Kind("emulator", "CRC mismatch: frame discarded by the parser, the "
                           "sensor's frame counter does not advance", "hold", "FORCE_STALE",
                           "next valid frame; longer than stale_hold: safe stop (a force "
                           "controller: position hold), then as can_bus_off", True,
                           {"rate": (1.0, 0.0, 1.0)}, "ft"),
    "serial_truncate": Kind("emulator", "partial frame: the parser resynchronises, frame "
                            "counter unchanged", "hold", "FORCE_STALE", "as serial_corrupt",
                            True, {"keep_bytes": (10, 1, 31)}, "ft"),
    "serial_disconnect": Kind("emulator", "no bytes: frame counter unchanged",
                              "safe stop", "FORCE_STALE",
                              "sensor streams again: " + _RESUMED, True, {}, "ft"),
    "serial_frozen": Kind("emulator", "the same frame repeated: the sensor's own frame counter "
                          "(SerialForceSensor's sequence) stops", "safe stop", "FORCE_STALE",
                          "fresh frames: " + _RESUMED, True, {}, "ft"),
    "ft_stuck": Kind("emulator", "frame counter advances but the values repeat bit-identically "
                     "(stuck ADC): force_frozen_frames (10) identical reads", "safe stop",
                     "FORCE_FROZEN", "values move again: " + _RESUMED, True, {}, "ft"),
    "ft_status": Kind("emulator", "the sensor flags its frames (status bits, default supply "
                      "fault 0x20; saturated 0x01 and overtemperature 0x02 likewise): any bit "
                      "of force_status_mask (0x23) makes the frame invalid (safety layer)",
                      "safe stop", "FORCE_INVALID",
                      "valid frames again: " + _RESUMED, True, {"bits": (0x20, 1, 0xFF)}, "ft"),
    "encoder_jump": Kind("emulator", "fresh sample moved more than qd_max x elapsed time + "
                         "encoder_jump_margin (0.05 rad) since the last accepted sample "
                         "(safety layer, from the data alone)", "safe stop", "ENCODER_JUMP",
                         "not re-armed: the encoder must be re-referenced (calibration)", False,
                         {"joint": (1, 0, 2), "rad": (0.2, -10.0, 10.0)}),
    "can_frozen": Kind("emulator", "the drives repeat their last TPDO set, on time: each "
                       "joint's (q, qd) bit-identical for encoder_frozen_frames (5) fresh "
                       "samples while it reports motion (safety layer, from the data alone)",
                       "safe stop", "ENCODER_FROZEN",
                       "not re-armed: the feedback is in doubt (inspect the drive)", False,
                       {"joint": (-1, -1, 2)}),
    "can_replay": Kind("emulator", "TPDO sets age_cycles old sent as this cycle's: the position "
                       "steps back against the reported velocity (leaky sum of q_k - q_k-1 - "
                       "T (qd_k + qd_k-1) / 2 beyond encoder_consistency_margin, 0.02 rad)",
                       "safe stop", "ENCODER_INCONSISTENT",
                       "not re-armed: the feedback is in doubt (inspect the bus)", False,
                       {"age_cycles": (10, 1, 200)}),
    "can_garbage": Kind("emulator", "one malformed socketcand line (`< frame 181 1.0 0 >`) "
                        "among a cycle's TPDOs: the strict client (drivers.can_bus."
                        "SocketcandBus) counts a transport error, keeps the valid frames "
                        "around it and replays nothing; the encoder's bus_errors moved in this "
                        "cycle's read (executive)", "safe stop", "BUS_ERROR",
                        "not re-armed: what the transport delivered is in doubt (reconnect, "
                        "restart the run)", False, {}, "socketcand"),
    "amp_fault": Kind("emulator", "statusword fault bit + EMCY (0x2310 overcurrent): the "
                      "drive set's fault, polled by the executive each cycle", "safe stop",
                      "DRIVE_FAULT", "fault reset by enable(): " + _RESUMED, True,
                      {"joint": (0, 0, 2), "code": (0x2310, 1, 0xFFFF)}),
    "nan": Kind("controller", "q or qd NaN/Inf at the driver boundary", "safe stop",
                "SENSOR_NONFINITE", "finite samples again: " + _RESUMED, True,
                {"joint": (0, 0, 2), "value": ("nan", None, None)}),
    "emulator_kill": Kind("controller", "SIGKILL of the emulator: the runner sees the process "
                          "gone at the first missing TPDO set (on the robot: heartbeat lost)",
                          "safe stop", "EMULATOR_LOST",
                          "none (restart the emulator / robot): not re-armed", False, {},
                          "process"),
    "deadline_overrun": Kind("controller", "cycle work beyond the period (watchdog budget); in "
                             "real time also the deadline (skip ahead)", "count",
                             "WATCHDOG_CYCLE",
                             "next cycle on time; >= watchdog_cycles in a row: safe stop, then "
                             + _RESUMED, True, {"extra_ms": (12.0, 0.0, 40.0)}),
    "nn_divergence": Kind("controller", "NN output or weight norm beyond its bound (or "
                          "NaN) after the learning rate is raised", "fallback", "NN_DIVERGED",
                          "base controller (PD / computed torque) for the rest of the run", True,
                          {"eta": (10.0, 0.0, 10.0)}, "nn"),
}


@dataclass
class Fault:
    kind: str
    at: int                   # first cycle
    duration: int             # cycles (>= 1)
    params: dict

    def active(self, k: int) -> bool:
        return self.at <= k < self.at + self.duration

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Scenario:
    faults: list
    seed: int = 0
    source: str = "<dict>"

    def to_json(self) -> str:
        return json.dumps({"seed": self.seed, "faults": [f.to_dict() for f in self.faults]})

    @staticmethod
    def from_json(text: str) -> "Scenario":
        d = json.loads(text)
        return Scenario([Fault(**f) for f in d["faults"]], int(d.get("seed", 0)), "<json>")


_FAULT_KEYS = {"kind", "at", "duration", "at_s", "duration_s"}


def parse_scenario(doc: dict, period: float, source: str = "<dict>") -> Scenario:
    if not isinstance(doc, dict):
        raise ConfigError("faults", doc, "a TOML table")
    for k in doc:
        if k not in ("seed", "fault"):
            raise ConfigError(f"faults.{k}", doc[k], "seed or [[fault]]")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ConfigError("faults.seed", seed, "an integer in [0, 2^32)")
    items = doc.get("fault", [])
    if not isinstance(items, list) or not items:
        raise ConfigError("faults.fault", items, "one or more [[fault]] tables")
    out = []
    for i, f in enumerate(items):
        name = f"fault[{i}]"
        if not isinstance(f, dict):
            raise ConfigError(name, f, "a table")
        kind = f.get("kind")
        if kind not in KINDS:
            raise ConfigError(f"{name}.kind", kind, "one of " + ", ".join(KINDS))
        spec = KINDS[kind]
        for k in f:
            if k not in _FAULT_KEYS and k not in spec.params:
                raise ConfigError(f"{name}.{k}", f[k], "one of " + ", ".join(
                    sorted(_FAULT_KEYS | set(spec.params))))
        if ("at" in f) == ("at_s" in f):
            raise ConfigError(f"{name}.at", f.get("at"), "exactly one of at (cycle) or at_s (s)")
        at = _cycles(f"{name}.at", f["at"], 1) if "at" in f else \
            _cycles(f"{name}.at_s", f["at_s"], period)
        if "duration" in f and "duration_s" in f:
            raise ConfigError(f"{name}.duration", f["duration"], "duration or duration_s, not both")
        dur = _cycles(f"{name}.duration", f["duration"], 1) if "duration" in f else \
            _cycles(f"{name}.duration_s", f["duration_s"], period) if "duration_s" in f else 1
        if dur < 1:
            raise ConfigError(f"{name}.duration", dur, "at least 1 cycle")
        params = {}
        for p, (default, lo, hi) in spec.params.items():
            v = f.get(p, default)
            if p == "value":
                if v not in ("nan", "inf", "-inf"):
                    raise ConfigError(f"{name}.value", v, "nan, inf or -inf")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    not math.isfinite(v) or not lo <= v <= hi:
                raise ConfigError(f"{name}.{p}", v, f"a number in [{lo}, {hi}]")
            elif isinstance(default, int) and not isinstance(default, bool) and int(v) != v:
                raise ConfigError(f"{name}.{p}", v, f"an integer in [{lo}, {hi}]")
            params[p] = int(v) if isinstance(default, int) and not isinstance(v, str) else v
        out.append(Fault(kind, at, dur, params))
    return Scenario(out, seed, source)


def _cycles(field_name, v, scale) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 \
            or v > 1e9:
        raise ConfigError(field_name, v, "a number >= 0")
    if scale == 1 and int(v) != v:
        raise ConfigError(field_name, v, "an integer number of cycles")
    return int(round(v / scale)) if scale != 1 else int(v)


def load_scenario(path, period: float) -> Scenario:
    from firmware_py import files

    text = files.read_text(path, "faults", what="fault scenario")   # regular, <= 1 MiB
    try:
        doc = tomllib.loads(text)
    except RecursionError:
        raise ConfigError("faults", str(path), "valid TOML (nested too deeply)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("faults", str(path), f"valid TOML ({exc})") from None
    return parse_scenario(doc, period, str(path))


# ===================================================================== emulator side
class EmulatorFaults:
    """Hooks called by the emulator (``Emulator.faults`` / ``FtSensorPty.faults``)."""

    def __init__(self, faults, seed: int = 0):
        self.faults = [f for f in faults if KINDS[f.kind].side == "emulator"]
        self.rng = np.random.default_rng(seed)
        self.cycle = -1                 # index of the current sample (-1: not started)
        self.injected = {i: 0 for i in range(len(self.faults))}
        self.pos_offset = [0, 0, 0]     # encoder counts added (encoder_jump)
        self._held: list = []           # (release cycle, arb_id, data, bus ts) delayed frames
        self._bypass = False
        self._last_ft = None
        self._amp_done = set()
        self._stuck = None              # counts held by ft_stuck
        self._tpdo_hist: dict = {}      # arb_id -> {cycle: data} of the TPDOs sent (replay)
        self._garbled = -1              # last cycle a can_garbage line was sent

    def _active(self, kind):
        for i, f in enumerate(self.faults):
            if f.kind == kind and f.active(self.cycle):
                return i, f
        return None, None

    # called for every received frame; True: the frame is lost (bus-off)
    def on_rx(self, emu, arb_id, now) -> bool:
        if arb_id == 0x080:            # SYNC: the cycle clock of the schedule
            if emu.started:
                self.cycle += 1
            self._on_cycle(emu, now)
        i, f = self._active("can_bus_off")
        if i is not None:
            self.injected[i] += 1
            return True
        return False

    def _on_cycle(self, emu, now):
        k = self.cycle
        if k < 0:
            return
        for i, f in enumerate(self.faults):
            if f.kind == "amp_fault" and k == f.at and i not in self._amp_done:
                self._amp_done.add(i)
                self.injected[i] += 1
                emu.fault(int(f.params["joint"]), int(f.params["code"]), now=now)
            elif f.kind == "encoder_jump" and k == f.at:
                j = int(f.params["joint"])
                self.pos_offset[j] += int(round(f.params["rad"] * emu._cpr[j]))
                self.injected[i] += 1

    def _is_tpdo(self, emu, arb_id):
        return arb_id in emu.tpdo_ids      # every TPDO of the mapping in force

    # called by Emulator._emit; True: the frame is consumed here (dropped / held)
    def on_emit(self, emu, arb_id, data, now) -> bool:
        if self._bypass:
            return False
        i, f = self._active("can_bus_off")
        if i is not None:
            return True
        if not self._is_tpdo(emu, arb_id) or self.cycle < 0:
            return False
        i, f = self._active("can_drop")
        if i is not None and self.rng.random() < f.params["rate"]:
            self.injected[i] += 1
            return True
        i, f = self._active("can_delay")
        if i is not None:
            self.injected[i] += 1
            # delivered late, stamped when it was on the bus (a transport delay, not a drive's)
            self._held.append((self.cycle + int(f.params["delay_cycles"]), arb_id, bytes(data),
                               emu.bus_time(now)))
            return True
        i, f = self._active("can_reorder")
        if i is not None:
            self.injected[i] += 1
            self._held.append((self.cycle + 1, arb_id, bytes(data), emu.bus_time(now)))
            return True
        i, f = self._active("can_duplicate")
        if i is not None:
            self.injected[i] += 1
            self._emit(emu, arb_id, data, now)
            self._emit(emu, arb_id, data, now)
            return True
        i, f = self._active("can_garbage")
        if i is not None and self._garbled != self.cycle:
            # the cycle's first TPDO, then one malformed line in the same burst (the window):
            # the TPDOs after it are sent as usual
            self._garbled = self.cycle
            self.injected[i] += 1
            self._emit(emu, arb_id, data, now)
            self._raw_line(emu, b"< frame %03X 1.0 0 >" % arb_id)
            return True
        return self._frozen_or_replayed(emu, arb_id, data, now)

    @staticmethod
    def _raw_line(emu, line: bytes) -> None:
        """Queue ``line`` right after the last frame queued, in its burst (socketcand only)."""
        from hil.emulator_core import RAW_LINE

        t, _, _, burst, ts = emu.out[-1]
        emu.out.append((t, RAW_LINE, line, burst, ts))

    def _frozen_or_replayed(self, emu, arb_id, data, now) -> bool:
        """can_frozen: the last set before the fault again; can_replay: the set of age_cycles
        ago, each sent in place of this cycle's (the master sees a complete, on-time set)."""
        hist = self._tpdo_hist.setdefault(arb_id, {})
        for kind in ("can_frozen", "can_replay"):
            i, f = self._active(kind)
            if i is None:
                continue
            if kind == "can_frozen":
                j = int(f.params["joint"])
                if j >= 0:
                    from drivers import can_protocol as cp

                    if cp.tpdo1_cob_id(emu.node_ids[j]) != arb_id:
                        continue
                old = hist.get(f.at - 1)
            else:
                old = hist.get(self.cycle - int(f.params["age_cycles"]))
            if old is None:
                continue
            self.injected[i] += 1
            self._emit(emu, arb_id, old, now)
            return True
        hist[self.cycle] = bytes(data)
        if len(hist) > 256:
            del hist[min(hist)]
        return False

    def after_tpdos(self, emu, now):
        """After this cycle's TPDOs: send the held frames that are due (older data, late)."""
        if not self._held:
            return
        keep = []
        for rel, a, d, ts in self._held:
            if rel <= self.cycle:
                emu._emit(a, d, now, ts=ts)
            else:
                keep.append((rel, a, d, ts))
        self._held = keep

    def _emit(self, emu, a, d, now):
        self._bypass = True
        try:
            emu._emit(a, d, now)
        finally:
            self._bypass = False

    # F/T sensor frames (FtSensorPty.sample)
    def ft_data(self, data):
        k = self.cycle
        if k < 0:
            self._last_ft = bytes(data)
            return data
        i, f = self._active("serial_disconnect")
        if i is not None:
            self.injected[i] += 1
            return b""
        i, f = self._active("serial_frozen")
        if i is not None and self._last_ft is not None:
            self.injected[i] += 1
            return self._last_ft
        i, f = self._active("ft_stuck")
        if i is not None and self._last_ft is not None and len(data) == ftp.FRAME_LEN:
            # this frame's counter and status, the values of the last frame before the fault
            self.injected[i] += 1
            if self._stuck is None:
                self._stuck = ftp.decode_frame(self._last_ft).counts
            fr = ftp.decode_frame(bytes(data))
            return ftp.frame_bytes(fr.seq, self._stuck, fr.status)
        self._stuck = None
        i, f = self._active("ft_status")
        if i is not None and len(data) == ftp.FRAME_LEN:
            # this frame, flagged by the sensor (the counts unchanged, a valid CRC)
            self.injected[i] += 1
            fr = ftp.decode_frame(bytes(data))
            data = ftp.frame_bytes(fr.seq, fr.counts, fr.status | int(f.params["bits"]))
        i, f = self._active("serial_truncate")
        if i is not None:
            self.injected[i] += 1
            return bytes(data)[:int(f.params["keep_bytes"])]
        i, f = self._active("serial_corrupt")
        if i is not None and self.rng.random() < f.params["rate"]:
            self.injected[i] += 1
            b = bytearray(data)
            j = int(self.rng.integers(0, len(b)))
            b[j] ^= 1 << int(self.rng.integers(0, 8))
            return bytes(b)
        self._last_ft = bytes(data)
        return data

    def report(self) -> dict:
        return {"cycle": self.cycle, "injected": [self.injected[i] for i in range(len(self.faults))]}


# ===================================================================== controller side
class MasterFaults:
    """Wraps the encoder (the CanDriveSet) in the master: the controller-side faults. (The
    detection of every fault is the safety layer's, from the data alone: nothing here filters.)"""

    def __init__(self, inner, faults, *, period: float, controller=None, kill=None):
        self.inner = inner
        self.all_faults = list(faults)
        self.late_at: dict = {}         # fault index -> late TPDO count when it was injected
        self.faults = [f for f in faults if KINDS[f.kind].side == "controller"]
        self.period = float(period)
        self.controller = controller
        self.kill = kill
        self.ex = None
        self.injected = [0] * len(self.faults)
        self._killed = False

    def __getattr__(self, name):       # everything else goes to the driver
        return getattr(self.inner, name)

    def _k(self) -> int:
        return self.ex.k if self.ex is not None else -1

    def late_tpdos(self) -> int | None:
        st = getattr(self.inner, "stats", None)
        return None if st is None else int(getattr(st, "tpdo_late", 0))

    def read(self, q_out, qd_out) -> int:
        seq = self.inner.read(q_out, qd_out)
        k = self._k()
        if len(self.late_at) < len(self.all_faults):     # the report's "after the injection"
            for i, f in enumerate(self.all_faults):
                if i not in self.late_at and k >= f.at:
                    self.late_at[i] = self.late_tpdos()
        for i, f in enumerate(self.faults):
            if not f.active(k):
                continue
            if f.kind == "nan":
                q_out[int(f.params["joint"])] = float(f.params["value"])
                self.injected[i] += 1
            elif f.kind == "deadline_overrun":
                self.injected[i] += 1
                extra = f.params["extra_ms"] * 1e-3
                clk = getattr(self.ex, "clock", None)
                if clk is not None and type(clk).__name__ == "HilLockstepClock":
                    clk.t += extra          # simulated time: the cycle's work took `extra` longer
                else:
                    t_end = time.perf_counter() + extra
                    while time.perf_counter() < t_end:
                        pass
            elif f.kind == "nn_divergence" and self.controller is not None:
                if hasattr(self.controller, "eta"):
                    self.controller.eta = float(f.params["eta"])
                    self.injected[i] += 1
            elif f.kind == "emulator_kill" and not self._killed and self.kill is not None:
                self._killed = True
                self.injected[i] += 1
                # from another thread: reaping the process must not stall this cycle (the
                # watchdog would see the loop hang instead of the link going away)
                import threading

                threading.Thread(target=self.kill, name="fault-kill", daemon=True).start()
        return seq


# ===================================================================== rearm
def try_rearm(ds, max_cycles: int = 400, fresh_needed: int = 5) -> tuple[bool, int]:
    """After a safe stop: zero-torque SYNC cycles until ``fresh_needed`` consecutive complete
    TPDO sets arrive (the fault cleared), then ``enable()`` (fault reset, arming). Returns
    (re-armed, cycles waited). Never raises."""
    q, qd, tau = np.zeros(3), np.zeros(3), np.zeros(3)
    fresh = 0
    last = None
    for n in range(max_cycles):
        try:
            seq = ds.read(q, qd)
            ds.write(tau)
        except Exception:  # noqa: BLE001 - a dead bus: not re-armable
            return False, n
        if seq != last and np.all(np.isfinite(q)):
            fresh += 1
        else:
            fresh = 0
        last = seq
        if fresh >= fresh_needed:
            try:
                ds.enable()
            except Exception:  # noqa: BLE001
                return False, n
            return True, n
    return False, max_cycles


# ===================================================================== report
STALE_KINDS = ("can_drop", "can_delay", "can_reorder", "can_bus_off", "serial_corrupt",
               "serial_truncate", "serial_disconnect", "serial_frozen", "ft_stuck", "ft_status")


def expected_reaction(fault: Fault, stale_hold: int = 2, frozen_frames: int = 10) -> str:
    """The table's reaction for this fault's duration: the stale-type kinds are bridged for
    stale_hold cycles, then a safe stop; ft_stuck is seen only after frozen_frames repeats."""
    spec = KINDS[fault.kind]
    if fault.kind not in STALE_KINDS:
        return spec.reaction
    bad = fault.duration - (frozen_frames - 1 if fault.kind == "ft_stuck" else 0)
    if bad <= 0:
        return "ignore"
    return "hold" if bad <= stale_hold else "safe stop"


DETECT_WINDOW = 20      # cycles after a fault's last cycle in which its reaction must show


def fault_events(flags_rows=None, stops=()) -> list:
    """Every safety reason of a run with its cycle: ``(cycle, reason name, "flag" | "stop")``.

    ``flags_rows``: (cycle, safety_flags) per recorded cycle (the episode's telemetry);
    ``stops``: (cycle, reason name) of every safe stop (the executive's recoveries and its final
    stop: a stop that ends the loop has no telemetry row of its own)."""
    from firmware_py.safety import Reason

    out = []
    for k, fl in (flags_rows if flags_rows is not None else ()):
        f = int(fl)
        r = 0
        while f:
            if f & 1:
                out.append((int(k), Reason(r).name, "flag"))
            f >>= 1
            r += 1
    out += [(int(k), str(r), "stop") for k, r in stops]
    return sorted(out)


def observed_reaction(fault: Fault, events: list, window: int = DETECT_WINDOW) -> tuple:
    """(reaction, reason, first cycle) seen in the fault's window [at, at + duration + window):
    only what happened after the injection counts, never a reason from before it."""
    spec = KINDS[fault.kind]
    lo, hi = fault.at, fault.at + fault.duration + window
    inw = [e for e in events if lo <= e[0] < hi]
    stops = [e for e in inw if e[2] == "stop"]
    if stops:
        return "safe stop", stops[0][1], stops[0][0]
    for name, reaction in (("NN_DIVERGED", "fallback"),
                           (spec.reason, "count" if spec.reason == "WATCHDOG_CYCLE" else "hold"),
                           ("SENSOR_STALE", "hold"), ("FORCE_STALE", "hold")):
        hit = [e for e in inw if e[1] == name]
        if hit:
            return reaction, name, hit[0][0]
    return "ignore", "NONE", None


def episode_report(fault: Fault, result: dict, injected: int, *, events=None, rearmed=None,
                   max_error=None, stale_hold: int = 2, frozen_frames: int = 10,
                   n_steps=None, late_after=None) -> dict:
    """One line of the --faults report from a run's result, by the honest definitions:

    * ``detected``: the fault was injected and *its kind's* reason (KINDS[kind].reason) fired at
      or after the injection cycle, within DETECT_WINDOW cycles after the fault's end (a reason
      that fired before the injection, or another kind's reason, does not count);
      ``can_duplicate`` (reason NONE: the copy is discarded) is detected when late TPDOs were
      counted after the injection (``late_after``);
    * ``reaction`` / ``reason``: what happened in that window (:func:`observed_reaction`);
    * ``recovered``: the run resumed after every stop and finished its cycles (``n_steps``); a
      stop that stood, or drives re-armed only after the run ended, is not a recovery.

    ``events``: :func:`fault_events` of the run."""
    spec = KINDS[fault.kind]
    expected = expected_reaction(fault, stale_hold, frozen_frames)
    exs = ((result.get("loop") or {}).get("executive") or {})
    fr = result.get("fault_run") or {}
    recs = exs.get("recoveries") or fr.get("recoveries") or []
    final_stop = result.get("safe_stop") or result.get("stopped_reason")
    events = events or []
    reaction, observed_reason, at_cycle = observed_reaction(fault, events)
    if fault.kind == "can_duplicate":
        detected = bool(injected) and bool(late_after)
    else:
        lo, hi = fault.at, fault.at + fault.duration + DETECT_WINDOW
        detected = bool(injected) and any(lo <= k < hi and r == spec.reason
                                          for k, r, _ in events)
    k_end = fr.get("k_end")
    n = n_steps if n_steps is not None else fr.get("n_steps")
    finished = k_end is not None and n is not None and int(k_end) >= int(n)
    stopped_ever = bool(recs) or bool(final_stop)
    recovered = finished and not final_stop and all(r.get("recovered") for r in recs)
    resume_cycle = None
    finished = result.get("completed", result.get("safe_stop") is None)
    if reaction == "safe stop":
        for r in recs:
            if r.get("recovered") and r.get("stop_cycle", -1) >= fault.at:
                resume_cycle = r["resume_cycle"]
                break
    expected_reason = spec.reason if expected != "ignore" else "NONE"
    return {"kind": fault.kind, "at": fault.at, "duration": fault.duration,
            "injected": int(injected), "detected": bool(detected), "reaction": reaction,
            "reason": observed_reason, "reaction_cycle": at_cycle,
            "expected_reaction": expected, "expected_reason": expected_reason,
            "as_documented": reaction == expected and observed_reason == expected_reason and (
                detected or (expected == "ignore" and fault.kind != "can_duplicate")),
            "recovered": bool(recovered), "stopped": stopped_ever, "finished": bool(finished),
            "rearmed_after_run": bool(rearmed) and not recs, "resume_cycle": resume_cycle,
            "resumes": len(recs), "max_error": max_error,
            "stop": (recs[0]["stop"] if recs else final_stop) or None}


def reaction_table_md() -> str:
    rows = ["| kind | injected where | detection | reaction | reason code | recovery |",
            "|---|---|---|---|---|---|"]
    for k, s in KINDS.items():
        rows.append(f"| `{k}` | {s.side} | {s.detection} | {s.reaction} | `{s.reason}` | "
                    f"{s.recovery} |")
    return "\n".join(rows)


def secure_file(path) -> None:
    """Logs / checkpoints: never world- or group-writable."""
    try:
        os.chmod(path, 0o640)
    except OSError:
        pass


def attach_emulator_faults(emu, ft, scenario_json: str) -> EmulatorFaults:
    """Install the emulator-side injector of a scenario (``--faults-json``) on ``emu`` / ``ft``."""
    sc = Scenario.from_json(scenario_json)
    inj = EmulatorFaults(sc.faults, sc.seed)
    emu.faults = inj
    if ft is not None:
        ft.faults = inj
    return inj
