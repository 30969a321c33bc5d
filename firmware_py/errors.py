"""Errors the user sees: each names the field, the value and what is allowed."""
from __future__ import annotations

import math


class ConfigError(ValueError):
    """A bad user input. ``field`` names the parameter, ``allowed`` says what would be valid."""

    def __init__(self, field: str, value, allowed: str):
        self.field = field
        self.value = value
        self.allowed = allowed
        super().__init__(f"{field}: got {value!r}; allowed: {allowed}")


def check_positive(field: str, value, *, allow_zero: bool = False) -> float:
    """Return ``value`` as float, or raise ConfigError if it is not finite and > 0 (>= 0)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(field, value, "a finite number " + (">= 0" if allow_zero else "> 0")) from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(field, value, "a finite number " + (">= 0" if allow_zero else "> 0"))
    return v


def check_finite(field: str, value) -> float:
    """Return ``value`` as float, or raise ConfigError if it is not a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(field, value, "a finite number") from None
    if not math.isfinite(v):
        raise ConfigError(field, value, "a finite number")
    return v


def check_range(field: str, value, lo: float, hi: float, *, lo_open=False, hi_open=False) -> float:
    """Return ``value`` as float if it lies in the interval, else raise ConfigError."""
    lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
    allowed = f"a finite number in {lb}{lo}, {hi}{rb}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(field, value, allowed) from None
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        raise ConfigError(field, value, allowed)
    return v


def check_choice(field: str, value, choices) -> str:
    if value not in choices:
        raise ConfigError(field, value, "one of " + ", ".join(sorted(choices)))
    return value


# One run's length: the recorder preallocates 19 floats per control cycle (q, qd, q_d, qd_d,
# qdd_d, tau, t), 5e6 cycles = 760 MB: 83 min at 1 kHz, 7 h at 200 Hz. Longer runs are refused
# before anything is allocated (telemetry streams to disk and is not bounded by this).
MAX_STEPS = 5_000_000
PERIOD_RANGE = (1e-5, 1.0)      # s: the sampling periods a run may use (100 kHz .. 1 Hz)


def check_steps(field: str, value, n_steps) -> int:
    """``n_steps`` (the cycles a setting ``value`` of ``field`` asks for) if <= MAX_STEPS."""
    if not n_steps <= MAX_STEPS:
        raise ConfigError(field, value, f"a run of at most {MAX_STEPS} control cycles "
                          f"(this one: {n_steps:.3g})")
    return int(n_steps)


def check_period(field: str, T) -> float:
    """A sampling period in PERIOD_RANGE (s)."""
    return check_range(field, T, *PERIOD_RANGE)
