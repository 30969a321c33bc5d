"""The safety layer between the controller and the drivers.

Every cycle the executive asks it three things, in this order:

1. ``check_inputs``: is this cycle's sensor data fresh and sane? Stale or missing samples
   (sequence number unchanged or negative, or older than ``max_sample_age`` when the encoder
   exposes a ``stamp``) make the cycle *hold* the last command without running the controller
   (the learned state is not fed stale data), for at most ``stale_hold`` consecutive cycles;
   then a safe stop. A NaN/Inf sample (invalid, not late) and joint position or velocity
   outside the limits are a safe stop at once.
2. ``check_nn``: for a controller with an on-line network (``controller.net``), are its
   output and weights finite and within ``nn_output_bound`` / ``nn_weight_bound``? If not, the
   executive drops to the scheme's base controller (PD or computed torque, built here in
   advance) for the rest of the run.
3. ``filter``: the command. Non-finite -> safe stop. Otherwise clamped to +-``tau_max`` and
   rate limited to ``tau_rate_max`` N m/s against the last command sent, like libfranka's
   ``limitRate``: tau = tau_prev + clip(tau - tau_prev, -r T, r T).

Safe stop = zero torque written, then the amplifier's brake request, through the drivers.

Every reaction has a :class:`Reason`, is counted per cycle in ``counts[reason]`` and posted as an
event into a preallocated queue (at the first cycle of an episode; the loop never logs). The
non-real-time side (telemetry thread, or the executive after the loop) drains the queue into
the ``firmware_py.safety`` logger with :meth:`SafetyLayer.log_events`. Each cycle's reactions
also form a bit set (``1 << reason``) recorded in the telemetry ``safety_flags`` column.

Per cycle this allocates no Python object: the checks are compiled kernels over preallocated
arrays and all counters live in numpy arrays.
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, fields, replace

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError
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
    SENSOR_STALE = 6         # hold, then stop: encoder sequence unchanged / sample too old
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
}

#: Safe stops the executive may recover from by itself (``SafetyConfig.resume``): the drives
#: are re-armed once the data is fresh again. Not here: a jumped encoder (must be
#: re-referenced), a lost link, limits (operator), a NaN command, the watchdog thread, an
#: operator stop.
REARMABLE = frozenset({Reason.SENSOR_STALE, Reason.SENSOR_MISSING, Reason.SENSOR_NONFINITE,
                       Reason.FORCE_STALE, Reason.FORCE_FROZEN, Reason.DRIVE_FAULT,
                       Reason.WATCHDOG_CYCLE})

# NN divergence kinds (event aux value)
NN_OK, NN_OUTPUT_NONFINITE, NN_OUTPUT_BOUND, NN_WEIGHTS_NONFINITE, NN_WEIGHT_BOUND = 0, 1, 2, 3, 4
_NN_KIND = {NN_OUTPUT_NONFINITE: "network output is NaN/Inf",
            NN_OUTPUT_BOUND: "network output beyond nn_output_bound",
            NN_WEIGHTS_NONFINITE: "network weights are NaN/Inf",
            NN_WEIGHT_BOUND: "weight norm beyond nn_weight_bound"}

# rows of the limit table (the kernels index them; keep in this file, see _jit's cache note)
_QMIN, _QMAX, _QDMAX, _TAUMAX, _DTAUMAX = 0, 1, 2, 3, 4


def _vec3(name, v, lo_ok=None):
    a = np.broadcast_to(np.asarray(v, dtype=float), (3,)).copy()
    if np.isnan(a).any():
        raise ConfigError(name, v, "numbers (inf allowed: no limit)")
    if lo_ok is not None and (a <= lo_ok).any():
        raise ConfigError(name, v, f"values > {lo_ok}")
    return a


@dataclass(frozen=True)
class SafetyConfig:
    """Limits and reactions. Defaults (simulation): no limits, NaN guard, stale hold 3 cycles,
    NN guard off (an offline reproduction wants to see a diverging network, not mask it).
    :meth:`deployment` gives the HIL/robot defaults."""

    q_min: tuple = (-math.inf,) * 3          # rad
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

    def __post_init__(self):
        for name in ("q_min", "q_max", "qd_max", "tau_max", "tau_rate_max"):
            object.__setattr__(self, name, tuple(float(x) for x in _vec3(name, getattr(self, name))))
        for name in ("qd_max", "tau_max", "tau_rate_max"):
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
                         ("resume_wait_cycles", 1), ("max_resumes", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(name, v, f"an integer >= {lo}")
        if not isinstance(self.resume, bool):
            raise ConfigError("resume", self.resume, "true or false")
        b = self.resume_blend_s
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not (math.isfinite(b)
                                                                         and b >= 0):
            raise ConfigError("resume_blend_s", b, "a finite number >= 0 (s)")

    @staticmethod
    def deployment(**overrides) -> "SafetyConfig":
        """HIL / robot defaults for the 3-link PUMA-560-like arm (our joint convention,
        docs/model.md): the thesis trajectories' envelope with margin, 4 rad/s, 600 N m (the
        10 kg payload needs ~540 N m on joint 2 in the rectangular steps), 1e5 N m/s (500 N m
        per cycle at 200 Hz: 1e4 rate-limits the high-gain Ch. 5 loops into a VELOCITY_LIMIT
        stop), stale samples bridged
        for 2 cycles, the NN guard on (|phi| <= 1e3, ||w|| <= 1e3), a watchdog stop after 3
        consecutive over-budget cycles and after 50 ms without a cycle; encoder jumps beyond
        qd_max * elapsed + 0.05 rad stop; 10 bit-identical force reads are a frozen sensor (a
        real sensor's noise never repeats exactly); re-arm and resume after a REARMABLE stop
        (5 fresh samples, then a 1 s blend back onto the trajectory, at most 3 per run)."""
        base = dict(q_min=(-2.8, -1.0, -3.0), q_max=(2.8, 2.5, 0.5), qd_max=(4.0,) * 3,
                    tau_max=(600.0,) * 3, tau_rate_max=(1e5,) * 3, stale_hold=2,
                    nn_guard=True, nn_output_bound=1e3, nn_weight_bound=1e3,
                    watchdog_cycles=3, watchdog_timeout=0.05, force_frozen_frames=10,
                    resume=True)
        base.update(overrides)
        return SafetyConfig(**base)

    def with_(self, **changes) -> "SafetyConfig":
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# -- kernels ---------------------------------------------------------------------------------------
# State vector ``st`` (float64; integers up to 2^53 are exact) shared by the kernels:
_FLAGS, _PREV, _HOLD, _FHOLD, _STALE_HOLD, _STOP, _LAST_SEQ, _LAST_FSEQ, _MAX_AGE = range(9)
_SELF_POSTED, _TAU_PREV, _STOP_VALUE = 9, 10, 13
# encoder plausibility: baseline sample q_last (23..25) taken _ENC_N cycles ago (missed
# deadlines included: mark_kernel accumulates them in _MISSED_ACC); allowance per cycle
# qd_max T (20..22) plus _JUMP_MARGIN
_ENC_HAVE, _ENC_N, _MISSED_ACC, _JUMP_MARGIN, _JUMP_RATE, _Q_LAST = 16, 17, 18, 19, 20, 23
# force: frozen-value detector (N, repeats so far, last wrench 28..33), position-hold degrade
_FFROZEN_N, _FSAME, _W_LAST = 26, 27, 28
_FDEG_ON, _FDEG, _FHOLD_MAX, _FFRESH, _FFRESH_NEED, _FCODE = 34, 35, 36, 37, 38, 39
_JUMP_VALUE, _JUMP_JOINT, _ST_SIZE = 40, 41, 42
# Bit numbers below are the Reason codes; they are literals inside the kernels because numba
# freezes module globals at compile time (a test checks each against Reason).

# check_inputs actions
RUN, HOLD, STOP, ENTER_POSITION_HOLD, LEAVE_POSITION_HOLD = 0, 1, 2, 3, 4


@jit
def check_inputs_kernel(q, qd, wrench, lim, st, seq, fseq, age):
    """0: run the controller, 1: hold the last command, 2: safe stop (st[_STOP] = reason),
    3: enter position hold, then run, 4: leave position hold, then run (force degrade, only
    with st[_FDEG_ON] set: the controller can hold position without the force sensor).

    seq: encoder sequence (< 0: no sample); fseq: force-sensor sequence, -2 if there is none;
    age: now - sample stamp in s, or -1 when unknown."""
    flags = 0
    bad_meas = False
    for i in range(3):
        a = q[i]
        b = qd[i]
        if not (math.isfinite(a) and math.isfinite(b)):
            bad_meas = True
        else:
            if a < lim[0, i] or a > lim[1, i]:
                flags |= 1 << 4
            if abs(b) > lim[2, i]:
                flags |= 1 << 5
    if bad_meas:
        flags = 1 << 8          # limits of a NaN sample mean nothing
    fresh = False
    if seq < 0:
        flags |= 1 << 7
    elif seq == st[6]:
        flags |= 1 << 6
    elif age > st[8]:
        flags |= 1 << 6
    else:
        fresh = True
    st[6] = seq
    # encoder plausibility: a fresh sample may not move further than qd_max over the time
    # since the baseline sample (+ margin); a jump is not taken as the new baseline
    st[17] += 1.0 + st[18]
    st[18] = 0.0
    if fresh and not bad_meas:
        jump = False
        if st[16] > 0.0:
            n = st[17]
            for i in range(3):
                d = abs(q[i] - st[23 + i])
                if d > st[20 + i] * n + st[19]:
                    jump = True
                    if d > st[40]:
                        st[40] = d
                        st[41] = i
        if jump:
            flags |= 1 << 15
        else:
            for i in range(3):
                st[23 + i] = q[i]
            st[16] = 1.0
            st[17] = 0.0
    fcode = 0
    if fseq != -2:
        if fseq < 0 or fseq == st[7]:
            fcode = 9
        for i in range(wrench.shape[0]):
            if not math.isfinite(wrench[i]):
                fcode = 9
        if fcode == 0 and st[26] > 0.0:     # counter advances: do the values?
            same = True
            for i in range(wrench.shape[0]):
                if wrench[i] != st[28 + i]:
                    same = False
                st[28 + i] = wrench[i]
            st[27] = st[27] + 1.0 if same else 0.0
            if st[27] >= st[26]:
                fcode = 16
        st[7] = fseq
        if fcode:
            flags |= 1 << fcode
            st[3] += 1.0
            st[39] = fcode
            st[37] = 0.0
        else:
            st[3] = 0.0
            st[37] += 1.0
    st[0] = float(np.int64(st[0]) | flags)
    if flags & ((1 << 4) | (1 << 5)):
        st[5] = 4.0 if flags & (1 << 4) else 5.0
        return 2
    if flags & (1 << 8):            # a NaN/Inf sample is invalid, not late: stop now
        st[5] = 8.0
        st[13] = 1.0
        return 2
    if flags & (1 << 15):
        st[5] = 15.0
        st[13] = st[17]
        return 2
    if flags & ((1 << 6) | (1 << 7)):
        st[2] += 1.0
        if st[2] > st[4]:
            st[5] = 7.0 if flags & (1 << 7) else 6.0
            st[13] = st[2]
            return 2
        return 1
    st[2] = 0.0
    if fcode:
        if st[35] > 0.0:                    # in position hold: bounded
            if st[3] > st[36]:
                st[5] = st[39]
                st[13] = st[3]
                return 2
            st[0] = float(np.int64(st[0]) | (1 << 19))
            return 0
        if st[3] > st[4]:
            if st[34] > 0.0:                # degrade instead of a stop
                st[35] = 1.0
                st[0] = float(np.int64(st[0]) | (1 << 19))
                return 3
            st[5] = st[39]
            st[13] = st[3]
            return 2
        return 1
    if st[35] > 0.0:                        # in position hold, force fresh again
        if st[37] >= st[38]:
            st[35] = 0.0
            return 4
        st[0] = float(np.int64(st[0]) | (1 << 19))
    return 0


@jit
def filter_kernel(tau_raw, lim, st, tau_out):
    """tau_out <- clamp(tau_raw, +-tau_max), then rate-limited against the last command
    (st[10:13]); returns 1 (tau_out untouched, st[_STOP] = 1) if tau_raw is not finite."""
    for i in range(3):
        if not math.isfinite(tau_raw[i]):
            st[0] = float(np.int64(st[0]) | (1 << 1))
            st[5] = 1.0
            return 1
    flags = 0
    for i in range(3):
        v = tau_raw[i]
        m = lim[3, i]
        if v > m:
            v = m
            flags |= 1 << 2
        elif v < -m:
            v = -m
            flags |= 1 << 2
        p = st[10 + i]
        r = lim[4, i]
        d = v - p
        if d > r:
            v = p + r
            flags |= 1 << 3
        elif d < -r:
            v = p - r
            flags |= 1 << 3
        tau_out[i] = v
    st[0] = float(np.int64(st[0]) | flags)
    return 0


@jit
def sent_kernel(st, tau):
    """The command that went out: the rate limit's reference."""
    for i in range(3):
        st[10 + i] = tau[i]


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
    st[0] = float(np.int64(st[0]) | (1 << code))
    st[9] = float(np.int64(st[9]) | (1 << code))
    if code == 11:                  # skipped cycles: the encoder-jump allowance grows with them
        st[18] += value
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
    flags = np.int64(st[0])
    new = flags & ~np.int64(st[1]) & ~np.int64(st[9])
    r = 0
    f = flags
    while f:
        if f & 1:
            counts[r] += 1
            if (new >> r) & 1:
                _push_event(evbuf, evctr, k, r, 0.0, 0.0)
        f >>= 1
        r += 1
    st[1] = st[0]
    out = st[0]
    st[0] = 0.0
    st[9] = 0.0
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
        self.lim = np.zeros((5, 3))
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
        st[_JUMP_RATE:_JUMP_RATE + 3] = np.asarray(c.qd_max) * self.period
        st[_FFROZEN_N] = c.force_frozen_frames
        st[_FHOLD_MAX] = c.force_hold_max
        st[_FFRESH_NEED] = c.force_fresh_cycles
        st[_FDEG_ON] = 1.0 if self.position_hold_capable else 0.0
        self.counts[:] = 0
        self.events.clear()
        self.fallback_reason = None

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
        for i in (_HOLD, _FHOLD, _STOP, _STOP_VALUE, _FDEG, _FFRESH, _JUMP_VALUE, _JUMP_JOINT):
            st[i] = 0.0

    # -- per cycle (allocation-free) -------------------------------------------------------------
    def check_inputs(self, k, seq, meas, age, fseq) -> int:
        """0: run the controller; 1: hold the last command; 2: safe stop."""
        return check_inputs_kernel(meas.q, meas.qd, meas.wrench, self.lim, self.st, seq, fseq,
                                   age)

    def check_nn(self, k, net) -> int:
        """0, or the divergence kind (then NN_DIVERGED is raised and posted)."""
        kind = nn_check(net.ws.phi, net.state.theta, self.nn_out_bound, self.nn_w_bound)
        if kind:
            mark_kernel(self.st, self._evbuf, self._evctr, k, 10, 0.0, kind)
        return kind

    def filter(self, tau_raw, tau_out) -> bool:
        """tau_out <- the command to send; False if it must not be sent (NONFINITE_TORQUE)."""
        return filter_kernel(tau_raw, self.lim, self.st, tau_out) == 0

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
            detail = (f"no new encoder sample for {n} cycles (stale_hold = {c.stale_hold}, "
                      f"last sequence {int(self.st[_LAST_SEQ])})")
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
        elif code == Reason.POSITION_LIMIT:
            q = "" if meas is None else f"q = {np.round(meas.q, 4).tolist()} "
            detail = f"{q}outside [{list(c.q_min)}, {list(c.q_max)}]"
        elif code == Reason.VELOCITY_LIMIT:
            qd = "" if meas is None else f"qd = {np.round(meas.qd, 4).tolist()} "
            detail = f"{qd}beyond +-{list(c.qd_max)}"
        else:
            detail = ACTIONS.get(code, "")
        return f"{code.name}: {detail}"

    def _hold_note(self) -> str:
        if self.position_hold_capable:
            return (f"; in position hold for longer than force_hold_max = "
                    f"{self.config.force_hold_max} cycles")
        return f" (stale_hold = {self.config.stale_hold})"

    def flags_names(self, flags) -> list:
        f = int(flags)
        return [r.name for r in Reason if r and f >> int(r) & 1]

    def summary(self) -> dict:
        return {"counts": {r.name: int(self.counts[r]) for r in Reason if self.counts[r]},
                "events_dropped": self.events.dropped,
                "fallback": self.fallback_reason}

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


class DriveMonitor:
    """Per cycle: has the drive set reported a fault, or lost its link? Reads only what the
    driver keeps anyway (no allocation): ``fault`` (first fault text since enable(), None: all
    good: statusword fault bit, EMCY, left operation enabled) and ``stats.heartbeat_timeouts``
    (a drive stopped answering: the link is lost). Returns 0, DRIVE_FAULT or EMULATOR_LOST.
    (A bus error alone is not a lost link: the samples go stale and the stale rule applies.)"""

    def __init__(self, drives):
        self.drives = drives
        stats = getattr(drives, "stats", None)
        self._stats = stats if hasattr(stats, "heartbeat_timeouts") else None
        self._hb0 = 0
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

    def poll(self) -> int:
        d = self.drives
        if self._stats is not None and self._stats.heartbeat_timeouts != self._hb0:
            return 18
        if d.fault is not None:
            return 17
        return 0

    def detail(self) -> str:
        d = self.drives
        if self._stats is not None and self._stats.heartbeat_timeouts != self._hb0:
            return f"link lost: {d.fault or 'heartbeat timeout'}"
        return f"drive fault: {d.fault}"
