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
    needs: str = ""      # "ft", "nn", "process"


_RESUMED = ("re-armed (5 fresh samples, enable()) and resumed: controller re-initialised, "
            "NN weights kept, 1 s quintic blend back onto the trajectory")

KINDS: dict[str, Kind] = {
    "can_drop": Kind("emulator", "TPDO missing at the read deadline: sequence unchanged",
                     "hold", "SENSOR_STALE",
                     "next complete TPDO set: controller runs again (<= stale_hold cycles held); "
                     "longer: safe stop, " + _RESUMED, True,
                     {"rate": (1.0, 0.0, 1.0)}),
    "can_delay": Kind("emulator", "TPDOs arrive after the read deadline (tpdo_late), sequence "
                      "unchanged", "hold", "SENSOR_STALE", "as can_drop", True,
                      {"delay_cycles": (1, 1, 100)}),
    "can_duplicate": Kind("emulator", "second copy arrives after the cycle's set is complete: "
                          "counted as tpdo_late, never applied", "ignore", "NONE",
                          "nothing to recover", True),
    "can_reorder": Kind("emulator", "this cycle's TPDOs held back and sent after the next "
                        "cycle's: the late (older) set is discarded as tpdo_late",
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
    try:
        with open(path, "rb") as f:
            text = f.read(1 << 20).decode("utf-8")
        doc = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("faults", str(path), f"a readable UTF-8 file ({exc.__class__.__name__})") \
            from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("faults", str(path), f"valid TOML ({exc})") from None
    return parse_scenario(doc, period, str(path))


def random_scenario(seed: int, n_cycles: int, kinds=None, every: int = 400, start: int = 100,
                    duration=(1, 3)) -> Scenario:
    """Soak: one random fault every ``every`` cycles (kinds and durations drawn from ``seed``)."""
    rng = np.random.default_rng(seed)
    kinds = list(kinds or KINDS)
    faults = []
    k = start
    while k < n_cycles - every // 2:
        kind = kinds[int(rng.integers(len(kinds)))]
        dur = int(rng.integers(duration[0], duration[1] + 1))
        faults.append(Fault(kind, k, dur, {p: d for p, (d, _, _) in KINDS[kind].params.items()}))
        k += every
    return Scenario(faults, seed, f"random(seed={seed})")


# ===================================================================== emulator side
class EmulatorFaults:
    """Hooks called by the emulator (``Emulator.faults`` / ``FtSensorPty.faults``)."""

    def __init__(self, faults, seed: int = 0):
        self.faults = [f for f in faults if KINDS[f.kind].side == "emulator"]
        self.rng = np.random.default_rng(seed)
        self.cycle = -1                 # index of the current sample (-1: not started)
        self.injected = {i: 0 for i in range(len(self.faults))}
        self.pos_offset = [0, 0, 0]     # encoder counts added (encoder_jump)
        self._held: list = []           # (release cycle, arb_id, data) delayed frames
        self._bypass = False
        self._last_ft = None
        self._amp_done = set()
        self._tpdo_ids = None
        self._stuck = None              # counts held by ft_stuck
        self._tpdo_hist: dict = {}      # arb_id -> {cycle: data} of the TPDOs sent (replay)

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
        if self._tpdo_ids is None:
            from drivers import can_protocol as cp

            self._tpdo_ids = {cp.tpdo1_cob_id(n) for n in emu.node_ids}
        return arb_id in self._tpdo_ids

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
            self._held.append((self.cycle + int(f.params["delay_cycles"]), arb_id, bytes(data)))
            return True
        i, f = self._active("can_reorder")
        if i is not None:
            self.injected[i] += 1
            self._held.append((self.cycle + 1, arb_id, bytes(data)))
            return True
        i, f = self._active("can_duplicate")
        if i is not None:
            self.injected[i] += 1
            self._emit(emu, arb_id, data, now)
            self._emit(emu, arb_id, data, now)
            return True
        return self._frozen_or_replayed(emu, arb_id, data, now)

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
        for rel, a, d in self._held:
            if rel <= self.cycle:
                self._emit(emu, a, d, now)
            else:
                keep.append((rel, a, d))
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

    def read(self, q_out, qd_out) -> int:
        seq = self.inner.read(q_out, qd_out)
        k = self._k()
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
               "serial_truncate", "serial_disconnect", "serial_frozen", "ft_stuck")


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


def episode_report(fault: Fault, result: dict, injected: int, *, rearmed=None,
                   max_error=None, stale_hold: int = 2, frozen_frames: int = 10) -> dict:
    """One line of the --faults report from a run's result."""
    spec = KINDS[fault.kind]
    expected = expected_reaction(fault, stale_hold, frozen_frames)
    exs = ((result.get("loop") or {}).get("executive") or {})
    counts = exs.get("safety", {}).get("counts", {})
    recs = exs.get("recoveries") or (result.get("fault_run") or {}).get("recoveries") or []
    stop = result.get("safe_stop") or result.get("stopped_reason") or \
        (recs[0]["stop"] if recs else "")
    fallback = exs.get("safety", {}).get("fallback")
    late = (result.get("bus") or {}).get("tpdo_late", 0)
    observed_reason = "NONE"
    if stop:
        observed_reason = stop.split(":", 1)[0]
        reaction = "safe stop"
    elif fallback:
        reaction, observed_reason = "fallback", "NN_DIVERGED"
    elif counts.get(spec.reason):
        reaction, observed_reason = ({"WATCHDOG_CYCLE": "count"}.get(spec.reason, "hold"),
                                     spec.reason)
    elif counts.get("SENSOR_STALE") or counts.get("FORCE_STALE"):
        reaction = "hold"
        observed_reason = "SENSOR_STALE" if counts.get("SENSOR_STALE") else "FORCE_STALE"
    else:
        reaction = "ignore"
    if fault.kind == "can_duplicate":
        detected = late > 0
    else:
        detected = observed_reason != "NONE"
    resume_cycle = None
    if reaction == "safe stop":
        recovered = bool(rearmed) or bool(recs and recs[0].get("recovered"))
        if recs and recs[0].get("recovered"):
            resume_cycle = recs[0]["resume_cycle"]
    else:
        recovered = result.get("completed", True)
    expected_reason = spec.reason if expected != "ignore" else "NONE"
    return {"kind": fault.kind, "at": fault.at, "duration": fault.duration,
            "injected": int(injected), "detected": bool(detected), "reaction": reaction,
            "reason": observed_reason, "expected_reaction": expected,
            "expected_reason": expected_reason,
            "as_documented": reaction == expected and observed_reason == expected_reason,
            "recovered": bool(recovered), "resume_cycle": resume_cycle,
            "resumes": len(recs), "max_error": max_error, "stop": stop or None}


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


# ===================================================================== campaign
def _max_error(fr: dict, fault: Fault, T: float, settle: int = 20):
    t = fr.get("t")
    if t is None or len(t) == 0:
        return None
    k = np.rint(np.asarray(t) / T).astype(np.int64)
    sel = (k >= fault.at) & (k < fault.at + fault.duration + settle)
    if not sel.any():
        return None
    e = np.abs(np.asarray(fr["q"])[sel] - np.asarray(fr["q_d"])[sel])
    e = e[np.isfinite(e)]
    return float(e.max()) if e.size else None


def _csv_rows(path) -> int | None:
    try:
        with open(path, "rb") as f:
            return max(0, sum(1 for _ in f) - 1)
    except OSError:
        return None


def run_campaign(scenario: Scenario, *, controller: str, trajectory: str, cycles: int = 1,
                 rate: float = 200.0, transport: str = "virtual", clock: str = "lockstep",
                 seed: int = 0, telemetry_dir: str | None = None, gains=None,
                 episode_timeout: float = 120.0, progress=None, safety=None) -> dict:
    """One HIL run per fault (an episode: the drives are enabled afresh, the fault is
    injected at its cycle, the reaction observed, then re-armed if the table says so). Never
    raises for a fault's consequences: an exception is a crash, counted."""
    import tempfile

    from firmware_py.safety import SafetyConfig
    from hil.runner import run_hil

    if safety is None:
        safety = SafetyConfig.deployment()
    if clock == "lockstep":     # simulated time: no wall-clock watchdog thread
        safety = safety.with_(watchdog_timeout=None)
    T = 1.0 / rate
    out = {"faults": [], "telemetry_cycles_lost": 0, "crashes": 0, "hangs": 0,
           "controller": controller, "trajectory": trajectory, "transport": transport,
           "clock": clock, "rate_hz": rate, "source": scenario.source}
    tdir = telemetry_dir or tempfile.mkdtemp(prefix="nnctl-faults-")
    t0 = time.perf_counter()
    for i, fault in enumerate(scenario.faults):
        spec = KINDS[fault.kind]
        ctrl = controller
        if spec.needs == "nn" and controller in ("pd", "ct", "tdc", "craig"):
            ctrl = "rct2"       # rct1 trips VELOCITY_LIMIT at start under the deployment limits
            if clock == "realtime":
                # RCT's zero-weight start transient has no margin for the ~0.8 ms actuation
                # latency of the real-time clock (docs/schemes.md, "Actuation latency"): under
                # the deployment limits it trips VELOCITY_LIMIT before the fault; nn-fb (NN on
                # top of computed torque) is insensitive to 1 ms of latency
                ctrl = "nn-fb"
        tr = transport
        if spec.needs == "process" and tr == "virtual":
            tr = "socketcand"
        tel_path = os.path.join(tdir, f"episode-{i:03d}-{fault.kind}.csv")
        t_ep = time.perf_counter()
        line = None
        try:
            r = run_hil(ctrl, trajectory, cycles=cycles, rate=rate, transport=tr, clock=clock,
                        seed=seed + i, ft=spec.needs == "ft", faults=Scenario([fault],
                                                                              scenario.seed + i),
                        safety=safety, telemetry_path=tel_path, gains=gains,
                        read_timeout=0.05 if clock == "lockstep" else None)
            fr = r.get("fault_run", {})
            emu = fr.get("emulator") or {}
            inj = (emu.get("injected") or [0])[0] if spec.side == "emulator" else \
                (fr.get("master_injected") or [0])[0]
            r["completed"] = r.get("safe_stop") is None and r.get("stopped_reason") is None
            line = episode_report(fault, r, inj, rearmed=fr.get("rearmed"),
                                  max_error=_max_error(fr, fault, T), stale_hold=safety.stale_hold,
                                  frozen_frames=safety.force_frozen_frames)
            line["completed"] = bool(r["completed"])
            rows = _csv_rows(tel_path)
            tel = fr.get("telemetry") or {}
            ran = int(fr.get("cycles_run", 0))
            lost = int(tel.get("dropped", 0)) + (max(0, ran - rows) if rows is not None else ran)
            line["telemetry_rows"] = rows
            line["cycles_run"] = ran
            line["telemetry_cycles_lost"] = lost
            out["telemetry_cycles_lost"] += lost
            if fault.kind == "emulator_kill":
                line["recovered"] = False
        except Exception as exc:  # noqa: BLE001 - counted: a crash of the fault run
            out["crashes"] += 1
            line = {"kind": fault.kind, "at": fault.at, "duration": fault.duration,
                    "injected": None, "detected": False, "reaction": "crash",
                    "reason": type(exc).__name__, "recovered": False, "max_error": None,
                    "error": f"{type(exc).__name__}: {exc}"}
        wall = time.perf_counter() - t_ep
        line["wall_s"] = round(wall, 3)
        if wall > episode_timeout:
            out["hangs"] += 1
        secure_file(tel_path)
        out["faults"].append(line)
        if progress is not None:
            progress(line)
    out["wall_s"] = time.perf_counter() - t0
    out["all_detected"] = all(f["detected"] for f in out["faults"])
    out["all_as_documented"] = all(f.get("as_documented") for f in out["faults"])
    return out


def summarise(lines: list) -> list:
    """Per fault kind: episodes, injected, detected, reactions seen, recovered, max error."""
    out = {}
    for ln in lines:
        d = out.setdefault(ln["kind"], {"kind": ln["kind"], "episodes": 0, "injected": 0,
                                        "detected": 0, "reaction": {}, "reason": {},
                                        "recovered": 0, "as_documented": 0, "max_error": None})
        d["episodes"] += 1
        d["injected"] += int(ln.get("injected") or 0)
        d["detected"] += int(bool(ln.get("detected")))
        d["recovered"] += int(bool(ln.get("recovered")))
        d["as_documented"] += int(bool(ln.get("as_documented")))
        for key in ("reaction", "reason"):
            d[key][ln.get(key)] = d[key].get(ln.get(key), 0) + 1
        e = ln.get("max_error")
        if e is not None:
            d["max_error"] = e if d["max_error"] is None else max(d["max_error"], e)
    return list(out.values())


def run_soak(duration_s: float, *, seed: int = 0, kinds=None, progress=None, **kw) -> dict:
    """Random faults for ``duration_s`` of wall time: one episode per fault (random kind,
    random start cycle 40..200, random duration 1..4 cycles; ft_stuck 20..60, it is seen only
    after force_frozen_frames repeats), aggregated per kind."""
    rng = np.random.default_rng(seed)
    kinds = list(kinds or KINDS)
    t_end = time.perf_counter() + duration_s
    lines = []
    total = {"telemetry_cycles_lost": 0, "crashes": 0, "hangs": 0}
    n = 0
    while time.perf_counter() < t_end:
        kind = kinds[int(rng.integers(len(kinds)))]
        spec = KINDS[kind]
        dur = 1000 if kind == "nn_divergence" else int(rng.integers(20, 61)) \
            if kind == "ft_stuck" else int(rng.integers(1, 5))
        f = Fault(kind, int(rng.integers(40, 200)), dur,
                  {p: d for p, (d, _, _) in spec.params.items()})
        r = run_campaign(Scenario([f], seed + n, f"soak(seed={seed})"), seed=seed + n,
                         progress=progress, **kw)
        lines += r["faults"]
        for k in total:
            total[k] += r[k]
        n += 1
    kinds_summary = summarise(lines)
    return {"faults": kinds_summary, "episodes": lines, **total,
            "all_detected": all(ln["detected"] for ln in lines),
            "all_as_documented": all(ln.get("as_documented") for ln in lines),
            "duration_s": duration_s, "seed": seed}
