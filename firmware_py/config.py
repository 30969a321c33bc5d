"""One deployment configuration file (TOML), validated on load.

``load_config(path)`` / ``parse_config(text)`` return a :class:`DeploymentConfig` or raise
:class:`firmware_py.errors.ConfigError` naming the field (``section.key``), the value and what
is allowed. Never another exception: syntax errors, wrong types, out-of-range numbers, unknown
sections or keys, a file that is not UTF-8 all become a ConfigError (exit 2 in the CLI).

Stability: the NN learning rate ``nn.eta`` must be below the frozen-regressor bound of
:func:`firmware_py.stability.nn_update.output_layer_eta_max` (``2 (1 + alpha) / (n_H + 1)``)
and the force-law gain ``force.eta`` inside the exact stable region of
:func:`firmware_py.stability.impedance.require_impedance_eta` and inside that of the loop that
runs (:func:`firmware_py.stability.loop.require_loop_eta`: law, time-delay inner loop and the arm
with the configured payload at the control period; ``force.lam`` a whole multiple of it), unless
the section sets ``allow_unstable = true`` (then the verdict is kept in
``DeploymentConfig.warnings``).

Security defaults: ``drivers.can.host`` must be a loopback address unless
``security.allow_remote = true``; the calibration file is read as JSON (no pickle, no eval).

Schema (every key optional unless marked; see docs/reliability.md and examples/deploy.toml):

    [robot]       id* (str [A-Za-z0-9_.-]{1,64}), payload (kg, 0..50), friction ([visc, coul] >= 0),
                  uncertainty (bool), urdf (an existing .urdf: a serial arm of n joints, parsed
                  on load, a bad one refused with the URDF's named error; then controller.name
                  is an n-joint scheme, trajectory circle, kp/kd 1 or n numbers, node_ids /
                  [[drivers.can.nodes]] n, and [limits] joint vectors come from the URDF),
                  home (with urdf: n rad, the tip circle's centre pose), radius (m, 0..2)
    [controller]  name* (a scheme), trajectory, gains (preset) | kp + kd (1 or n numbers > 0),
                  rate_hz (1..10000), cycles (>= 1), sync_offset (0..0.1 s)
    [nn]          eta (0, 10], alpha [0, 1), n_hidden 1..256, allow_unstable
    [force]       m, b, ke, lam (> 0), eta (> 0), realisation, allow_unstable
    [limits]      q_min, q_max (3 rad), qd_max, tau_max, tau_rate_max, following_error_max
                  (3 > 0), stale_hold (>= 0), encoder_jump_margin (rad >= 0),
                  encoder_consistency_margin (rad > 0), encoder_frozen_frames (>= 0, 0: off),
                  force_frozen_frames (>= 0, 0: off), force_hold_max (>= 0), force_fresh_cycles
                  (>= 1), force_max (N), moment_max (N m): defaults firmware_py.safety.PUMA560
                  and PLAUSIBILITY
    [recovery]    resume (bool), fresh_cycles (>= 1), wait_cycles (>= 1), blend_s (>= 0),
                  max_resumes (>= 0): re-arm and resume after a re-armable safe stop
    [faults]      scenario (an existing fault scenario TOML), duration_s (soak, > 0), seed
    [drivers.can] interface (socketcand|slcan|virtual|socketcan), channel, host, port, bitrate,
                  node_ids (n distinct 1..127), attach (bool: nnctl hil attaches to the bus
                  instead of starting the emulator), sync_at (auto|read|write: the SYNC at
                  read, or right after the cycle's RPDOs; auto: write above 500 Hz),
                  nodes (the bus description, below)
    [[drivers.can.nodes]]  one table per joint (n, in joint order): node_id*, eds | dcf (path,
                  default our drive's EDS), rpdo / tpdo (lists of PDOs, each a list of objects
                  "0x6040" or "0x6040:0"; default RPDO1 = 0x6040 + 0x6071, TPDO1 = 0x6064 +
                  0x606C, TPDO2 = 0x6041 + 0x6077), mode ("cst" / 10), heartbeat_ms,
                  rpdo_timeout_ms, identity {device_type, vendor_id, product_code, revision}
                  (drivers/canopen_config.py; checked against the EDS on load). Bus load
                  (SYNC + every node's PDOs per cycle at controller.rate_hz, heartbeats):
                  refused over 100 % without stuff bits, a warning over 100 % worst case
    [drivers.ft]  enabled, port, baud, rate_hz
    [calibration] file (an existing JSON drive calibration, or the .toml of nnctl calibrate)
    [telemetry]   path (.csv|.mcap), decimation (>= 1), capacity (16..2^20 records), live_port
                  (0..65535: stream live to Foxglove on 127.0.0.1)
    [checkpoint]  path, period_s (> 0), keep (1..100), fallback_path (used when path fails)
    [security]    allow_remote (bool)
    [realtime]    priority (SCHED_FIFO 1..99, default 20), cpus (1-8 CPU numbers: the loop's
                  affinity, e.g. the isolated core)
"""
from __future__ import annotations

import ipaddress
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from types import MappingProxyType

from firmware_py import files
from firmware_py.errors import ConfigError

# ----------------------------------------------------------------------------- value checkers
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num(lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False, unit=""):
    lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
    allowed = f"a finite number in {lb}{lo:g}, {hi:g}{rb}" + (f" {unit}" if unit else "")

    def check(f, v):
        if not _is_num(v) or not math.isfinite(v):
            raise ConfigError(f, v, allowed)
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if not ok:
            raise ConfigError(f, v, allowed)
        return float(v)
    return check


def _int(lo, hi):
    allowed = f"an integer in [{lo}, {hi}]"

    def check(f, v):
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ConfigError(f, v, allowed)
        return int(v)
    return check


def _bool(f, v):
    if not isinstance(v, bool):
        raise ConfigError(f, v, "true or false")
    return v


def _str(pattern=None, allowed="a string"):
    def check(f, v):
        if not isinstance(v, str) or (pattern is not None and not pattern.match(v)):
            raise ConfigError(f, v, allowed)
        return v
    return check


def _choice(choices):
    choices = tuple(choices)

    def check(f, v):
        if not isinstance(v, str) or v not in choices:
            raise ConfigError(f, v, "one of " + ", ".join(choices))
        return v
    return check


_JOINT_COUNTS = tuple(range(1, 65))   # 1 value, or one a joint (the joint count is checked later)


def _vec(n_allowed, elem, what):
    def check(f, v):
        if not isinstance(v, list) or len(v) not in n_allowed:
            span = (f"{n_allowed[0]}..{n_allowed[-1]}" if len(n_allowed) > 3 else
                    " or ".join(map(str, n_allowed)))
            raise ConfigError(f, v, f"an array of {span} {what}")
        out = [elem(f"{f}[{i}]", x) for i, x in enumerate(v)]
        widen = 3 in n_allowed and n_allowed is not _JOINT_COUNTS
        return tuple(out * 3 if len(out) == 1 and widen else out)
    return check


def _path(suffixes=None, must_exist=False):
    """An input file (``must_exist``: a readable regular file within files.TEXT_CAP, opened
    without blocking) or an output path (files.check_output: not a directory / FIFO / device,
    writable, in an existing directory): refused at load, before any work starts."""
    def check(f, v):
        if not isinstance(v, str) or not v or "\x00" in v:
            raise ConfigError(f, v, "a file path")
        if suffixes and not v.lower().endswith(tuple(suffixes)):
            raise ConfigError(f, v, "a path ending in " + " or ".join(suffixes))
        if must_exist:
            files.check_input(v, f)
        else:
            files.check_output(v, f)
        return v
    return check


def _controllers():
    from firmware_py.controllers import CONTROLLERS
    from firmware_py.force import FORCE_CONTROLLERS
    return sorted(CONTROLLERS) + sorted(FORCE_CONTROLLERS)


def _trajectories():
    from firmware_py.trajectories import TRAJECTORIES
    return list(TRAJECTORIES)


def _presets():
    from firmware_py.controllers import GAIN_PRESETS
    return sorted(GAIN_PRESETS)


def _realisations():
    from firmware_py.stability.impedance import REALISATIONS
    return list(REALISATIONS)


def _bauds():
    from drivers.ft_protocol import BAUD_RATES
    return list(BAUD_RATES)


class _Lazy:
    """A checker whose choices are computed at first use (keeps the import light)."""

    def __init__(self, fn, wrap):
        self.fn, self.wrap, self._c = fn, wrap, None

    def __call__(self, f, v):
        if self._c is None:
            self._c = self.wrap(self.fn())
        return self._c(f, v)


def _baud_check(f, v):
    b = _bauds()
    if isinstance(v, bool) or not isinstance(v, int) or v not in b:
        raise ConfigError(f, v, "one of " + ", ".join(map(str, b)))
    return v


_pos = _num(0.0, math.inf, lo_open=True)
_nonneg = _num(0.0, math.inf)
_finite = _num()
from firmware_py.limits import PLAUSIBILITY as _PL  # noqa: E402  (the one table of defaults)
from firmware_py.limits import PUMA560 as _LIM  # noqa: E402

# section -> key -> (checker, default, required)
SCHEMA: dict = {
    "robot": {
        "id": (_str(_ID, "a robot id: 1-64 characters of A-Z a-z 0-9 _ . -"), None, True),
        "payload": (_num(0.0, 50.0, unit="kg"), 10.0, False),
        "friction": (_vec((2,), _nonneg, "numbers >= 0 (viscous, Coulomb)"), (5.0, 8.0), False),
        "uncertainty": (_bool, True, False),
        # a serial arm of the user's own: parsed and refused with a named error on load
        "urdf": (_path((".urdf",), must_exist=True), None, False),
        # with urdf: the tip circle's centre pose (n joint values, rad; default the middle of
        # the joint ranges) and radius (m), as nnctl simulate --urdf --home --radius
        "home": (_vec(_JOINT_COUNTS, _finite, "finite numbers (rad, one a joint)"), None, False),
        "radius": (_num(0.0, 2.0, lo_open=True, unit="m"), None, False),
    },
    "controller": {
        "name": (_Lazy(_controllers, _choice), None, True),
        "trajectory": (_Lazy(_trajectories, _choice), "circle", False),
        "gains": (_Lazy(_presets, _choice), None, False),
        "kp": (_vec(_JOINT_COUNTS, _num(0.0, 1e6, lo_open=True),
                    "numbers in (0, 1e6] (one, or one a joint)"), None, False),
        "kd": (_vec(_JOINT_COUNTS, _num(0.0, 1e5, lo_open=True),
                    "numbers in (0, 1e5] (one, or one a joint)"), None, False),
        "rate_hz": (_num(1.0, 10_000.0, unit="Hz"), 200.0, False),
        "cycles": (_int(1, 10**7), 2, False),
        # predict each sample this far ahead, to when its torque acts (docs/schemes.md,
        # "Actuation latency"); 0: off
        "sync_offset": (_num(0.0, 0.1, unit="s"), 0.0, False),
    },
    "nn": {
        "eta": (_num(0.0, 10.0, lo_open=True), None, False),
        "alpha": (_num(0.0, 1.0, hi_open=True), 0.9, False),
        "n_hidden": (_int(1, 256), 6, False),
        "allow_unstable": (_bool, False, False),
    },
    "force": {
        "m": (_pos, 1.0, False), "b": (_pos, 440.0, False), "ke": (_pos, 8.0e4, False),
        "lam": (_pos, 0.005, False), "eta": (_pos, None, False),
        "realisation": (_Lazy(_realisations, _choice), "sampled_impedance", False),
        "allow_unstable": (_bool, False, False),
    },
    # defaults: the robot's limits and the plausibility settings of firmware_py.safety (one table)
    "limits": {
        "q_min": (_vec((3,), _finite, "finite numbers (rad)"), _LIM.q_min, False),
        "q_max": (_vec((3,), _finite, "finite numbers (rad)"), _LIM.q_max, False),
        "qd_max": (_vec((1, 3), _num(0.0, 100.0, lo_open=True), "numbers in (0, 100] (rad/s)"),
                   _LIM.qd_max, False),
        "tau_max": (_vec((1, 3), _num(0.0, 1e5, lo_open=True), "numbers in (0, 1e5] (N m)"),
                    _LIM.tau_max, False),
        "tau_rate_max": (_vec((1, 3), _pos, "numbers > 0 (N m/s)"), _LIM.tau_rate_max, False),
        "following_error_max": (_vec((1, 3), _num(0.0, 10.0, lo_open=True),
                                     "numbers in (0, 10] (rad)"), _LIM.following_error_max, False),
        "stale_hold": (_int(0, 1000), _PL["stale_hold"], False),
        "encoder_jump_margin": (_num(0.0, 10.0, unit="rad"), _PL["encoder_jump_margin"], False),
        "encoder_consistency_margin": (_num(0.0, 10.0, lo_open=True, unit="rad"),
                                       _PL["encoder_consistency_margin"], False),
        "encoder_frozen_frames": (_int(0, 100_000), _PL["encoder_frozen_frames"], False),
        "force_frozen_frames": (_int(0, 100_000), _PL["force_frozen_frames"], False),
        "force_hold_max": (_int(0, 1_000_000), 200, False),
        "force_fresh_cycles": (_int(1, 100_000), 10, False),
        "force_max": (_num(0.0, 1e6, lo_open=True, unit="N"), _PL["force_max"], False),
        "moment_max": (_num(0.0, 1e5, lo_open=True, unit="N m"), _PL["moment_max"], False),
    },
    "recovery": {
        "resume": (_bool, True, False),
        "fresh_cycles": (_int(1, 100_000), 5, False),
        "wait_cycles": (_int(1, 10_000_000), 400, False),
        "blend_s": (_num(0.0, 60.0, unit="s"), 1.0, False),
        "max_resumes": (_int(0, 1000), 3, False),
    },
    "faults": {
        "scenario": (_path((".toml",), must_exist=True), None, False),
        "duration_s": (_num(0.0, 86_400.0, lo_open=True, unit="s"), None, False),
        "seed": (_int(0, 2**32 - 1), 0, False),
    },
    "drivers.can": {
        "interface": (_choice(("socketcand", "slcan", "virtual", "socketcan")), "socketcand", False),
        "channel": (_str(re.compile(r"^[^\x00]{1,256}$"), "a channel name or tty path"), "can0",
                    False),
        "host": (_str(re.compile(r"^[A-Za-z0-9.:\-]{1,253}$"), "a host name or IP address"),
                 "127.0.0.1", False),
        "port": (_int(1, 65535), 29536, False),
        "bitrate": (None, 1_000_000, False),   # set below
        "node_ids": (_vec(_JOINT_COUNTS[1:], _int(1, 127), "integers 1..127 (one a joint)"),
                     (1, 2, 3), False),
        "attach": (_bool, False, False),     # nnctl hil: attach to host:port / channel
        # when a cycle's SYNC goes out (drivers.can_drives.SYNC_AT); auto: by the rate
        # (drivers.canopen_config.default_sync_at)
        "sync_at": (_choice(("auto", "read", "write")), "auto", False),
        # socketcand: the token a server started with --token-file requires (else the
        # environment's NNCTL_SOCKETCAND_TOKEN, else none)
        "token_file": (_path(must_exist=True), None, False),
        "nodes": (None, None, False),        # the bus description: _nodes_check (needs the dir)
    },
    "drivers.ft": {
        "enabled": (_bool, False, False),
        "port": (_str(re.compile(r"^/[^\x00]{0,255}$"), "an absolute tty path"), None, False),
        "baud": (_baud_check, 921_600, False),
        "rate_hz": (_int(1, 10_000), 1000, False),
    },
    "calibration": {
        "file": (_path((".json", ".toml"), must_exist=True), None, False),
    },
    "telemetry": {
        "path": (_path((".csv", ".mcap")), None, False),
        "decimation": (_int(1, 10_000), 1, False),
        "capacity": (_int(16, 1 << 20), 8192, False),     # records (~330 B each): <= 350 MB
        # stream the records live to Foxglove on 127.0.0.1:PORT (0: any free port; extra live)
        "live_port": (_int(0, 65535), None, False),
    },
    "checkpoint": {
        "path": (_path((".npz",)), None, False),
        "period_s": (_num(0.0, 86_400.0, lo_open=True, unit="s"), 10.0, False),
        "keep": (_int(1, 100), 2, False),
        # where the shutdown checkpoint goes when path cannot be written (disk full, read-only);
        # default: nnctl-checkpoint-ROBOT.npz in the system's temp directory
        "fallback_path": (_path((".npz",)), None, False),
    },
    "security": {
        "allow_remote": (_bool, False, False),
    },
    "realtime": {       # nnctl run: the loop thread's scheduling (docs/deploy.md, real-time host)
        "priority": (_int(1, 99), 20, False),
        "cpus": (None, None, False),          # set below
    },
}


def _bitrate_check(f, v):
    from drivers.can_timing import check_bitrate

    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f, v, "an integer bit rate in bit/s")
    try:
        return check_bitrate(v)
    except ConfigError as exc:
        raise ConfigError(f, v, exc.allowed) from None


def _cpus_check(f, v):
    """1-8 distinct CPU numbers (no widening of one value to three, unlike the joint vectors)."""
    if not isinstance(v, list) or not 1 <= len(v) <= 8:
        raise ConfigError(f, v, "an array of 1 to 8 CPU numbers 0..1023")
    out = tuple(_int(0, 1023)(f"{f}[{i}]", x) for i, x in enumerate(v))
    if len(set(out)) != len(out):
        raise ConfigError(f, v, "distinct CPU numbers")
    return out


SCHEMA["drivers.can"]["bitrate"] = (_bitrate_check, 1_000_000, False)
SCHEMA["realtime"]["cpus"] = (_cpus_check, None, False)
REQUIRED_SECTIONS = ("robot", "controller")


# ----------------------------------------------------------------------------- the result
class Section:
    """Read-only attribute view of one validated section."""

    def __init__(self, name: str, values: dict, given: set):
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_values", MappingProxyType(dict(values)))
        object.__setattr__(self, "given", frozenset(given))

    def __getattr__(self, k):
        try:
            return self._values[k]
        except KeyError:
            raise AttributeError(f"{self._name}.{k}") from None

    def __setattr__(self, k, v):
        raise AttributeError("configuration sections are read-only")

    def as_dict(self) -> dict:
        return dict(self._values)


@dataclass(frozen=True)
class DeploymentConfig:
    sections: dict
    source: str = "<string>"
    warnings: tuple = field(default=())
    doc: dict = field(default_factory=dict, repr=False)   # the validated input, sections flat
    #: False only for a lockstep HIL run (hil_config): the emulated bus has no bit timing, so
    #: a bus load over 100 % is a warning there; every deployment (nnctl run) refuses it
    bus_timing: bool = True

    def override(self, updates: dict, source: str | None = None) -> "DeploymentConfig":
        """A new config: this one's input with ``updates`` ({section: {key: value}}) laid over
        it, validated again (so an override is checked exactly like the file)."""
        doc = {name: dict(body) for name, body in self.doc.items()}
        for name, body in updates.items():
            doc.setdefault(name, {}).update(body)
        return validate(doc, source or self.source, bus_timing=self.bus_timing)

    def __getattr__(self, k):
        s = self.__dict__.get("sections", {})
        key = k.replace("_", ".") if k.startswith("drivers_") else k
        if key in s:
            return s[key]
        raise AttributeError(k)

    def as_dict(self) -> dict:
        return {k: v.as_dict() for k, v in self.sections.items()}

    def safety_config(self):
        """The :class:`firmware_py.safety.SafetyConfig` of the deployment ([limits])."""
        from firmware_py.safety import SafetyConfig

        lim, rec = self.sections["limits"], self.sections["recovery"]
        keys = ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max", "following_error_max",
                "stale_hold", "encoder_jump_margin", "encoder_consistency_margin",
                "encoder_frozen_frames", "force_frozen_frames", "force_hold_max",
                "force_fresh_cycles", "force_max", "moment_max")
        if self.sections["robot"].urdf is not None:    # the URDF's joint limits (n joints)
            from firmware_py.limits import arm_limits
            from firmware_py.safety import run_safety

            kw = {k: getattr(lim, k) for k in keys[6:]}
            return run_safety(arm_limits(self.arm), realtime=True, **kw, resume=rec.resume,
                              resume_fresh_cycles=rec.fresh_cycles,
                              resume_wait_cycles=rec.wait_cycles, resume_blend_s=rec.blend_s,
                              max_resumes=rec.max_resumes)
        return SafetyConfig.deployment(**{k: getattr(lim, k) for k in keys},
                                       resume=rec.resume, resume_fresh_cycles=rec.fresh_cycles,
                                       resume_wait_cycles=rec.wait_cycles,
                                       resume_blend_s=rec.blend_s, max_resumes=rec.max_resumes)

    def hil_options(self) -> dict:
        """What ``nnctl hil --config`` takes from the file (CLI flags left at their defaults
        are replaced by these): run_hil keyword arguments plus ``faults`` / ``duration`` /
        ``seed`` of the [faults] section."""
        s = self.sections
        c, can, ft, tel, fa = (s["controller"], s["drivers.can"], s["drivers.ft"],
                               s["telemetry"], s["faults"])
        out = {"controller": c.name, "trajectory": c.trajectory, "cycles": c.cycles,
               "rate": c.rate_hz, "gains": self.gains(), "safety": self.safety_config(),
               "uncertainty": s["robot"].uncertainty, "bitrate": can.bitrate,
               "node_ids": self.node_ids(), "nodes": can.nodes,
               "ft": bool(ft.enabled), "ft_baud": ft.baud,
               "ft_port": ft.port, "telemetry_path": tel.path,
               "calibration": s["calibration"].file,
               "faults": fa.scenario, "duration": fa.duration_s, "seed": fa.seed}
        if can.interface in ("socketcand", "slcan", "virtual"):
            out["transport"] = can.interface
        else:
            raise ConfigError("drivers.can.interface", can.interface,
                              "socketcand, slcan or virtual for nnctl hil")
        if can.attach:          # the robot / a running `nnctl emulate`; else start the emulator
            if can.interface == "socketcand":
                out["channel"] = f"{can.host}:{can.port}"
            elif can.interface == "slcan":
                out["channel"] = can.channel
            else:
                raise ConfigError("drivers.can.attach", True, "false with interface = virtual")
        nn = s["nn"]
        if nn.eta is not None and _has_learning_rate(c.name):
            out["options"] = {"eta": nn.eta}
        return out

    @property
    def joints(self) -> int:
        """The arm's joint count: 3, or that of ``robot.urdf``."""
        return _joints(self.sections)

    @property
    def arm(self):
        """The :class:`firmware_py.model.urdf.Arm` of ``robot.urdf`` (None: the 3-link arm)."""
        path = self.sections["robot"].urdf
        if path is None:
            return None
        cache = self.__dict__.setdefault("_arm_cache", {})
        if path not in cache:
            from firmware_py.model import urdf

            cache[path] = urdf.from_file(path)
        return cache[path]

    def node_ids(self) -> tuple:
        """The drives' node ids in joint order: [[drivers.can.nodes]], else node_ids, else
        1..n (n the arm's joints)."""
        can = self.sections["drivers.can"]
        if can.nodes is not None:
            return tuple(n.node_id for n in can.nodes)
        if "node_ids" in can.given or self.sections["robot"].urdf is None:
            return tuple(can.node_ids)
        return tuple(range(1, self.joints + 1))

    def require_three_joints(self, what: str) -> None:
        """A ConfigError for an arm from a URDF where only the 3-link wiring exists."""
        if self.sections["robot"].urdf is not None:
            raise ConfigError("robot.urdf", self.sections["robot"].urdf,
                              f"unset for {what}: its wiring (executive, safety, telemetry, "
                              "drives) is sized for the 3-link arm; an arm from a URDF runs "
                              "in nnctl simulate --urdf")

    def gains(self):
        from firmware_py.controllers import Gains, gains_preset

        c = self.sections["controller"]
        if c.kp is not None:
            return Gains.of(list(c.kp), list(c.kd), self.joints)
        if c.gains is not None:
            return gains_preset(c.gains)
        return None


def _has_learning_rate(name: str) -> bool:
    """The scheme learns on line (an ``eta`` keyword): [nn] applies to it."""
    from firmware_py import controllers as ctl
    from firmware_py.model import RobotModel, nominal

    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset("ch4"), 0.005)
    return getattr(c, "net", None) is not None and hasattr(c, "eta")


# ----------------------------------------------------------------------------- loading
def load_config(path) -> DeploymentConfig:
    """Read and validate a deployment TOML file."""
    p = os.fspath(path) if isinstance(path, (str, os.PathLike)) else path
    if not isinstance(p, str):
        raise ConfigError("config", path, "a file path")
    text = files.read_text(p, "config", cap=files.TEXT_CAP, what="deployment config")
    return parse_config(text, source=p)


def parse_config(text: str, source: str = "<string>") -> DeploymentConfig:
    if not isinstance(text, str):
        raise ConfigError("config", type(text).__name__, "TOML text")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("config", source, f"valid TOML ({exc})") from None
    except (ValueError, TypeError, RecursionError) as exc:   # e.g. absurd nesting
        raise ConfigError("config", source, f"valid TOML ({exc.__class__.__name__})") from None
    return validate(doc, source)


def _flatten_sections(doc: dict) -> dict:
    out = {}
    for name, body in doc.items():
        if name == "drivers":
            if not isinstance(body, dict):
                raise ConfigError("drivers", body, "a table with [drivers.can] / [drivers.ft]")
            for sub, b2 in body.items():
                out[f"drivers.{sub}"] = b2
        else:
            out[name] = body
    return out


def validate(doc: dict, source: str = "<dict>", *, bus_timing: bool = True) -> DeploymentConfig:
    """The checked config of ``doc``. ``bus_timing=False`` (lockstep HIL only: simulated time,
    the emulated bus has no bit timing): a bus load over 100 % is a warning, not a refusal."""
    if not isinstance(doc, dict):
        raise ConfigError("config", doc, "a TOML table")
    flat = _flatten_sections(doc)
    for name, body in flat.items():
        if name not in SCHEMA:
            raise ConfigError(name, "(section)", "a known section: " + ", ".join(SCHEMA))
        if not isinstance(body, dict):
            raise ConfigError(name, body, "a table [" + name + "]")
    for name in REQUIRED_SECTIONS:
        if name not in flat:
            raise ConfigError(name, None, f"a [{name}] section (required)")
    sections = {}
    for name, keys in SCHEMA.items():
        body = flat.get(name, {})
        for k in body:
            if k not in keys:
                raise ConfigError(f"{name}.{k}", body[k], "a known key: " + ", ".join(keys))
        vals = {}
        for k, (check, default, required) in keys.items():
            f = f"{name}.{k}"
            if name == "drivers.can" and k == "nodes":
                vals[k] = _nodes_check(f, body[k], source) if k in body else None
            elif k in body:
                vals[k] = check(f, body[k])
            elif required:
                raise ConfigError(f, None, "a value (required)")
            else:
                vals[k] = default
        sections[name] = Section(name, vals, set(body))
    warnings = _cross_checks(sections, bool(bus_timing))
    return DeploymentConfig(sections=sections, source=source, warnings=tuple(warnings),
                            doc={name: dict(body) for name, body in flat.items()},
                            bus_timing=bool(bus_timing))


def _nodes_check(f, v, source: str):
    """[[drivers.can.nodes]]: three node tables, validated against their EDS (relative paths:
    from the working directory, else from the configuration file's directory)."""
    from drivers.canopen_config import node_spec

    if not isinstance(v, list) or not 1 <= len(v) <= 64:
        raise ConfigError(f, v if not isinstance(v, list) else f"{len(v)} tables",
                          "one [[drivers.can.nodes]] table a joint, in joint order")
    path = str(source).split(" (+ ", 1)[0]          # an override's source: "FILE (+ ...)"
    base = os.path.dirname(os.path.abspath(path)) if os.path.isfile(path) else None
    specs = tuple(node_spec(t, f"{f}[{i}]", base) for i, t in enumerate(v))
    ids = [n.node_id for n in specs]
    if len(set(ids)) != len(ids):
        raise ConfigError(f, ids, "different node ids")
    return specs


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _cross_checks(s: dict, bus_timing: bool = True) -> list:
    warnings = []
    c = s["controller"]
    if (c.kp is None) != (c.kd is None):
        raise ConfigError("controller.kd" if c.kd is None else "controller.kp", None,
                          "kp and kd given together")
    if c.kp is not None and c.gains is not None:
        raise ConfigError("controller.gains", c.gains, "either gains or kp/kd, not both")
    lim = s["limits"]
    for i, (lo, hi) in enumerate(zip(lim.q_min, lim.q_max)):
        if lo >= hi:
            raise ConfigError(f"limits.q_min[{i}]", lo, f"< limits.q_max[{i}] = {hi:g}")
    nn = s["nn"]
    if nn.eta is not None:
        from firmware_py.stability.nn_update import output_layer_eta_max

        bound = output_layer_eta_max(nn.n_hidden, nn.alpha)
        if nn.eta >= bound:
            msg = (f"0 < eta < {bound:.6g} (frozen-regressor bound 2 (1 + alpha) / (n_H + 1), "
                   f"n_H = {nn.n_hidden}, alpha = {nn.alpha:g}; allow_unstable = true to force)")
            if not nn.allow_unstable:
                raise ConfigError("nn.eta", nn.eta, msg)
            warnings.append(f"nn.eta = {nn.eta:g} forced outside {msg}")
    fo = s["force"]
    if fo.eta is not None:
        try:
            _force_gate(fo, c, s["robot"])
        except ConfigError as exc:
            if not fo.allow_unstable:
                raise ConfigError(f"force.{exc.field}", exc.value,
                                  f"{exc.allowed}; allow_unstable = true to force") from None
            warnings.append(f"force.{exc.field} = {exc.value!r} forced outside {exc.allowed}")
        except (ValueError, ArithmeticError) as exc:
            raise ConfigError("force", fo.as_dict(), f"parameters the stability analysis "
                              f"accepts ({exc.__class__.__name__})") from None
    can = s["drivers.can"]
    if can.interface == "socketcand" and not _is_loopback(can.host) and \
            not s["security"].allow_remote:
        raise ConfigError("drivers.can.host", can.host,
                          "a loopback address (127.0.0.0/8, ::1) unless security.allow_remote = true")
    n = _joints(s)
    if len(set(can.node_ids)) != len(can.node_ids):
        raise ConfigError("drivers.can.node_ids", list(can.node_ids), "different node ids")
    if "node_ids" in can.given and len(can.node_ids) != n:
        raise ConfigError("drivers.can.node_ids", list(can.node_ids), f"{n} node ids (one a "
                          "joint of the arm)")
    if can.nodes is not None and len(can.nodes) != n:
        raise ConfigError("drivers.can.nodes", f"{len(can.nodes)} tables",
                          f"{n} [[drivers.can.nodes]] tables (one a joint of the arm)")
    if can.nodes is not None and "node_ids" in can.given and \
            tuple(can.node_ids) != tuple(n.node_id for n in can.nodes):
        raise ConfigError("drivers.can.node_ids", list(can.node_ids),
                          "the node ids of [[drivers.can.nodes]] "
                          f"({[n.node_id for n in can.nodes]}), or leave node_ids out")
    warnings += _check_bus(s, n, bus_timing)
    ft = s["drivers.ft"]
    if ft.enabled:
        from drivers import ft_protocol as ftp

        try:
            ftp.check_stream_config(ft.rate_hz, ft.baud)
        except ConfigError as exc:
            raise ConfigError(f"drivers.ft.{exc.field.replace('-', '_')}", exc.value,
                              exc.allowed) from None
    ck = s["checkpoint"]
    if ck.fallback_path is not None and ck.path is not None and \
            os.path.abspath(ck.fallback_path) == os.path.abspath(ck.path):
        raise ConfigError("checkpoint.fallback_path", ck.fallback_path, "another path than "
                          "checkpoint.path")
    cal = s["calibration"]
    if cal.file is not None:
        _check_calibration(cal.file)
    return warnings


def _force_gate(fo, c, robot) -> None:
    """force.eta against the ideal sampled impedance loop (force.realisation) and against the
    loop that runs: law + time-delay inner loop + the arm with [robot] payload and friction
    (the nominal model in the controller) at the control period, along the 8.2.6 wall path
    (firmware_py.stability.loop). ConfigError naming the field otherwise."""
    from firmware_py.model import nominal, true_robot
    from firmware_py.stability.impedance import require_impedance_eta
    from firmware_py.force.tasks import default_contact_points
    from firmware_py.stability.loop import require_loop_eta

    require_impedance_eta(fo.m, fo.b, fo.ke, fo.lam, fo.eta, fo.realisation)
    visc, coul = robot.friction            # [robot] friction = [viscous, Coulomb]
    plant = true_robot(robot.payload, coulomb=coul, viscous=visc)
    require_loop_eta(fo.m, fo.b, fo.ke, fo.lam, fo.eta, 1.0 / c.rate_hz, nominal(), plant,
                     default_contact_points(), (1.0, 0.0, 0.0))


def _joints(s: dict) -> int:
    """The arm's joint count (3, or the URDF's); checks what must match it."""
    rob, c, lim = s["robot"], s["controller"], s["limits"]
    if rob.urdf is None:
        n = 3
        for k in ("home", "radius"):
            if k in rob.given:
                raise ConfigError(f"robot.{k}", getattr(rob, k), "unset without robot.urdf "
                                  "(the tip circle of an arm from a URDF)")
    else:
        from firmware_py.model import urdf

        try:
            n = urdf.from_file(rob.urdf).n
        except ConfigError as exc:     # the same named error, under the config's field
            err = type(exc).__new__(type(exc))
            ConfigError.__init__(err, "robot.urdf", rob.urdf,
                                 f"a serial arm ({exc.field}: {exc.value!r} -> {exc.allowed})")
            raise err from None
        from firmware_py.controllers.nlink import NAMES

        if c.name not in NAMES:
            raise ConfigError("controller.name", c.name, "one of " + ", ".join(NAMES)
                              + " (the schemes of an arm from a URDF)")
        if c.trajectory != "circle":
            raise ConfigError("controller.trajectory", c.trajectory,
                              "circle (the tip circle of an arm from a URDF)")
        if rob.home is not None and len(rob.home) != n:
            raise ConfigError("robot.home", list(rob.home), f"{n} joint values (rad)")
        for k in ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max"):
            if k in lim.given:
                raise ConfigError(f"limits.{k}", list(getattr(lim, k)), "unset with robot.urdf "
                                  "(the URDF's joint limits apply)")
    for k in ("kp", "kd"):
        v = getattr(c, k)
        if v is not None and len(v) not in (1, n):
            raise ConfigError(f"controller.{k}", list(v), f"1 or {n} numbers (one a joint)")
    return n


def _check_bus(s: dict, n: int, bus_timing: bool = True) -> list:
    """Bus load of the bus description (PDO mappings, node count, bit rate, control rate):
    refused over 100 % without stuff bits, a warning over 100 % with worst-case stuffing.
    ``bus_timing=False`` (lockstep HIL): the refusal becomes a warning that says so."""
    from drivers.canopen_config import bus_load, check_bus_load, default_nodes

    can, rate = s["drivers.can"], s["controller"].rate_hz
    if can.nodes is not None:
        specs = can.nodes
    else:
        specs = default_nodes(can.node_ids if "node_ids" in can.given else range(1, n + 1),
                              rate)
    if not bus_timing:
        r = bus_load(specs, rate, can.bitrate)
        if r["nominal_pct"] > 100.0:
            return [f"drivers.can: {r['nodes']} nodes at {rate:g} Hz need "
                    f"{r['nominal_pct']:.1f} % of {can.bitrate} bit/s without stuff bits: "
                    f"refused on a real bus (nnctl run, nnctl hil --clock realtime: at most "
                    f"{r['max_rate_hz']['nominal']:.0f} Hz, {r['max_rate_hz']['worst']:.0f} Hz "
                    f"with worst-case stuffing, or a second bus); lockstep HIL runs it in "
                    f"simulated time without bus timing"]
    r = check_bus_load(specs, rate, can.bitrate, "drivers.can")
    if r["worst_pct"] > 100.0:
        return [f"drivers.can: {r['nodes']} nodes at {rate:g} Hz use {r['nominal_pct']:.1f} % of "
                f"{can.bitrate} bit/s without stuff bits and up to {r['worst_pct']:.1f} % with "
                f"worst-case stuffing (a cycle of unlucky data overruns the period; "
                f"<= {r['max_rate_hz']['worst']:.0f} Hz never does)"]
    return []


def _check_calibration(path: str) -> None:
    import json

    if path.lower().endswith(".toml"):        # the file of nnctl calibrate (checksummed, versioned)
        from firmware_py.calibration_file import load

        try:
            load(path)
        except ConfigError as exc:
            raise ConfigError("calibration.file", path, exc.allowed) from None
        return

    from drivers.can_drives import DriveCalibration

    text = files.read_text(path, "calibration.file", what="JSON drive calibration")
    try:
        d = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ConfigError("calibration.file", path, f"a readable JSON file ({exc.__class__.__name__})") from None
    try:
        from firmware_py.calibration_file import check_drive_calibration

        check_drive_calibration(DriveCalibration.from_dict(d.get("drives", d) if isinstance(d, dict)
                                                           else d), path)
    except ConfigError as exc:
        raise ConfigError(f"calibration.{exc.field}", exc.value, exc.allowed) from None
    except (TypeError, KeyError, ValueError, AttributeError) as exc:
        raise ConfigError("calibration.file", path, f"a drive calibration "
                          f"(counts_per_rad, zero_offset_counts, rated_torque): {exc}") from None
