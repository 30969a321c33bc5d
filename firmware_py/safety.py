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


N_REASONS = len(Reason)
ACTIONS = {
    Reason.NONFINITE_TORQUE: "safe stop", Reason.TORQUE_LIMIT: "clamp",
    Reason.TORQUE_RATE: "rate limit", Reason.POSITION_LIMIT: "safe stop",
    Reason.VELOCITY_LIMIT: "safe stop", Reason.SENSOR_STALE: "hold last command",
    Reason.SENSOR_MISSING: "hold last command", Reason.SENSOR_NONFINITE: "safe stop",
    Reason.FORCE_STALE: "hold last command", Reason.NN_DIVERGED: "fall back to base controller",
    Reason.DEADLINE_MISSED: "skip ahead", Reason.WATCHDOG_CYCLE: "count",
    Reason.WATCHDOG_TIMEOUT: "safe stop", Reason.STOP_REQUESTED: "safe stop",
}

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

    @staticmethod
    def deployment(**overrides) -> "SafetyConfig":
        """HIL / robot defaults for the 3-link PUMA-560-like arm (our joint convention,
        docs/model.md): the thesis trajectories' envelope with margin, 4 rad/s, 600 N m (the
        10 kg payload needs ~540 N m on joint 2 in the rectangular steps), 1e4 N m/s (the
        first cycle's jump to holding torque takes 3 cycles at 200 Hz), stale samples bridged
        for 2 cycles, the NN guard on (|phi| <= 1e3, ||w|| <= 1e3), a watchdog stop after 3
        consecutive over-budget cycles and after 50 ms without a cycle."""
        base = dict(q_min=(-2.8, -1.0, -3.0), q_max=(2.8, 2.5, 0.5), qd_max=(4.0,) * 3,
                    tau_max=(600.0,) * 3, tau_rate_max=(1e4,) * 3, stale_hold=2,
                    nn_guard=True, nn_output_bound=1e3, nn_weight_bound=1e3,
                    watchdog_cycles=3, watchdog_timeout=0.05)
        base.update(overrides)
        return SafetyConfig(**base)

    def with_(self, **changes) -> "SafetyConfig":
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# -- kernels ---------------------------------------------------------------------------------------
# State vector ``st`` (float64; integers up to 2^53 are exact) shared by the kernels:
_FLAGS, _PREV, _HOLD, _FHOLD, _STALE_HOLD, _STOP, _LAST_SEQ, _LAST_FSEQ, _MAX_AGE = range(9)
_SELF_POSTED, _TAU_PREV, _STOP_VALUE, _ST_SIZE = 9, 10, 13, 16
# Bit numbers below are the Reason codes; they are literals inside the kernels because numba
# freezes module globals at compile time (a test checks each against Reason).


@jit
def check_inputs_kernel(q, qd, wrench, lim, st, seq, fseq, age):
    """0: run the controller, 1: hold the last command, 2: safe stop (st[_STOP] = reason).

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
    if seq < 0:
        flags |= 1 << 7
    elif seq == st[6]:
        flags |= 1 << 6
    elif age > st[8]:
        flags |= 1 << 6
    st[6] = seq
    if fseq != -2:
        fbad = fseq < 0 or fseq == st[7]
        for i in range(wrench.shape[0]):
            if not math.isfinite(wrench[i]):
                fbad = True
        if fbad:
            flags |= 1 << 9
            st[3] += 1.0
        else:
            st[3] = 0.0
        st[7] = fseq
    st[0] = float(np.int64(st[0]) | flags)
    if flags & ((1 << 4) | (1 << 5)):
        st[5] = 4.0 if flags & (1 << 4) else 5.0
        return 2
    if flags & (1 << 8):            # a NaN/Inf sample is invalid, not late: stop now
        st[5] = 8.0
        st[13] = 1.0
        return 2
    if flags & ((1 << 6) | (1 << 7)):
        st[2] += 1.0
        if st[2] > st[4]:
            st[5] = 7.0 if flags & (1 << 7) else 6.0
            st[13] = st[2]
            return 2
        return 1
    st[2] = 0.0
    if flags & (1 << 9):
        if st[3] > st[4]:
            st[5] = 9.0
            st[13] = st[3]
            return 2
        return 1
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
        self.reset()

    def reset(self) -> None:
        st = self.st
        st[:] = 0.0
        st[_STALE_HOLD] = self.config.stale_hold
        st[_LAST_SEQ] = st[_LAST_FSEQ] = -1.0
        st[_MAX_AGE] = math.inf if self.config.max_sample_age is None else self.config.max_sample_age
        self.counts[:] = 0
        self.events.clear()
        self.fallback_reason = None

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
            detail = f"no valid force-sensor sample for {n} cycles"
        elif code == Reason.POSITION_LIMIT:
            q = "" if meas is None else f"q = {np.round(meas.q, 4).tolist()} "
            detail = f"{q}outside [{list(c.q_min)}, {list(c.q_max)}]"
        elif code == Reason.VELOCITY_LIMIT:
            qd = "" if meas is None else f"qd = {np.round(meas.qd, 4).tolist()} "
            detail = f"{qd}beyond +-{list(c.qd_max)}"
        else:
            detail = ACTIONS.get(code, "")
        return f"{code.name}: {detail}"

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
    return f"cycle {k}: {code.name}: {act}"
