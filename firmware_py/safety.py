"""The safety layer between the controller and the drivers.

Every cycle the executive asks it three things, in this order:

1. ``check_inputs``: is this cycle's sensor data fresh and plausible? Stale or missing samples
   (sequence number negative, or one already seen among the last ``SEQ_HISTORY`` samples, or
   older than ``max_sample_age`` when the encoder exposes a ``stamp``) make the cycle *hold*
   the last command without running the controller (the learned state is not fed stale data),
   for at most ``stale_hold`` consecutive cycles; then a safe stop. A NaN/Inf sample (invalid,
   not late) and joint position or velocity outside the limits are a safe stop at once. So is
   feedback that cannot be the arm's (from the data alone, so it holds on the robot): a fresh
   sample that jumped further than the speed limit allows (ENCODER_JUMP), a position change
   that does not match the reported velocity over successive cycles (ENCODER_INCONSISTENT: a
   replayed or re-ordered old sample), a joint whose position and velocity repeat bit for bit
   while it reports motion (ENCODER_FROZEN: a drive repeating its last TPDO set). Force data
   stale, NaN, frozen or flagged invalid by the sensor (status bits, magnitude bound:
   FORCE_INVALID) is held, degraded to position hold or stopped on. A transport error in the
   cycle's read (the encoder's ``bus_errors`` counter moved: a malformed or garbled frame, a
   wedged parser, a bus exception) is a safe stop at once (BUS_ERROR; the executive compares
   the counter each cycle, :func:`bus_error_source`): never silence, never acting on what the
   transport delivered around it. A connection that is gone (reset, closed) is the link lost:
   EMULATOR_LOST from the :class:`DriveMonitor`, in the same cycle.
2. ``check_nn``: for a controller with an on-line network (``controller.net``), are its
   output and weights finite and within ``nn_output_bound`` / ``nn_weight_bound``? If not, the
   executive drops to the scheme's base controller (PD or computed torque, built here in
   advance) for the rest of the run.
3. ``filter``: the command. Non-finite -> safe stop; a following error |q_ref - q| beyond
   ``following_error_max`` -> safe stop. Otherwise clamped to +-``tau_max`` and rate limited to
   ``tau_rate_max`` N m/s against the last command sent, like libfranka's ``limitRate``:
   tau = tau_prev + clip(tau - tau_prev, -r T, r T). This is before the drivers: the CAN
   codec's own int16 clipping is never relied on.

Safe stop = zero torque written, then the amplifier's brake request, through the drivers.

Every reaction has a :class:`Reason`, is counted per cycle in ``counts[reason]`` and posted as an
event into a preallocated queue (at the first cycle of an episode; the loop never logs). The
non-real-time side (telemetry thread, or the executive after the loop) drains the queue into
the ``firmware_py.safety`` logger with :meth:`SafetyLayer.log_events`. Each cycle's reactions
also form a bit set (``1 << reason``) recorded in the telemetry ``safety_flags`` column.

Limits in every run: :func:`robot_limits` is the one table of the arm's physical limits (joint
range, speed, the drives' max torque 0x6072 x rated torque 0x6076), :func:`run_safety` the one
function that turns it into the :class:`SafetyConfig` every ``nnctl simulate`` / ``hil`` /
``run`` uses (``SafetyConfig()`` itself stays the unlimited configuration of the offline thesis
reproductions).

Per cycle this allocates no Python object: the checks are compiled kernels over preallocated
arrays and all counters live in numpy arrays. The kernels' state is one float64 vector whose
named slots are generated from one table (:data:`STATE_LAYOUT`, built by :func:`_slot`).
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, fields, replace

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError
from firmware_py.limits import (FT_STATUS_INVALID, PLAUSIBILITY, PUMA560, RobotLimits,  # noqa: F401
                                robot_limits)
from firmware_py.rt.ring import RingBuffer

log = logging.getLogger("firmware_py.safety")


class Reason(enum.IntEnum):
    """Reason codes of the safety reactions (stable numbers: they are logged and recorded)."""

    NONE = 0
    NONFINITE_TORQUE = 1     # stop: the command is NaN/Inf
    TORQUE_LIMIT = 2         # clamp: |tau| > tau_max
    TORQUE_RATE = 3          # clamp: |d tau / dt| > tau_rate_max
    POSITION_LIMIT = 4       # stop: q outside [q_min, q_max]
    VELOCITY_LIMIT = 5       # stop: |qd| > qd_max
    SENSOR_STALE = 6         # hold, then stop: encoder sequence already seen / sample too old
    SENSOR_MISSING = 7       # hold, then stop: encoder has no sample (sequence < 0)
    SENSOR_NONFINITE = 8     # stop: q or qd NaN/Inf (invalid, not late)
    FORCE_STALE = 9          # hold, then stop: force-sensor sequence unchanged, < 0 or NaN
    NN_DIVERGED = 10         # fallback: network output/weights non-finite or beyond bounds
    DEADLINE_MISSED = 11     # count: cycles skipped by the overrun policy
    WATCHDOG_CYCLE = 12      # count (stop after watchdog_cycles): cycle over its budget
    WATCHDOG_TIMEOUT = 13    # stop: the loop stalled (watchdog thread)
    STOP_REQUESTED = 14      # stop: request_stop() from outside the loop
    ENCODER_JUMP = 15        # stop: fresh sample moved more than qd_max * elapsed + margin
    FORCE_FROZEN = 16        # hold / position hold, then stop: force values bit-identical for
    #                          force_frozen_frames reads while the frame counter advances
    DRIVE_FAULT = 17         # stop: a drive reports a fault (statusword fault bit, EMCY)
    EMULATOR_LOST = 18       # stop: the link is lost (drives / emulator stopped answering)
    POSITION_HOLD = 19       # degrade: force control dropped to position hold (bad force data)
    RESUMED = 20             # count: the loop resumed after a re-armed safe stop
    FOLLOWING_ERROR = 21     # stop: |q_ref - q| > following_error_max
    ENCODER_FROZEN = 22      # stop: a joint's (q, qd) bit-identical for encoder_frozen_frames
    #                          fresh reads while it reports |qd| >= encoder_frozen_speed
    ENCODER_INCONSISTENT = 23  # stop: position change does not match the reported velocity
    #                            (leaky sum of q_k - q_k-1 - T (qd_k + qd_k-1) / 2 beyond margin)
    FORCE_INVALID = 24       # hold / position hold, then stop: the F/T sensor flags its frame
    #                          (saturated, supply fault, overtemperature) or |F| / |M| too large
    BUS_ERROR = 25           # stop: the transport under the encoder failed in this cycle's read
    #                          (a malformed / garbled frame, a wedged parser, a bus exception;
    #                          a connection that is gone is EMULATOR_LOST: the link lost)


N_REASONS = len(Reason)
ACTIONS = {
    Reason.NONFINITE_TORQUE: "safe stop", Reason.TORQUE_LIMIT: "clamp",
    Reason.TORQUE_RATE: "rate limit", Reason.POSITION_LIMIT: "safe stop",
    Reason.VELOCITY_LIMIT: "safe stop", Reason.SENSOR_STALE: "hold last command",
    Reason.SENSOR_MISSING: "hold last command", Reason.SENSOR_NONFINITE: "safe stop",
    Reason.FORCE_STALE: "hold last command", Reason.NN_DIVERGED: "fall back to base controller",
    Reason.DEADLINE_MISSED: "skip ahead", Reason.WATCHDOG_CYCLE: "count",
    Reason.WATCHDOG_TIMEOUT: "safe stop", Reason.STOP_REQUESTED: "safe stop",
    Reason.ENCODER_JUMP: "safe stop", Reason.FORCE_FROZEN: "hold last command",
    Reason.DRIVE_FAULT: "safe stop", Reason.EMULATOR_LOST: "safe stop",
    Reason.POSITION_HOLD: "force control degraded to position hold",
    Reason.RESUMED: "re-armed, resumed (blend back onto the trajectory)",
    Reason.FOLLOWING_ERROR: "safe stop", Reason.ENCODER_FROZEN: "safe stop",
    Reason.ENCODER_INCONSISTENT: "safe stop", Reason.FORCE_INVALID: "hold last command",
    Reason.BUS_ERROR: "safe stop",
}

#: Safe stops the executive may recover from by itself (``SafetyConfig.resume``): the drives
#: are re-armed once the data is fresh again. Not here: a jumped, frozen or inconsistent encoder
#: (the feedback itself is in doubt: re-reference / inspect), a transport error (BUS_ERROR: what
#: the parser delivered around it is in doubt; reconnect and restart), a lost link, limits and the
#: following error (operator), a NaN command, the watchdog thread, an operator stop.
REARMABLE = frozenset({Reason.SENSOR_STALE, Reason.SENSOR_MISSING, Reason.SENSOR_NONFINITE,
                       Reason.FORCE_STALE, Reason.FORCE_FROZEN, Reason.DRIVE_FAULT,
                       Reason.WATCHDOG_CYCLE, Reason.FORCE_INVALID})

# Reason codes as plain ints for the kernels (numba types IntEnum members apart from ints;
# a test checks each against Reason)
_R_NONFINITE_TORQUE = int(Reason.NONFINITE_TORQUE)
_R_TORQUE_LIMIT = int(Reason.TORQUE_LIMIT)
_R_TORQUE_RATE = int(Reason.TORQUE_RATE)
_R_POSITION_LIMIT = int(Reason.POSITION_LIMIT)
_R_VELOCITY_LIMIT = int(Reason.VELOCITY_LIMIT)
_R_SENSOR_STALE = int(Reason.SENSOR_STALE)
_R_SENSOR_MISSING = int(Reason.SENSOR_MISSING)
_R_SENSOR_NONFINITE = int(Reason.SENSOR_NONFINITE)
_R_FORCE_STALE = int(Reason.FORCE_STALE)
_R_NN_DIVERGED = int(Reason.NN_DIVERGED)
_R_DEADLINE_MISSED = int(Reason.DEADLINE_MISSED)
_R_ENCODER_JUMP = int(Reason.ENCODER_JUMP)
_R_FORCE_FROZEN = int(Reason.FORCE_FROZEN)
_R_POSITION_HOLD = int(Reason.POSITION_HOLD)
_R_FOLLOWING_ERROR = int(Reason.FOLLOWING_ERROR)
_R_ENCODER_FROZEN = int(Reason.ENCODER_FROZEN)
_R_ENCODER_INCONSISTENT = int(Reason.ENCODER_INCONSISTENT)
_R_FORCE_INVALID = int(Reason.FORCE_INVALID)

# NN divergence kinds (event aux value)
NN_OK, NN_OUTPUT_NONFINITE, NN_OUTPUT_BOUND, NN_WEIGHTS_NONFINITE, NN_WEIGHT_BOUND = 0, 1, 2, 3, 4
_NN_KIND = {NN_OUTPUT_NONFINITE: "network output is NaN/Inf",
            NN_OUTPUT_BOUND: "network output beyond nn_output_bound",
            NN_WEIGHTS_NONFINITE: "network weights are NaN/Inf",
            NN_WEIGHT_BOUND: "weight norm beyond nn_weight_bound"}

# rows of the limit table (the kernels index them)
_QMIN, _QMAX, _QDMAX, _TAUMAX, _DTAUMAX = 0, 1, 2, 3, 4

#: encoder samples remembered for the "already seen" freshness test
SEQ_HISTORY = 8
#: fresh samples further apart than this many cycles restart the velocity-consistency sum
CONSISTENCY_MAX_GAP = 8
#: joints the kernel state has room for (every per-joint slot is this wide; a run uses the
#: first n: ``lim.shape[1]``); an arm with more is refused by name (:func:`check_joints`)
JOINTS_MAX = 16


def check_joints(n, field: str = "joints") -> int:
    """n as an int, or ConfigError(field) unless 1 <= n <= JOINTS_MAX."""
    if isinstance(n, bool) or int(n) != n or not 1 <= n <= JOINTS_MAX:
        raise ConfigError(field, n, f"an integer 1..{JOINTS_MAX} (joints the safety layer, "
                          "executive and telemetry are sized for)")
    return int(n)


def _vec3(name, v, lo_ok=None, n: int = 3):
    try:
        a = np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()
    except ValueError:
        raise ConfigError(name, v, f"one number or {n} (one per joint)") from None
    if np.isnan(a).any():
        raise ConfigError(name, v, "numbers (inf allowed: no limit)")
    if lo_ok is not None and (a <= lo_ok).any():
        raise ConfigError(name, v, f"values > {lo_ok}")
    return a




def _pos_or_inf(name, v, unit):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0:
        raise ConfigError(name, v, f"a number > 0 ({unit}; inf: no check)")


@dataclass(frozen=True)
class SafetyConfig:
    """Limits and reactions. Defaults: no limits, NaN guard, stale hold 3 cycles, NN guard off
    (the offline thesis reproductions want to see a diverging network, not mask it).
    :func:`run_safety` gives the defaults of every simulate / HIL / robot run,
    :meth:`deployment` the same for the PUMA 560 in real time."""

    q_min: tuple = (-math.inf,) * 3          # rad (one number broadcasts to every joint)
    q_max: tuple = (math.inf,) * 3           # rad
    qd_max: tuple = (math.inf,) * 3          # rad/s
    tau_max: tuple = (math.inf,) * 3         # N m
    tau_rate_max: tuple = (math.inf,) * 3    # N m/s
    stale_hold: int = 3                      # cycles a stale sample may be bridged
    max_sample_age: float | None = None      # s, if the encoder exposes ``stamp``
    nn_guard: bool = False
    nn_output_bound: float = math.inf        # max |phi_k|
    nn_weight_bound: float = math.inf        # max ||theta||_2
    watchdog_budget: float | None = None     # s of work per cycle (None: the period)
    watchdog_cycles: int | None = None       # consecutive over-budget cycles -> stop
    watchdog_timeout: float | None = None    # s without a cycle -> watchdog-thread stop
    encoder_jump_margin: float = 0.05        # rad beyond qd_max * elapsed (inf: no check)
    force_frozen_frames: int = 0             # identical force reads -> FORCE_FROZEN (0: off)
    force_hold_max: int = 200                # bad force cycles in position hold -> stop
    force_fresh_cycles: int = 10             # fresh force cycles to leave position hold
    resume: bool = False                     # re-arm and resume after a REARMABLE stop
    resume_fresh_cycles: int = 5             # fresh, valid samples before the re-arm
    resume_wait_cycles: int = 400            # give up (stay stopped) after this many
    resume_blend_s: float = 1.0              # s of quintic blend back onto the trajectory
    max_resumes: int = 3                     # per run
    following_error_max: tuple = (math.inf,) * 3   # rad, |q_ref - q| -> FOLLOWING_ERROR
    encoder_consistency_margin: float = math.inf   # rad -> ENCODER_INCONSISTENT (inf: off)
    encoder_consistency_window_s: float = 0.05     # s, time constant of the leaky sum
    encoder_frozen_frames: int = 0           # identical (q, qd) reads -> ENCODER_FROZEN (0: off)
    encoder_frozen_speed: float = 0.05       # rad/s: ... while the joint reports at least this
    force_max: float = math.inf              # N, per axis -> FORCE_INVALID
    moment_max: float = math.inf             # N m, per axis -> FORCE_INVALID
    force_status_mask: int = 0               # F/T status bits -> FORCE_INVALID (0: ignored)
    joints: int = 3                          # n: every joint vector has n entries

    def __post_init__(self):
        n = check_joints(self.joints)
        object.__setattr__(self, "joints", n)
        for name in ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max",
                     "following_error_max"):
            v = getattr(self, name)
            if n != 3 and isinstance(v, tuple) and len(v) == 3 and \
                    all(math.isinf(x) for x in v) and len(set(v)) == 1:
                v = v[0]                     # a 3-joint default "no limit": every joint
            object.__setattr__(self, name, tuple(float(x) for x in _vec3(name, v, n=n)))
        for name in ("qd_max", "tau_max", "tau_rate_max", "following_error_max"):
            if min(getattr(self, name)) <= 0:
                raise ConfigError(name, getattr(self, name), "values > 0 (inf: no limit)")
        if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max)):
            raise ConfigError("q_min", self.q_min, "below q_max joint by joint")
        if isinstance(self.stale_hold, bool) or int(self.stale_hold) != self.stale_hold \
                or self.stale_hold < 0:
            raise ConfigError("stale_hold", self.stale_hold, "an integer >= 0 (cycles)")
        for name in ("max_sample_age", "watchdog_budget", "watchdog_timeout"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(name, v, "a finite number > 0 (s) or None")
        if self.watchdog_cycles is not None and (int(self.watchdog_cycles) != self.watchdog_cycles
                                                 or self.watchdog_cycles < 1):
            raise ConfigError("watchdog_cycles", self.watchdog_cycles, "an integer >= 1 or None")
        for name in ("nn_output_bound", "nn_weight_bound"):
            v = getattr(self, name)
            if not (v > 0) or math.isnan(v):
                raise ConfigError(name, v, "a number > 0 (inf: no bound)")
        m = self.encoder_jump_margin
        if isinstance(m, bool) or not isinstance(m, (int, float)) or math.isnan(m) or m < 0:
            raise ConfigError("encoder_jump_margin", m, "a number >= 0 (rad; inf: no check)")
        for name, lo in (("force_frozen_frames", 0), ("force_hold_max", 0),
                         ("force_fresh_cycles", 1), ("resume_fresh_cycles", 1),
                         ("resume_wait_cycles", 1), ("max_resumes", 0),
                         ("encoder_frozen_frames", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(name, v, f"an integer >= {lo}")
        if self.encoder_frozen_frames == 1:
            raise ConfigError("encoder_frozen_frames", 1, "0 (off) or an integer >= 2")
        for name, unit in (("encoder_consistency_margin", "rad"), ("force_max", "N"),
                           ("moment_max", "N m")):
            _pos_or_inf(name, getattr(self, name), unit)
        for name in ("encoder_consistency_window_s", "encoder_frozen_speed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v)
                                                                             and v > 0):
                raise ConfigError(name, v, "a finite number > 0")
        s = self.force_status_mask
        if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= 0xFF:
            raise ConfigError("force_status_mask", s, "an integer 0..255 (F/T status bits)")
        if not isinstance(self.resume, bool):
            raise ConfigError("resume", self.resume, "true or false")
        b = self.resume_blend_s
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not (math.isfinite(b)
                                                                         and b >= 0):
            raise ConfigError("resume_blend_s", b, "a finite number >= 0 (s)")

    @staticmethod
    def deployment(**overrides) -> "SafetyConfig":
        """HIL / robot defaults for the 3-link PUMA-560-like arm (:data:`PUMA560`, real time):
        :func:`run_safety` with the wall-clock watchdog on. Overrides win."""
        return run_safety(PUMA560, realtime=True, **overrides)

    def with_(self, **changes) -> "SafetyConfig":
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def limited(self) -> bool:
        """Every joint has a finite range, speed, torque and following-error bound."""
        return all(math.isfinite(v) for name in ("q_min", "q_max", "qd_max", "tau_max",
                                                 "following_error_max")
                   for v in getattr(self, name))




def run_safety(limits: RobotLimits | None = None, *, realtime: bool = False,
               relaxed: bool = False, tau_max=None, **overrides) -> SafetyConfig:
    """The one source of the limits every run applies (``nnctl simulate``, ``hil``, ``run``).

    ``limits``: the arm's :class:`RobotLimits` (None: :data:`PUMA560`). ``realtime``: a wall
    clock drives the loop (watchdog: stop after 3 consecutive over-budget cycles and after 50 ms
    without a cycle); lockstep / offline runs keep only the per-cycle budget count. ``tau_max``:
    the drives' own max torque (0x6072 x 0x6076, N m per joint, e.g. read over SDO at boot):
    the smaller of it and the table's is used. ``relaxed`` (``--no-limits``): no joint, speed,
    following-error or plausibility limits (the thesis's unlimited simulation), but the torque
    is still clamped to ``tau_max`` when given (the codec's range is never relied on).
    ``overrides`` win (e.g. the deployment TOML's [limits])."""
    lim = limits or PUMA560
    n = len(lim.q_min)
    drive = None if tau_max is None else tuple(float(x) for x in _vec3("tau_max", tau_max, 0.0,
                                                                        n))
    if relaxed:
        base = {"joints": n} if drive is None else {"tau_max": drive, "joints": n}
    else:
        t = lim.tau_max if drive is None else tuple(min(a, b) for a, b in zip(lim.tau_max, drive))
        base = dict(PLAUSIBILITY, q_min=lim.q_min, q_max=lim.q_max, qd_max=lim.qd_max,
                    tau_max=t, tau_rate_max=lim.tau_rate_max,
                    following_error_max=lim.following_error_max, joints=n)
        if realtime:
            base.update(watchdog_cycles=3, watchdog_timeout=0.05)
    base.update(overrides)
    return SafetyConfig(**base)


def with_drive_limits(cfg: SafetyConfig, drives) -> SafetyConfig:
    """``cfg`` with ``tau_max`` lowered to what the drive set reports (``drives.max_torque``, N m
    per joint, from 0x6072 x 0x6076 read at boot) and, failing that, to its codec's range
    (int16 per mille of ``rated_torque``: 32.767 x rated), so the clamp is always before the
    codec. Drivers that report neither leave ``cfg`` as it is."""
    caps = []
    mt = getattr(drives, "max_torque", None)
    if mt is not None:
        caps.append([float(x) for x in mt])
    for rated in (getattr(getattr(drives, "calibration", None), "rated_torque", None),
                  getattr(drives, "rated_torque", None)):
        if rated is not None:
            caps.append([32767.0 * float(r) / 1000.0 for r in rated])
    n = cfg.joints
    caps = [c for c in caps if len(c) == n and all(math.isfinite(x) and x > 0 for x in c)]
    if not caps:
        return cfg
    cap = [min(c[j] for c in caps) for j in range(n)]
    t = tuple(min(a, b) for a, b in zip(cfg.tau_max, cap))
    return cfg if t == cfg.tau_max else cfg.with_(tau_max=t)



def _fin(v):
    return [None if math.isinf(x) else float(x) for x in v]


def limits_report(cfg: SafetyConfig, relaxed: bool = False, source: str = "robot") -> dict:
    """The ``limits`` JSON entry of a run: what was enforced (None: no limit)."""
    return {"relaxed": bool(relaxed), "source": source, "q_min": _fin(cfg.q_min),
            "q_max": _fin(cfg.q_max), "qd_max": _fin(cfg.qd_max), "tau_max": _fin(cfg.tau_max),
            "tau_rate_max": _fin(cfg.tau_rate_max),
            "following_error_max": _fin(cfg.following_error_max),
            "plausibility": bool(math.isfinite(cfg.encoder_consistency_margin)
                                 or cfg.encoder_frozen_frames > 0)}


def limits_line(cfg, relaxed: bool = False, source: str = "robot") -> str:
    """One line of text for a run's output (says so when a flag relaxed the limits); ``cfg``:
    a SafetyConfig or its :func:`limits_report`."""
    rep = cfg if isinstance(cfg, dict) else limits_report(cfg, relaxed, source)

    def j(v):
        return "[" + ", ".join("inf" if x is None else f"{x:g}" for x in v) + "]"
    t = f"tau_max {j(rep['tau_max'])} N m"
    if relaxed:
        clamp = (f"torque clamped before the drivers to {t}"
                 if any(x is not None for x in rep["tau_max"])
                 else "no torque limit (offline: no drive)")
        return (f"limits: RELAXED by --no-limits: no joint, speed, following-error or "
                f"plausibility limits; {clamp}")
    return (f"limits ({source}): q [{j(rep['q_min'])}, {j(rep['q_max'])}] rad, qd_max "
            f"{j(rep['qd_max'])} rad/s, {t}, following error {j(rep['following_error_max'])} "
            f"rad, plausibility checks {'on' if rep['plausibility'] else 'off'}")


def peak_line(peak: dict) -> str:
    """The peak commanded torque for a run's text output."""
    v = ", ".join(f"{x:.1f}" for x in peak["value"])
    m = ", ".join("inf" if x is None else f"{x:g}" for x in peak["max"])
    c = ", ".join(f"{x:.1f}" for x in peak["controller"])
    return f"peak torque: [{v}] N m sent (max [{m}]); controller asked [{c}]"

# -- kernel state: one table -------------------------------------------------------------------------
#: The kernels' state vector ``st`` (float64; integers up to 2^53 are exact), one row per slot:
#: (name, length, meaning). The offsets below are computed from it by :func:`_slot`, in order;
#: nothing else numbers the slots (:meth:`SafetyLayer.state` names them for a report).
STATE_LAYOUT: list = []


def _slot(name: str, n: int = 1, doc: str = "") -> int:
    """Append a slot of ``n`` floats to :data:`STATE_LAYOUT`; returns its offset."""
    off = sum(k for _, k, _ in STATE_LAYOUT)
    STATE_LAYOUT.append((name, n, doc))
    return off


_FLAGS = _slot("flags", 1, "reason bits raised this cycle")
_PREV = _slot("prev_flags", 1, "reason bits of the previous cycle (episode starts)")
_HOLD = _slot("hold", 1, "consecutive stale / missing encoder cycles")
_FHOLD = _slot("force_hold", 1, "consecutive bad force cycles")
_STALE_HOLD = _slot("stale_hold", 1, "config: cycles a stale sample may be bridged")
_STOP = _slot("stop", 1, "reason code of the safe stop (0: none)")
_LAST_SEQ = _slot("last_seq", 1, "encoder sequence of this cycle")
_LAST_FSEQ = _slot("last_fseq", 1, "force-sensor sequence of the previous cycle")
_MAX_AGE = _slot("max_age", 1, "config: max sample age, s (inf: unchecked)")
_SELF_POSTED = _slot("self_posted", 1, "reason bits whose event mark() already queued")
_TAU_PREV = _slot("tau_prev", JOINTS_MAX, "last command sent (rate-limit reference)")
_STOP_VALUE = _slot("stop_value", 1, "cycles / count behind the stop")
_ENC_HAVE = _slot("enc_have", 1, "an accepted encoder baseline exists")
_ENC_N = _slot("enc_n", 1, "cycles since the baseline sample (missed deadlines included)")
_MISSED_ACC = _slot("missed_acc", 1, "deadlines missed this cycle (mark_kernel adds them)")
_JUMP_MARGIN = _slot("jump_margin", 1, "config: encoder_jump_margin, rad")
_JUMP_RATE = _slot("jump_rate", JOINTS_MAX, "config: qd_max T per joint, rad per cycle")
_Q_LAST = _slot("q_last", JOINTS_MAX, "baseline q: the last accepted fresh sample")
_FFROZEN_N = _slot("force_frozen_n", 1, "config: force_frozen_frames")
_FSAME = _slot("force_same", 1, "force reads bit-identical to the previous one, in a row")
_W_LAST = _slot("w_last", 6, "previous wrench (frozen-force detector)")
_FDEG_ON = _slot("force_degrade_on", 1, "the controller can hold position without force data")
_FDEG = _slot("force_degraded", 1, "in position hold")
_FHOLD_MAX = _slot("force_hold_max", 1, "config: bad force cycles allowed in position hold")
_FFRESH = _slot("force_fresh", 1, "consecutive good force cycles")
_FFRESH_NEED = _slot("force_fresh_need", 1, "config: good force cycles to leave position hold")
_FCODE = _slot("force_code", 1, "reason of the last bad force cycle")
_JUMP_VALUE = _slot("jump_value", 1, "largest encoder jump seen, rad")
_JUMP_JOINT = _slot("jump_joint", 1, "joint of that jump")
_PERIOD = _slot("period", 1, "config: T, s")
_SEQ_HIST = _slot("seq_hist", SEQ_HISTORY, "encoder sequences seen (ring; -1: empty)")
_SEQ_HIST_I = _slot("seq_hist_i", 1, "next write index of seq_hist")
_QD_LAST = _slot("qd_last", JOINTS_MAX, "baseline qd")
_CONS_MARGIN = _slot("consistency_margin", 1, "config: encoder_consistency_margin, rad")
_CONS_LEAK = _slot("consistency_leak", 1, "config: exp(-T / encoder_consistency_window_s)")
_CONS_ACC = _slot("consistency_sum", JOINTS_MAX,
                  "leaky sum of q_k - q_k-1 - T (qd_k + qd_k-1)/2, rad")
_CONS_PEAK = _slot("consistency_peak", JOINTS_MAX, "largest |consistency_sum| seen, rad")
_ENC_SAME = _slot("enc_same", JOINTS_MAX,
                  "fresh reads of (q_j, qd_j) bit-identical in a row")
_EFROZEN_N = _slot("enc_frozen_n", 1, "config: encoder_frozen_frames (0: off)")
_EFROZEN_SPEED = _slot("enc_frozen_speed", 1, "config: encoder_frozen_speed, rad/s")
_EFROZEN_JOINT = _slot("enc_frozen_joint", 1, "first joint of an ENCODER_FROZEN stop")
_FE_MAX = _slot("following_error_max", JOINTS_MAX,
               "config: |q_ref - q| bound per joint, rad")
_FE_PEAK = _slot("following_error_peak", JOINTS_MAX, "largest |q_ref - q| seen, rad")
_DET_VALUE = _slot("detail_value", 1, "value behind a plausibility / following-error stop")
_DET_JOINT = _slot("detail_joint", 1, "joint of that stop")
_F_MAX = _slot("force_max", 1, "config: |F| bound per axis, N")
_M_MAX = _slot("moment_max", 1, "config: |M| bound per axis, N m")
_F_MASK = _slot("force_status_mask", 1, "config: F/T status bits that invalidate a frame")
_FSTATUS = _slot("force_status", 1, "status of the last invalid F/T frame")
_TAU_PEAK = _slot("tau_peak", JOINTS_MAX,
                  "largest |command sent| (after the filter), N m")
_RAW_PEAK = _slot("raw_peak", JOINTS_MAX,
                  "largest |controller output| (before the filter), N m")
_LAST_K = _slot("last_cycle", N_REASONS, "per reason: the last cycle it was raised (-1: never)")
_ST_SIZE = sum(k for _, k, _ in STATE_LAYOUT)
#: the per-joint slots (JOINTS_MAX wide; :meth:`SafetyLayer.state` shows the run's n)
JOINT_SLOTS = frozenset(name for name, k, _ in STATE_LAYOUT if k == JOINTS_MAX)

# check_inputs actions
RUN, HOLD, STOP, ENTER_POSITION_HOLD, LEAVE_POSITION_HOLD = 0, 1, 2, 3, 4


@jit
def _or_flags(st, bits):
    st[_FLAGS] = float(np.int64(st[_FLAGS]) | bits)


@jit
def _seen(st, seq):
    """The encoder sequence was already delivered among the last SEQ_HISTORY samples."""
    for i in range(SEQ_HISTORY):
        if st[_SEQ_HIST + i] == seq:
            return True
    return False


@jit
def _remember(st, seq):
    i = np.int64(st[_SEQ_HIST_I])
    st[_SEQ_HIST + i] = seq
    st[_SEQ_HIST_I] = float((i + 1) % SEQ_HISTORY)


@jit
def _motion_kernel(q, qd, st):
    """Velocity consistency and frozen-joint checks of a fresh, finite sample against the
    baseline (the previous accepted sample, st[_ENC_N] cycles ago); returns reason bits."""
    flags = 0
    n = st[_ENC_N]
    if n > CONSISTENCY_MAX_GAP:       # too long since the last fresh sample: restart
        for i in range(q.shape[0]):
            st[_CONS_ACC + i] = 0.0
            st[_ENC_SAME + i] = 0.0
        return 0
    leak = st[_CONS_LEAK] ** n
    h = 0.5 * n * st[_PERIOD]
    for i in range(q.shape[0]):
        r = (q[i] - st[_Q_LAST + i]) - h * (qd[i] + st[_QD_LAST + i])
        a = st[_CONS_ACC + i] * leak + r
        st[_CONS_ACC + i] = a
        a = abs(a)
        if a > st[_CONS_PEAK + i]:
            st[_CONS_PEAK + i] = a
        if a > st[_CONS_MARGIN]:
            flags |= 1 << _R_ENCODER_INCONSISTENT
            if a > st[_DET_VALUE]:
                st[_DET_VALUE] = a
                st[_DET_JOINT] = i
        if q[i] == st[_Q_LAST + i] and qd[i] == st[_QD_LAST + i]:
            st[_ENC_SAME + i] += 1.0
            if st[_EFROZEN_N] > 0.0 and st[_ENC_SAME + i] + 1.0 >= st[_EFROZEN_N] and \
                    abs(qd[i]) >= st[_EFROZEN_SPEED]:
                if not flags & (1 << _R_ENCODER_FROZEN):
                    st[_EFROZEN_JOINT] = i          # the first frozen joint
                flags |= 1 << _R_ENCODER_FROZEN
        else:
            st[_ENC_SAME + i] = 0.0
    return flags


@jit
def _encoder_kernel(q, qd, lim, st, seq, age):
    """Limits, freshness ("already seen", age) and plausibility of the encoder sample; returns
    the reason bits."""
    flags = 0
    bad_meas = False
    for i in range(q.shape[0]):
        a = q[i]
        b = qd[i]
        if not (math.isfinite(a) and math.isfinite(b)):
            bad_meas = True
        else:
            if a < lim[_QMIN, i] or a > lim[_QMAX, i]:
                flags |= 1 << _R_POSITION_LIMIT
            if abs(b) > lim[_QDMAX, i]:
                flags |= 1 << _R_VELOCITY_LIMIT
    if bad_meas:
        flags = 1 << _R_SENSOR_NONFINITE          # limits of a NaN sample mean nothing
    fresh = False
    if seq < 0:
        flags |= 1 << _R_SENSOR_MISSING
    elif _seen(st, seq):
        flags |= 1 << _R_SENSOR_STALE
    else:
        _remember(st, seq)
        if age > st[_MAX_AGE]:
            flags |= 1 << _R_SENSOR_STALE
        else:
            fresh = True
    st[_LAST_SEQ] = seq
    # encoder plausibility: a fresh sample may not move further than qd_max over the time
    # since the baseline sample (+ margin); a jump is not taken as the new baseline
    st[_ENC_N] += 1.0 + st[_MISSED_ACC]
    st[_MISSED_ACC] = 0.0
    if fresh and not bad_meas:
        jump = False
        if st[_ENC_HAVE] > 0.0:
            n = st[_ENC_N]
            for i in range(q.shape[0]):
                d = abs(q[i] - st[_Q_LAST + i])
                if d > st[_JUMP_RATE + i] * n + st[_JUMP_MARGIN]:
                    jump = True
                    if d > st[_JUMP_VALUE]:
                        st[_JUMP_VALUE] = d
                        st[_JUMP_JOINT] = i
        if jump:
            flags |= 1 << _R_ENCODER_JUMP
        else:
            if st[_ENC_HAVE] > 0.0:
                flags |= _motion_kernel(q, qd, st)
            for i in range(q.shape[0]):
                st[_Q_LAST + i] = q[i]
                st[_QD_LAST + i] = qd[i]
            st[_ENC_HAVE] = 1.0
            st[_ENC_N] = 0.0
    return flags


@jit
def _force_kernel(wrench, st, fseq, fstat):
    """0, or the reason of a bad force cycle: FORCE_STALE (sequence unchanged or < 0, NaN),
    FORCE_INVALID (status bits, magnitude bound), FORCE_FROZEN (values bit-identical while the
    counter advances)."""
    fcode = 0
    if fseq < 0 or fseq == st[_LAST_FSEQ]:
        fcode = _R_FORCE_STALE
    for i in range(wrench.shape[0]):
        if not math.isfinite(wrench[i]):
            fcode = _R_FORCE_STALE
    if fcode == 0:
        if np.int64(fstat) & np.int64(st[_F_MASK]):
            fcode = _R_FORCE_INVALID
            st[_FSTATUS] = fstat
        else:
            for i in range(wrench.shape[0]):
                if abs(wrench[i]) > (st[_F_MAX] if i < 3 else st[_M_MAX]):
                    fcode = _R_FORCE_INVALID
                    st[_FSTATUS] = -1.0 - i          # -1 - axis: the magnitude bound
    if fcode == 0 and st[_FFROZEN_N] > 0.0:     # counter advances: do the values?
        same = True
        for i in range(wrench.shape[0]):
            if wrench[i] != st[_W_LAST + i]:
                same = False
            st[_W_LAST + i] = wrench[i]
        st[_FSAME] = st[_FSAME] + 1.0 if same else 0.0
        if st[_FSAME] >= st[_FFROZEN_N]:
            fcode = _R_FORCE_FROZEN
    st[_LAST_FSEQ] = fseq
    return fcode


@jit
def check_inputs_kernel(q, qd, wrench, lim, st, seq, fseq, age, fstat):
    """0: run the controller, 1: hold the last command, 2: safe stop (st[_STOP] = reason),
    3: enter position hold, then run, 4: leave position hold, then run (force degrade, only
    with st[_FDEG_ON] set: the controller can hold position without the force sensor).

    seq: encoder sequence (< 0: no sample); fseq: force-sensor sequence, -2 if there is none;
    age: now - sample stamp in s, or -1 when unknown; fstat: the F/T frame's status bits."""
    flags = _encoder_kernel(q, qd, lim, st, seq, age)
    fcode = 0
    if fseq != -2:
        fcode = _force_kernel(wrench, st, fseq, fstat)
        if fcode:
            flags |= 1 << fcode
            st[_FHOLD] += 1.0
            st[_FCODE] = fcode
            st[_FFRESH] = 0.0
        else:
            st[_FHOLD] = 0.0
            st[_FFRESH] += 1.0
    _or_flags(st, flags)
    if flags & ((1 << _R_POSITION_LIMIT) | (1 << _R_VELOCITY_LIMIT)):
        st[_STOP] = _R_POSITION_LIMIT if flags & (1 << _R_POSITION_LIMIT) else _R_VELOCITY_LIMIT
        return STOP
    if flags & (1 << _R_SENSOR_NONFINITE):    # a NaN/Inf sample is invalid, not late: stop now
        st[_STOP] = _R_SENSOR_NONFINITE
        st[_STOP_VALUE] = 1.0
        return STOP
    if flags & (1 << _R_ENCODER_JUMP):
        st[_STOP] = _R_ENCODER_JUMP
        st[_STOP_VALUE] = st[_ENC_N]
        return STOP
    if flags & ((1 << _R_ENCODER_FROZEN) | (1 << _R_ENCODER_INCONSISTENT)):
        st[_STOP] = _R_ENCODER_FROZEN if flags & (1 << _R_ENCODER_FROZEN) \
            else _R_ENCODER_INCONSISTENT
        return STOP
    if flags & ((1 << _R_SENSOR_STALE) | (1 << _R_SENSOR_MISSING)):
        st[_HOLD] += 1.0
        if st[_HOLD] > st[_STALE_HOLD]:
            st[_STOP] = _R_SENSOR_MISSING if flags & (1 << _R_SENSOR_MISSING) else _R_SENSOR_STALE
            st[_STOP_VALUE] = st[_HOLD]
            return STOP
        return HOLD
    st[_HOLD] = 0.0
    return _force_action(st, fcode)


@jit
def _force_action(st, fcode):
    """What a cycle with fresh encoder data does about the force sensor."""
    if fcode:
        if st[_FDEG] > 0.0:                    # in position hold: bounded
            if st[_FHOLD] > st[_FHOLD_MAX]:
                st[_STOP] = st[_FCODE]
                st[_STOP_VALUE] = st[_FHOLD]
                return STOP
            _or_flags(st, 1 << _R_POSITION_HOLD)
            return RUN
        if st[_FHOLD] > st[_STALE_HOLD]:
            if st[_FDEG_ON] > 0.0:             # degrade instead of a stop
                st[_FDEG] = 1.0
                _or_flags(st, 1 << _R_POSITION_HOLD)
                return ENTER_POSITION_HOLD
            st[_STOP] = st[_FCODE]
            st[_STOP_VALUE] = st[_FHOLD]
            return STOP
        return HOLD
    if st[_FDEG] > 0.0:                        # in position hold, force fresh again
        if st[_FFRESH] >= st[_FFRESH_NEED]:
            st[_FDEG] = 0.0
            return LEAVE_POSITION_HOLD
        _or_flags(st, 1 << _R_POSITION_HOLD)
    return RUN


@jit
def filter_kernel(tau_raw, lim, st, tau_out, q, q_ref):
    """tau_out <- clamp(tau_raw, +-tau_max), then rate-limited against the last command
    (st[_TAU_PREV]); returns 1 (tau_out untouched, st[_STOP] = the reason) if tau_raw is not
    finite or a joint is further than following_error_max from its reference q_ref."""
    for i in range(tau_raw.shape[0]):
        if not math.isfinite(tau_raw[i]):
            _or_flags(st, 1 << _R_NONFINITE_TORQUE)
            st[_STOP] = _R_NONFINITE_TORQUE
            return 1
    fe = False
    for i in range(tau_raw.shape[0]):
        d = abs(q_ref[i] - q[i])
        if d > st[_FE_PEAK + i]:
            st[_FE_PEAK + i] = d
        if d > st[_FE_MAX + i]:
            fe = True
            if d > st[_DET_VALUE]:
                st[_DET_VALUE] = d
                st[_DET_JOINT] = i
    if fe:
        _or_flags(st, 1 << _R_FOLLOWING_ERROR)
        st[_STOP] = _R_FOLLOWING_ERROR
        return 1
    flags = 0
    for i in range(tau_raw.shape[0]):
        v = tau_raw[i]
        if abs(v) > st[_RAW_PEAK + i]:
            st[_RAW_PEAK + i] = abs(v)
        m = lim[_TAUMAX, i]
        if v > m:
            v = m
            flags |= 1 << _R_TORQUE_LIMIT
        elif v < -m:
            v = -m
            flags |= 1 << _R_TORQUE_LIMIT
        p = st[_TAU_PREV + i]
        r = lim[_DTAUMAX, i]
        d = v - p
        if d > r:
            v = p + r
            flags |= 1 << _R_TORQUE_RATE
        elif d < -r:
            v = p - r
            flags |= 1 << _R_TORQUE_RATE
        tau_out[i] = v
        if abs(v) > st[_TAU_PEAK + i]:
            st[_TAU_PEAK + i] = abs(v)
    _or_flags(st, flags)
    return 0


@jit
def sent_kernel(st, tau):
    """The command that went out: the rate limit's reference."""
    for i in range(tau.shape[0]):
        st[_TAU_PREV + i] = tau[i]


@jit
def nn_check(phi, theta, out_bound, w_bound):
    """0 ok, 1 output non-finite, 2 |phi_k| > out_bound, 3 weights non-finite,
    4 ||theta|| > w_bound."""
    for k in range(phi.shape[0]):
        v = np.float64(phi[k])
        if not math.isfinite(v):
            return 1
        if abs(v) > out_bound:
            return 2
    acc = 0.0
    for k in range(theta.shape[0]):
        v = np.float64(theta[k])
        if not math.isfinite(v):
            return 3
        acc += v * v
    if acc > w_bound * w_bound:
        return 4
    return 0


@jit
def mark_kernel(st, evbuf, evctr, k, code, value, aux):
    """Set reason ``code`` in this cycle's flags and queue its event (the reasons that carry
    a value: deadline misses, watchdog, NN divergence, stops)."""
    st[_FLAGS] = float(np.int64(st[_FLAGS]) | (1 << code))
    st[_SELF_POSTED] = float(np.int64(st[_SELF_POSTED]) | (1 << code))
    if code == _R_DEADLINE_MISSED:  # skipped cycles: the encoder-jump allowance grows with them
        st[_MISSED_ACC] += value
    _push_event(evbuf, evctr, k, code, value, aux)


@jit
def _push_event(evbuf, evctr, k, code, value, aux):
    cap = evbuf.shape[0]
    w = evctr[0]
    if w - evctr[1] >= cap:
        evctr[2] += 1
        return
    s = w % cap
    evbuf[s, 0] = k
    evbuf[s, 1] = code
    evbuf[s, 2] = value
    evbuf[s, 3] = aux
    evctr[0] = w + 1


@jit
def end_cycle_kernel(st, counts, evbuf, evctr, k):
    """counts[r] += 1 for every reason r raised this cycle; an event for each reason that was
    not raised the cycle before (episode start) unless mark_kernel already posted it. Returns
    this cycle's flags (float) and clears them."""
    flags = np.int64(st[_FLAGS])
    new = flags & ~np.int64(st[_PREV]) & ~np.int64(st[_SELF_POSTED])
    r = 0
    f = flags
    while f:
        if f & 1:
            counts[r] += 1
            st[_LAST_K + r] = k
            if (new >> r) & 1:
                _push_event(evbuf, evctr, k, r, 0.0, 0.0)
        f >>= 1
        r += 1
    st[_PREV] = st[_FLAGS]
    out = st[_FLAGS]
    st[_FLAGS] = 0.0
    st[_SELF_POSTED] = 0.0
    return out


# -- the layer -------------------------------------------------------------------------------------

def fallback_for(controller):
    """The base controller a neural scheme drops to (built now, before the loop): PD for the
    Ch. 5 schemes, computed torque for the model-based ones; None without a network."""
    from firmware_py.controllers.computed_torque import ComputedTorque
    from firmware_py.controllers.pd import PD

    if getattr(controller, "net", None) is None:
        return None
    base = getattr(getattr(controller, "spec", None), "base", None) or "pd"
    if getattr(controller.model, "n", 3) != 3 or hasattr(controller.model, "arm"):
        from firmware_py import controllers      # an n-joint chain model: its n-joint law

        return controllers.make("pd" if base == "pd" else "ct", controller.model,
                                controller.gains, controller.period)
    if base == "pd":
        return PD(controller.model, controller.gains, controller.period)
    return ComputedTorque(controller.model, controller.gains, controller.period,
                          ct_eval=getattr(controller, "ct_eval", "midpoint"))


class SafetyLayer:
    """Runtime state of the safety checks of one executive (all preallocated).

    Per cycle: ``check_inputs`` -> (controller) -> ``check_nn`` -> ``filter`` -> (write) ->
    ``sent`` -> ``end_cycle``. ``mark`` raises a reason with an event (used by the executive for
    deadline misses and the watchdog). Nothing here allocates per cycle.
    """

    EVENT_WIDTH = 4   # cycle, reason, value, aux

    def __init__(self, config: SafetyConfig | None = None, period: float = 0.005,
                 event_capacity: int = 1024):
        from firmware_py.rt.ringpush import storage

        self.config = cfg = config or SafetyConfig()
        self.period = float(period)
        self.joints = n = cfg.joints
        self.lim = np.zeros((5, n))
        self.lim[_QMIN], self.lim[_QMAX] = cfg.q_min, cfg.q_max
        self.lim[_QDMAX], self.lim[_TAUMAX] = cfg.qd_max, cfg.tau_max
        self.lim[_DTAUMAX] = np.asarray(cfg.tau_rate_max) * self.period
        self.counts = np.zeros(N_REASONS, np.int64)
        self.events = RingBuffer(event_capacity, self.EVENT_WIDTH, mode="spsc")
        self._evbuf, self._evctr = storage(self.events)
        self.st = np.zeros(_ST_SIZE)
        self.nn_out_bound = float(cfg.nn_output_bound)
        self.nn_w_bound = float(cfg.nn_weight_bound)
        self.fallback_reason: str | None = None
        self.position_hold_capable = False      # set by the executive (force degrade)
        self.reset()

    def reset(self) -> None:
        st, c = self.st, self.config
        st[:] = 0.0
        st[_STALE_HOLD] = c.stale_hold
        st[_LAST_SEQ] = st[_LAST_FSEQ] = -1.0
        st[_MAX_AGE] = math.inf if c.max_sample_age is None else c.max_sample_age
        st[_JUMP_MARGIN] = c.encoder_jump_margin
        n = self.joints
        st[_JUMP_RATE:_JUMP_RATE + n] = np.asarray(c.qd_max) * self.period
        st[_FFROZEN_N] = c.force_frozen_frames
        st[_FHOLD_MAX] = c.force_hold_max
        st[_FFRESH_NEED] = c.force_fresh_cycles
        st[_FDEG_ON] = 1.0 if self.position_hold_capable else 0.0
        st[_PERIOD] = self.period
        st[_SEQ_HIST:_SEQ_HIST + SEQ_HISTORY] = -1.0
        st[_LAST_K:_LAST_K + N_REASONS] = -1.0
        st[_CONS_MARGIN] = c.encoder_consistency_margin
        st[_CONS_LEAK] = math.exp(-self.period / c.encoder_consistency_window_s)
        st[_EFROZEN_N] = c.encoder_frozen_frames
        st[_EFROZEN_SPEED] = c.encoder_frozen_speed
        st[_FE_MAX:_FE_MAX + n] = c.following_error_max
        st[_F_MAX] = c.force_max
        st[_M_MAX] = c.moment_max
        st[_F_MASK] = c.force_status_mask
        self.counts[:] = 0
        self.events.clear()
        self.fallback_reason = None

    def apply_drive_limits(self, drives) -> bool:
        """Lower ``tau_max`` to what ``drives`` report (:func:`with_drive_limits`: the drives' own
        0x6072 x 0x6076, read at start-up, else the codec's range), in place: the executive's
        kernels keep pointing at :attr:`lim`. Call between runs (not per cycle). True if it
        lowered a limit."""
        cfg = with_drive_limits(self.config, drives)
        if cfg is self.config:
            return False
        self.config = cfg
        self.lim[_TAUMAX] = cfg.tau_max
        return True

    def set_position_hold_capable(self, on: bool) -> None:
        """The active controller can (or can no longer) hold position without the force
        sensor: bad force data then degrades to position hold instead of stopping."""
        self.position_hold_capable = bool(on)
        self.st[_FDEG_ON] = 1.0 if on else 0.0
        if not on:
            self.st[_FDEG] = 0.0

    @property
    def position_hold(self) -> bool:
        return self.st[_FDEG] > 0.0

    def clear_episode(self) -> None:
        """After a re-arm: forget the stop and the hold / degrade counters (counts, events,
        the encoder baseline and the rate limiter's reference stay)."""
        st = self.st
        for i in (_HOLD, _FHOLD, _STOP, _STOP_VALUE, _FDEG, _FFRESH, _JUMP_VALUE, _JUMP_JOINT,
                  _DET_VALUE, _DET_JOINT, _FSTATUS, _EFROZEN_JOINT):
            st[i] = 0.0

    # -- per cycle (allocation-free) -------------------------------------------------------------
    def check_inputs(self, k, seq, meas, age, fseq, fstat=0) -> int:
        """0: run the controller; 1: hold the last command; 2: safe stop (3 / 4: enter / leave
        position hold, then run). ``fstat``: the F/T frame's status bits."""
        return check_inputs_kernel(meas.q, meas.qd, meas.wrench, self.lim, self.st, seq, fseq,
                                   age, fstat)

    def check_nn(self, k, net) -> int:
        """0, or the divergence kind (then NN_DIVERGED is raised and posted)."""
        kind = nn_check(net.ws.phi, net.state.theta, self.nn_out_bound, self.nn_w_bound)
        if kind:
            mark_kernel(self.st, self._evbuf, self._evctr, k, _R_NN_DIVERGED, 0.0, kind)
        return kind

    def filter(self, tau_raw, tau_out, q, q_ref) -> bool:
        """tau_out <- the command to send; False if it must not be sent (NONFINITE_TORQUE,
        FOLLOWING_ERROR: ``q`` measured, ``q_ref`` this cycle's reference)."""
        return filter_kernel(tau_raw, self.lim, self.st, tau_out, q, q_ref) == 0

    def sent(self, tau) -> None:
        sent_kernel(self.st, tau)

    def mark(self, k, reason, value=0.0, aux=0.0) -> None:
        mark_kernel(self.st, self._evbuf, self._evctr, k, reason, value, aux)

    def end_cycle(self, k) -> float:
        """Count this cycle's reactions, post episode starts; returns the cycle's bit set."""
        return end_cycle_kernel(self.st, self.counts, self._evbuf, self._evctr, k)

    # -- non-real-time ---------------------------------------------------------------------------
    @property
    def stop_code(self) -> int:
        return int(self.st[_STOP])

    def stop_reason(self, meas=None) -> str:
        code = Reason(self.stop_code)
        c = self.config
        n = int(self.st[_STOP_VALUE])
        if code == Reason.NONFINITE_TORQUE:
            detail = "controller output is NaN/Inf"
        elif code == Reason.SENSOR_STALE:
            detail = (f"no new encoder sample for {n} cycles (sequence unchanged or already "
                      f"seen, or too old; stale_hold = {c.stale_hold}, last sequence "
                      f"{int(self.st[_LAST_SEQ])})")
        elif code == Reason.SENSOR_MISSING:
            detail = f"encoder reports no sample (sequence < 0) for {n} cycles"
        elif code == Reason.SENSOR_NONFINITE:
            detail = "encoder sample is NaN/Inf"
        elif code == Reason.FORCE_STALE:
            detail = (f"no valid force-sensor sample for {n} cycles (frame counter stopped, "
                      f"no sample or NaN/Inf)" + self._hold_note())
        elif code == Reason.FORCE_FROZEN:
            detail = (f"force values bit-identical for {int(self.st[_FSAME])} reads while the "
                      f"frame counter advances (force_frozen_frames = {c.force_frozen_frames})"
                      + self._hold_note())
        elif code == Reason.ENCODER_JUMP:
            j = int(self.st[_JUMP_JOINT])
            allow = self.st[_JUMP_RATE + j] * n + c.encoder_jump_margin
            detail = (f"joint {j + 1} moved {self.st[_JUMP_VALUE]:.4f} rad in {n} cycle(s), "
                      f"more than qd_max T n + margin = {allow:.4f} rad: re-reference the "
                      f"encoder")
        elif code in (Reason.ENCODER_FROZEN, Reason.ENCODER_INCONSISTENT,
                      Reason.FOLLOWING_ERROR, Reason.FORCE_INVALID):
            detail = self._plausibility_detail(code, meas)
        elif code == Reason.POSITION_LIMIT:
            q = "" if meas is None else f"q = {np.round(meas.q, 4).tolist()} "
            detail = f"{q}outside [{list(c.q_min)}, {list(c.q_max)}]"
        elif code == Reason.VELOCITY_LIMIT:
            qd = "" if meas is None else f"qd = {np.round(meas.qd, 4).tolist()} "
            detail = f"{qd}beyond +-{list(c.qd_max)}"
        else:
            detail = ACTIONS.get(code, "")
        return f"{code.name}: {detail}"

    def _plausibility_detail(self, code, meas) -> str:
        st, c = self.st, self.config
        j = int(st[_DET_JOINT])
        if code == Reason.ENCODER_FROZEN:
            j = int(st[_EFROZEN_JOINT])
            qd = "" if meas is None else f" (qd = {meas.qd[j]:.4f} rad/s)"
            return (f"joint {j + 1}: position and velocity bit-identical for "
                    f"{int(st[_ENC_SAME + j]) + 1} fresh samples while it reports motion{qd} "
                    f"(encoder_frozen_frames = {c.encoder_frozen_frames}, encoder_frozen_speed = "
                    f"{c.encoder_frozen_speed:g} rad/s): a drive repeating its last sample")
        if code == Reason.ENCODER_INCONSISTENT:
            return (f"joint {j + 1}: position change and reported velocity disagree by "
                    f"{st[_DET_VALUE]:.4f} rad (leaky sum over "
                    f"{c.encoder_consistency_window_s:g} s > encoder_consistency_margin = "
                    f"{c.encoder_consistency_margin:g} rad): a replayed or re-ordered sample")
        if code == Reason.FOLLOWING_ERROR:
            return (f"joint {j + 1} is {st[_DET_VALUE]:.4f} rad from its reference "
                    f"(following_error_max = {c.following_error_max[j]:g} rad)")
        n = int(st[_STOP_VALUE])
        s = int(st[_FSTATUS])
        if s >= 0:
            what = f"F/T frame status 0x{s:02X} (mask 0x{c.force_status_mask:02X}: " + \
                ", ".join(_FT_STATUS_NAMES[b] for b in sorted(_FT_STATUS_NAMES) if s & b) + ")"
        else:
            axis = -1 - s
            what = (f"|{_AXES[axis]}| beyond " + (f"force_max = {c.force_max:g} N" if axis < 3
                                                 else f"moment_max = {c.moment_max:g} N m"))
        return f"{what} for {n} cycles" + self._hold_note()

    def _hold_note(self) -> str:
        if self.position_hold_capable:
            return (f"; in position hold for longer than force_hold_max = "
                    f"{self.config.force_hold_max} cycles")
        return f" (stale_hold = {self.config.stale_hold})"

    def peak_torque(self) -> dict:
        """Largest |command| sent per joint (after the filter: what reached the drivers),
        the largest controller output, and the limit: the ``peak_torque`` JSON entry."""
        st, n = self.st, self.joints
        return {"value": [float(x) for x in st[_TAU_PEAK:_TAU_PEAK + n]],
                "controller": [float(x) for x in st[_RAW_PEAK:_RAW_PEAK + n]],
                "max": [None if math.isinf(x) else float(x) for x in self.config.tau_max]}

    def margins(self) -> dict:
        """How close the run came to the plausibility bounds (rad): largest following error
        and largest velocity-consistency sum per joint."""
        st, n = self.st, self.joints
        return {"following_error": [float(x) for x in st[_FE_PEAK:_FE_PEAK + n]],
                "consistency": [float(x) for x in st[_CONS_PEAK:_CONS_PEAK + n]]}

    def state(self) -> dict:
        """The kernel state by slot name (:data:`STATE_LAYOUT`), for a report or a debugger."""
        out, off = {}, 0
        for name, n, _ in STATE_LAYOUT:
            v = self.st[off:off + (self.joints if name in JOINT_SLOTS else n)]
            out[name] = float(v[0]) if n == 1 else [float(x) for x in v]
            off += n
        return out

    def summary(self) -> dict:
        st = self.st
        return {"counts": {r.name: int(self.counts[r]) for r in Reason if self.counts[r]},
                "last_cycle": {r.name: int(st[_LAST_K + int(r)]) for r in Reason
                               if self.counts[r]},
                "events_dropped": self.events.dropped,
                "fallback": self.fallback_reason,
                "peak_torque": self.peak_torque(),
                "margins": self.margins()}

    def log_events(self, buf: np.ndarray | None = None) -> int:
        """Drain queued events into the ``firmware_py.safety`` logger (non-real-time side).
        Returns how many were logged."""
        buf = buf if buf is not None else np.zeros((64, self.EVENT_WIDTH))
        total = 0
        while True:
            n = self.events.drain(buf)
            for row in buf[:n]:
                k, code, value, aux = int(row[0]), Reason(int(row[1])), float(row[2]), float(row[3])
                lvl = logging.ERROR if ACTIONS.get(code) == "safe stop" else logging.WARNING
                log.log(lvl, "%s", describe_event(k, code, value, aux))
            total += n
            if n < buf.shape[0]:
                return total


def describe_event(k, code, value, aux) -> str:
    code = Reason(int(code))
    act = ACTIONS.get(code, "")
    if value == -1.0:
        return f"cycle {k}: {code.name}: safe stop"
    if code == Reason.NN_DIVERGED:
        return f"cycle {k}: NN_DIVERGED ({_NN_KIND.get(int(aux), '?')}): {act}"
    if code == Reason.DEADLINE_MISSED:
        return (f"cycle {k}: DEADLINE_MISSED: overrun, the cycle took {aux:.0f} us; missed "
                f"{value:.0f} cycle(s), skipped ahead (no catch-up)")
    if code == Reason.WATCHDOG_CYCLE:
        return f"cycle {k}: WATCHDOG_CYCLE: cycle work took {value:.0f} us > budget {aux:.0f} us"
    if code == Reason.RESUMED:
        return (f"cycle {k}: RESUMED: drives re-armed after {value:.0f} cycle(s) stopped, "
                f"blending back onto the trajectory over {aux:.0f} cycles")
    return f"cycle {k}: {code.name}: {act}"


_AXES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
_FT_STATUS_NAMES = {0x01: "saturated", 0x02: "overtemperature", 0x04: "tare in progress",
                    0x08: "tare active", 0x10: "overrun", 0x20: "supply fault",
                    0x40: "command error", 0x80: "sync sample"}


def _int_source(obj, attr: str, inner: str):
    """The object behind ``obj`` (``obj`` itself or what wrappers keep as ``"inner"`` or
    the wrapper-specific name ``inner``, up to 8 deep) whose own ``attr`` is a plain int, or None."""
    s = obj
    for _ in range(8):
        d = getattr(s, "__dict__", None)
        if d is None:
            return None
        v = d.get(attr)
        if isinstance(v, int) and not isinstance(v, bool):
            return s
        s = d.get("inner", d.get(inner))
    return None


def force_status_source(sensor):
    """The driver object whose own ``status`` attribute is the F/T frame status behind
    ``sensor`` (through wrappers that keep the real sensor as ``inner`` or ``_sensor``), or None
    if it reports none. The executive reads ``.status`` of it each cycle (a plain attribute)."""
    return _int_source(sensor, "status", "_sensor")


def bus_error_source(encoder):
    """The driver object whose own ``bus_errors`` attribute (an int: transport errors so far,
    :attr:`drivers.base.Encoder.bus_errors`) counts the transport errors behind ``encoder``
    (through wrappers that keep the real driver as ``inner`` or ``_enc``), or None if it counts none (the
    memory drivers: no transport). The executive reads ``.bus_errors`` of it each cycle (a plain
    attribute, no allocation) and stops with BUS_ERROR when it moved."""
    return _int_source(encoder, "bus_errors", "_enc")


class DriveMonitor:
    """Per cycle: has the drive set reported a fault, or lost its link? Reads only what the
    driver keeps anyway (no allocation): ``fault`` (first fault text since enable(), None: all
    good: statusword fault bit, EMCY, left operation enabled) and ``stats.heartbeat_timeouts``
    (a drive stopped answering: the link is lost), and ``stats.link_lost`` where the driver
    counts it (the connection under the bus is gone: reset or closed). Returns 0, DRIVE_FAULT or
    EMULATOR_LOST. (Any other transport error is the executive's BUS_ERROR: Encoder.bus_errors.)"""

    def __init__(self, drives):
        self.drives = drives
        stats = getattr(drives, "stats", None)
        self._stats = stats if hasattr(stats, "heartbeat_timeouts") else None
        self._ll = hasattr(stats, "link_lost")
        self._hb0 = self._ll0 = 0
        self.rearmed()

    @staticmethod
    def for_amplifier(amp):
        """A monitor when the amplifier driver reports faults (``fault`` attribute), else None."""
        try:
            getattr(amp, "fault")
        except AttributeError:
            return None
        return DriveMonitor(amp)

    def rearmed(self) -> None:
        """Baseline after enable(): earlier heartbeat timeouts / bus errors are history."""
        self._hb0 = self._stats.heartbeat_timeouts if self._stats is not None else 0
        self._ll0 = self._stats.link_lost if self._ll else 0

    def _lost(self) -> bool:
        st = self._stats
        return st is not None and (st.heartbeat_timeouts != self._hb0
                                   or self._ll and st.link_lost != self._ll0)

    def poll(self) -> int:
        d = self.drives
        if self._lost():
            return 18
        if d.fault is not None:
            return 17
        return 0

    def detail(self) -> str:
        d = self.drives
        if self._lost():
            if self._ll and self._stats.link_lost != self._ll0:
                return f"link lost: {getattr(d, 'last_bus_error', None) or 'connection gone'}"
            return f"link lost: {d.fault or 'heartbeat timeout'}"
        return f"drive fault: {d.fault}"
