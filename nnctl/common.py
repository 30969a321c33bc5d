"""Argument helpers shared by the subcommands (same flags, same validation everywhere)."""
from __future__ import annotations

import json
import math
import sys

from firmware_py.errors import ConfigError
from nnctl.names import GAIN_PRESETS


def finite_float(text: str) -> float:
    """argparse type: a float that must also be finite (the range is checked by the caller)."""
    try:
        v = float(text)
    except ValueError:
        raise ConfigError("number", text, "a finite number") from None
    if not math.isfinite(v):
        raise ConfigError("number", text, "a finite number")
    return v


def check_int(field: str, value, lo: int, hi: int) -> int:
    """An integer flag in [lo, hi] (ConfigError naming the flag otherwise)."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(field, value, f"an integer in [{lo}, {hi}]")
    return value


def check_seconds(field: str, value, lo: float = 0.0, hi: float = 86400.0):
    """A duration flag in seconds: finite, in (lo, hi] (None passes: not given)."""
    if value is None:
        return None
    if not (math.isfinite(value) and lo < value <= hi):
        raise ConfigError(field, value, f"a number of seconds in ({lo:g}, {hi:g}]")
    return float(value)


def add_gain_args(p):
    p.add_argument("--gains", choices=GAIN_PRESETS, default=None,
                   help="gain preset (ch4: KP=100 KD=20; high: 625/50; low: 25/10; "
                        "ch5: 500/200; ch5-low: 50/20). Default: the scheme's chapter.")
    p.add_argument("--kp", type=str, default=None, help="K_P (one value or three, comma-separated)")
    p.add_argument("--kd", type=str, default=None, help="K_D (one value or three, comma-separated)")


def add_arm_args(p, what: str):
    """--robot / --urdf / --radius / --home: the arm (``what``: how this command runs an
    n-joint arm, for the help text)."""
    from nnctl import names

    arm = p.add_argument_group("arm")
    arm.add_argument("--robot", choices=names.ROBOTS, default="puma3",
                     help="puma3: the thesis's 3-link arm (default, closed form, every scheme); "
                          f"puma560 (6 DoF), panda (7 DoF): {what}, the n-joint law on the "
                          "shipped URDF along the tip circle (inverse kinematics); schemes "
                          + ", ".join(names.N_JOINT))
    arm.add_argument("--urdf", default=None, metavar="ARM.urdf",
                     help="a serial arm of your own (tip circle around --home)")
    arm.add_argument("--radius", type=finite_float, default=None,
                     help="n-joint arm: tip-circle radius in m (default 0.2)")
    arm.add_argument("--home", default=None, metavar="Q1,...,QN",
                     help="n-joint arm: the circle's centre pose in rad (default: the arm's "
                          "home pose; --urdf: the middle of the joint ranges)")
    return arm


def arm_home(args):
    """``--home q1,...,qn`` as floats (None when not given); a named error otherwise."""
    if args.home is None:
        return None
    try:
        return [float(x) for x in args.home.split(",")]
    except ValueError:
        raise ConfigError("home", args.home, "comma-separated joint values in rad") from None


def _vector(field: str, text: str):
    parts = [s for s in text.split(",") if s.strip()]
    if len(parts) not in (1, 3):
        raise ConfigError(field, text, "one value or three comma-separated values")
    vals = []
    for s in parts:
        try:
            v = float(s)
        except ValueError:
            raise ConfigError(field, text, "finite numbers > 0") from None
        if not math.isfinite(v) or v <= 0:
            raise ConfigError(field, text, "finite numbers > 0")
        vals.append(v)
    return vals * 3 if len(vals) == 1 else vals


def gains_from_args(args, default_preset: str):
    from firmware_py.controllers import Gains, gains_preset

    if args.kp is not None or args.kd is not None:
        if args.gains is not None:
            raise ConfigError("gains", args.gains, "either --gains or --kp/--kd, not both")
        if args.kp is None or args.kd is None:
            missing = "kd" if args.kd is None else "kp"
            raise ConfigError(missing, None, "--kp and --kd are given together")
        return Gains.of(_vector("kp", args.kp), _vector("kd", args.kd))
    return gains_preset(args.gains or default_preset)


def json_safe(v):
    """JSON has no NaN/Inf: a non-finite number (a diverged run) is written as null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        return json_safe(v.tolist())
    return v


def emit_json(obj) -> None:
    json.dump(json_safe(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def thesis_for(result: dict):
    """The thesis's figure for this run's scheme, trajectory and gains (None: none published,
    or the run's conditions differ from the thesis's: another period, no uncertainty)."""
    try:
        from lab.reproduce.tables import thesis_figure
    except ImportError:
        return None
    g = result.get("gains") or {}
    if not g or abs(float(result.get("T", 0.005)) - 0.005) > 1e-12 or \
            result.get("uncertainty") is False or len(g["kp"]) != 3 or \
            result.get("joints", 3) != 3:      # the thesis's arm has 3 joints
        return None
    return thesis_figure(result.get("controller"), result.get("trajectory"), g["kp"], g["kd"])


def print_verdict(result: dict, where: str) -> None:
    """The run's verdict lines (firmware_py.system.verdict), the same for every command."""
    from firmware_py.system.verdict import joint_verdict

    print("\n".join(joint_verdict(result, where, thesis_for(result))))


def announce_compile(quiet: bool = False) -> None:
    """Print 'compiling kernels, first run only' on stderr when numba has to compile (a cache
    miss in this process or in the emulator it starts; firmware_py._jit.announce_compile)."""
    from firmware_py._jit import announce_compile as install

    install(None if quiet else (lambda line: print(line, file=sys.stderr, flush=True)))
