"""Sensor and actuator imperfections of the emulated robot (seeded, documented in docs/hil.md).

What the emulator's drives and sensor do differently from the ideal in-memory drivers:

* encoder: quantisation to ``counts_per_rad`` (the drive reports integer counts; the velocity
  actual value is quantised to 100 counts/s by the PDO) and a zero offset per joint (counts),
  which an uncalibrated master does not know;
* amplifier: torque = clip(gain * commanded + offset, +-torque_limit) per joint; the commanded
  torque itself arrives quantised to 1 per mille of the rated torque;
* force/torque sensor: a bias per channel (removed by the sensor's tare) and white Gaussian
  noise per channel.

``Imperfections.seeded(seed)`` draws the default profile from a seed (same seed, same robot);
``Imperfections.ideal()`` keeps only what the protocol itself imposes (counts, per mille).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from drivers.can_drives import DEFAULT_COUNTS_PER_RAD, DEFAULT_RATED_TORQUE
from firmware_py.errors import ConfigError

PROFILES = ("default", "none")

# ranges of the default profile
ZERO_OFFSET_MAX_COUNTS = 100          # +-100 counts = +-2.4 mrad at 2^18 counts/rev
GAIN_ERROR_MAX = 0.02                 # +-2 % torque constant error
OFFSET_MAX_FRACTION = 0.002           # +-0.2 % of rated torque
TORQUE_LIMIT_X_RATED = 3.0            # peak torque of the amplifier: 3 x rated
FT_BIAS_MAX = (2.0, 0.1)              # N, N m
FT_NOISE_STD = (0.05, 0.002)          # N, N m
#: gear ratios of the PUMA 560 joints 1..3: the motor encoder's index signal repeats every
#: 2 pi / N of joint angle (the homing reference; see docs/calibration.md)
GEAR_RATIO = (62.61, 107.36, 53.69)
#: the full PUMA 560's six (Corke's Robotics Toolbox; joints 1..3 as above) and the index period
#: of an arm with no table (the emulator's encoder index only: homing is a 3-link procedure)
GEAR_RATIOS = {"puma3": GEAR_RATIO, "puma560": GEAR_RATIO + (76.04, 71.92, 76.69)}
DEFAULT_GEAR_RATIO = 100.0
TOOL_MASS_RANGE = (0.5, 2.0)          # kg, drawn by draw_tool(seed)
#: the per-joint fields (one entry a joint; their count is the arm's: len(rated_torque))
JOINT_FIELDS = ("counts_per_rad", "rated_torque", "zero_offset_counts", "amp_gain", "amp_offset",
                "torque_limit", "gear_ratio")


def joint_defaults(n: int) -> dict:
    """The ideal per-joint fields of an n-joint arm (n = 3: the class defaults, the PUMA's)."""
    if n == 3:
        return {}
    return {"counts_per_rad": (DEFAULT_COUNTS_PER_RAD,) * n, "rated_torque": (100.0,) * n,
            "zero_offset_counts": (0,) * n, "amp_gain": (1.0,) * n, "amp_offset": (0.0,) * n,
            "torque_limit": (math.inf,) * n, "gear_ratio": (DEFAULT_GEAR_RATIO,) * n}


def _vec(name, v, n):
    a = tuple(float(x) for x in v)
    if len(a) != n or not all(math.isfinite(x) or (name == "torque_limit" and x == math.inf) for x in a):
        raise ConfigError(name, v, f"{n} finite numbers")
    return a


@dataclass(frozen=True)
class Imperfections:
    counts_per_rad: tuple = (DEFAULT_COUNTS_PER_RAD,) * 3
    rated_torque: tuple = DEFAULT_RATED_TORQUE
    zero_offset_counts: tuple = (0, 0, 0)
    amp_gain: tuple = (1.0, 1.0, 1.0)
    amp_offset: tuple = (0.0, 0.0, 0.0)          # N m
    torque_limit: tuple = (math.inf,) * 3         # N m
    ft_bias: tuple = (0.0,) * 6                   # N, N m
    ft_noise: tuple = (0.0,) * 6                  # standard deviation, N, N m
    profile: str = "none"
    seed: int | None = None
    gear_ratio: tuple = GEAR_RATIO
    tool_mass: float = 0.0                        # kg on the F/T sensor (0: no tool)
    tool_cog: tuple = (0.0, 0.0, 0.0)             # m, in the sensor frame
    # The emulated drive's velocity estimate moves in steps of this many counts/s (0x606C is an
    # i32 in counts/s on the wire). 100 counts/s is the resolution the emulated drives have
    # always had, so every lockstep HIL figure kept its digits when the standard mapping came.
    velocity_step_counts_s: int = 100

    def __post_init__(self):
        j = len(tuple(self.rated_torque))         # the arm's joints (3: the PUMA's first three)
        if j < 1:
            raise ConfigError("rated_torque", self.rated_torque, "one rated torque per joint")
        for name, n in (("counts_per_rad", j), ("rated_torque", j), ("amp_gain", j),
                        ("amp_offset", j), ("torque_limit", j), ("ft_bias", 6), ("ft_noise", 6),
                        ("gear_ratio", j), ("tool_cog", 3)):
            object.__setattr__(self, name, _vec(name, getattr(self, name), n))
        zero = tuple(int(x) for x in self.zero_offset_counts)
        if len(zero) != j:
            raise ConfigError("zero_offset_counts", self.zero_offset_counts, f"{j} integers")
        object.__setattr__(self, "zero_offset_counts", zero)
        step = self.velocity_step_counts_s
        if isinstance(step, bool) or not isinstance(step, int) or not 1 <= step <= 10_000:
            raise ConfigError("velocity_step_counts_s", step, "an integer in 1..10000 counts/s")

    @property
    def joints(self) -> int:
        return len(self.rated_torque)

    @classmethod
    def ideal(cls, **overrides) -> "Imperfections":
        """Only what the protocol imposes; an n-joint arm: pass its n rated torques (the other
        per-joint fields default to n entries)."""
        n = len(tuple(overrides.get("rated_torque", DEFAULT_RATED_TORQUE)))
        return cls(**{**joint_defaults(n), **overrides})

    @classmethod
    def seeded(cls, seed: int = 0, profile: str = "default", **overrides) -> "Imperfections":
        """The ``profile`` drawn from ``seed``; n joints = len(``rated_torque``) (default the
        PUMA's 3). The draws, per joint: zero offsets, gains, offsets (n each, in that order),
        then the F/T bias: for 3 joints the stream of every earlier version."""
        if profile not in PROFILES:
            raise ConfigError("imperfections", profile, "one of " + ", ".join(PROFILES))
        n = len(tuple(overrides.get("rated_torque", DEFAULT_RATED_TORQUE)))
        base = joint_defaults(n)
        if profile == "none":
            return cls(seed=seed, **{**base, **overrides})
        rng = np.random.default_rng(seed)
        rated = np.array(overrides.get("rated_torque", DEFAULT_RATED_TORQUE), float)
        fb, tb = FT_BIAS_MAX
        fields = dict(
            base,
            zero_offset_counts=tuple(int(x) for x in rng.integers(-ZERO_OFFSET_MAX_COUNTS,
                                                                 ZERO_OFFSET_MAX_COUNTS + 1, n)),
            amp_gain=tuple(1.0 + rng.uniform(-GAIN_ERROR_MAX, GAIN_ERROR_MAX, n)),
            amp_offset=tuple(rng.uniform(-OFFSET_MAX_FRACTION, OFFSET_MAX_FRACTION, n) * rated),
            torque_limit=tuple(TORQUE_LIMIT_X_RATED * rated),
            ft_bias=tuple(np.concatenate([rng.uniform(-fb, fb, 3), rng.uniform(-tb, tb, 3)])),
            ft_noise=(FT_NOISE_STD[0],) * 3 + (FT_NOISE_STD[1],) * 3,
            profile="default", seed=seed)
        fields.update(overrides)
        return cls(**fields)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["torque_limit"] = [None if math.isinf(x) else x for x in self.torque_limit]
        return d


def draw_tool(seed: int) -> dict:
    """A tool on the F/T sensor drawn from ``seed`` (own stream: the other draws are unchanged):
    overrides for :meth:`Imperfections.seeded` (``tool_mass`` kg, ``tool_cog`` m, sensor frame)."""
    rng = np.random.default_rng([int(seed), 104729])
    return {"tool_mass": float(rng.uniform(*TOOL_MASS_RANGE)),
            "tool_cog": (float(rng.uniform(-0.02, 0.02)), float(rng.uniform(-0.02, 0.02)),
                         float(rng.uniform(0.03, 0.10)))}


def add_tool_wrench(q, mass: float, cog, g: float, out) -> None:
    """Add the tool's gravity wrench (sensor frame: F = m R^T g_base, T = cog x F) to ``out``."""
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    fx, fy, fz = -mass * g * s23, 0.0, -mass * g * c23
    rx, ry, rz = cog
    out[0] += fx
    out[1] += fy
    out[2] += fz
    out[3] += ry * fz - rz * fy
    out[4] += rz * fx - rx * fz
    out[5] += rx * fy - ry * fx
