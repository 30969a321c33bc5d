"""``nnctl sweep``: schemes x eta x gains x options x uncertainty seeds, resumable, on a local
process pool or a Ray cluster (see :mod:`lab.sweep` and docs/sweep.md)."""
from __future__ import annotations

import math
import os
import sys

from nnctl.common import emit_json, finite_float
from nnctl.names import SWEEP_ENGINES, SWEEP_PRESETS
from firmware_py.errors import ConfigError


def register(sub):
    p = sub.add_parser(
        "sweep", help="parameter sweep (local pool or Ray), resumable, to CSV/Parquet",
        description="Run every combination of schemes x trajectories x gains x options x eta x "
        "uncertainty seeds; append one row per point to --out (a re-run computes only the "
        "points missing there). Seed 0 is the thesis's plant (10 kg, friction 5 sgn + 8 qdot); "
        "seed s > 0 scales payload, Coulomb and viscous friction by U[0.8, 1.2] each.")
    p.add_argument("--grid", choices=list(SWEEP_PRESETS), default=None,
                   help="preset grid; other flags override its axes: "
                   + "; ".join(f"{k}: {v}" for k, v in SWEEP_PRESETS.items()))
    p.add_argument("--schemes", default=None, help="comma-separated joint schemes, e.g. rct1,fel1")
    p.add_argument("--trajectory", "--trajectories", dest="trajectory", default=None,
                   help="comma-separated: rectangular, circle, composite (default circle)")
    e = p.add_mutually_exclusive_group()
    e.add_argument("--eta", default=None, help="comma-separated update rates, e.g. 1e-5,1e-4 "
                   "(default: each scheme's own)")
    e.add_argument("--eta-grid", default=None, metavar="LO:HI:PER_DECADE",
                   help="log-spaced etas, e.g. 1e-6:1e-2:3")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--gains", default=None, help="comma-separated presets: ch4, high, low, ch5, "
                   "ch5-low (default: the scheme's chapter: ch4 or high)")
    g.add_argument("--gain-family", default=None, help="fig5.10 (K_P = 25 A^2, K_D = 10 A, "
                   "A = 1..5) or fig5.16 (K_P = 50 A, K_D = 20 A, A = 1..10)")
    g.add_argument("--kp-kd", default=None, metavar="KP:KD,...",
                   help="explicit gain pairs, e.g. 625:50,25:10")
    p.add_argument("--factors", default=None, help="with --gain-family: the factors A to run, "
                   "e.g. 1,2 (default all)")
    p.add_argument("--option", action="append", default=None, metavar="NAME=V1,V2",
                   help="another controller option as an axis, e.g. hidden=2,6 or "
                   "init=zero,uniform (repeatable; 'seed' here is the weight seed)")
    p.add_argument("--seeds", default=None,
                   help="uncertainty seeds, e.g. 0,1,2 or 0..9 (default 0: the thesis's plant)")
    p.add_argument("--cycles", type=int, default=None, help="cycles per run (default 2, >= 2)")
    p.add_argument("--T", "--period", dest="T", type=finite_float, default=None,
                   help="sampling period in s (default 0.005)")
    p.add_argument("--out", required=True, metavar="FILE.csv|FILE.parquet",
                   help="results; rows already there are not recomputed")
    p.add_argument("--engine", choices=SWEEP_ENGINES, default="local",
                   help="local: process pool (default); ray: Ray tasks")
    p.add_argument("--workers", type=int, default=None,
                   help="local: processes (default: CPU count; 1 = in-process); "
                   "ray: CPUs of the Ray instance it starts")
    p.add_argument("--ray-address", default=None,
                   help="join this Ray cluster (e.g. ray://head:10001 or auto) instead of "
                   "starting a local instance")
    p.add_argument("--ray-ship-code", action="store_true",
                   help="send firmware_py, hil and drivers to the cluster's workers "
                   "(runtime_env py_modules) instead of relying on an install there")
    p.add_argument("--plot", metavar="FILE.png", default=None,
                   help="E_p and E_c (second cycle) along the swept axis")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--dry-run", action="store_true",
                   help="print how many points the sweep has and how many are still to run")
    p.set_defaults(func=run)


def _list(field, text, conv=str):
    parts = [s.strip() for s in text.split(",") if s.strip()]
    if not parts:
        raise ConfigError(field, text, "a comma-separated list")
    out = []
    for s in parts:
        try:
            out.append(conv(s))
        except (ValueError, ConfigError):
            raise ConfigError(field, text, "a comma-separated list of "
                              + ("numbers" if conv is not str else "names")) from None
    return out


def _pos_float(s):
    v = float(s)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(s)
    return v


def _seeds(text):
    from lab.sweep import MAX_POINTS

    out = []
    for part in [s.strip() for s in text.split(",") if s.strip()]:
        try:
            if ".." in part:
                a, b = (int(x) for x in part.split(".."))
                if b < a:
                    raise ValueError
                if b - a + 1 + len(out) > MAX_POINTS:      # checked before it is expanded
                    raise ConfigError("seeds", text, f"at most {MAX_POINTS} seeds")
                out += list(range(a, b + 1))
            else:
                out.append(int(part))
        except ValueError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError("seeds", text, "integers >= 0, comma-separated, or A..B") from None
    if len(out) > MAX_POINTS:
        raise ConfigError("seeds", text, f"at most {MAX_POINTS} seeds")
    if not out or any(s < 0 for s in out):
        raise ConfigError("seeds", text, "integers >= 0, comma-separated, or A..B")
    return list(dict.fromkeys(out))


def _value(s: str):
    low = s.lower()
    if low in ("true", "false"):
        return low == "true"
    for conv in (int, float):
        try:
            v = conv(s)
        except ValueError:
            continue
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError("option", s, "finite numbers, names or true/false")
        return v
    return s


def _option_axis(text):
    name, sep, vals = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or not name or not vals.strip():
        raise ConfigError("option", text, "NAME=V1,V2,... (e.g. hidden=2,6)")
    return (name, [_value(v.strip()) for v in vals.split(",") if v.strip()])


def _eta_grid(text):
    from lab.sweep import eta_grid

    parts = text.split(":")
    try:
        lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise ConfigError("eta-grid", text, "LO:HI:PER_DECADE, e.g. 1e-6:1e-2:3") from None
    return eta_grid(lo, hi, n)


def _kp_kd(text):
    out = []
    for part in [s.strip() for s in text.split(",") if s.strip()]:
        try:
            kp, kd = (_pos_float(x) for x in part.split(":"))
        except ValueError:
            raise ConfigError("kp-kd", text, "KP:KD pairs > 0, comma-separated") from None
        out.append((f"kp{kp:g}-kd{kd:g}", kp, kd))
    if not out:
        raise ConfigError("kp-kd", text, "KP:KD pairs > 0, comma-separated")
    return out


def spec_from_args(args):
    """The :class:`~lab.sweep.SweepSpec` of the command line (preset, then flags)."""
    from lab.sweep import SweepSpec, gain_family, gain_preset, preset

    kw = preset(args.grid) if args.grid else {}
    if args.schemes is not None:
        kw["schemes"] = _list("schemes", args.schemes)
    if "schemes" not in kw:
        raise ConfigError("schemes", None, "a comma-separated list of joint schemes "
                          "(e.g. rct1,fel1), or --grid")
    if args.trajectory is not None:
        kw["trajectories"] = _list("trajectory", args.trajectory)
    if args.eta is not None:
        kw["etas"] = _list("eta", args.eta, _pos_float)
    elif args.eta_grid is not None:
        kw["etas"] = _eta_grid(args.eta_grid)
    if args.factors is not None and args.gain_family is None:
        raise ConfigError("factors", args.factors, "only together with --gain-family")
    if args.gains is not None:
        kw["gains"] = [gain_preset(n) for n in _list("gains", args.gains)]
    elif args.gain_family is not None:
        factors = None if args.factors is None else _list("factors", args.factors, int)
        kw["gains"] = gain_family(args.gain_family, factors)
    elif args.kp_kd is not None:
        kw["gains"] = _kp_kd(args.kp_kd)
    if args.option:
        axes = dict(kw.get("option_axes", []))
        for text in args.option:
            name, vals = _option_axis(text)
            axes[name] = vals
        kw["option_axes"] = list(axes.items())
    if args.seeds is not None:
        kw["seeds"] = _seeds(args.seeds)
    if args.cycles is not None:
        kw["cycles"] = args.cycles
    if args.T is not None:
        kw["T"] = args.T
    return SweepSpec(**kw)


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "unstable"
    return str(v)


def run(args) -> int:
    from lab.sweep import best_rows, plot_sweep, read_results, run_sweep
    from nnctl.progress import Bar, enabled

    spec = spec_from_args(args)
    spec.validate()
    if args.workers is not None:                 # processes (local) or CPUs (ray): bounded
        from nnctl.common import check_int

        check_int("workers", args.workers, 1, 1024)
    if args.plot:                                # checked before the sweep, not after it
        from firmware_py import files

        files.check_output(args.plot, "plot", suffixes=(".png",), what="figure")
    points = spec.points()
    if args.dry_run:
        done = set()
        if os.path.exists(args.out) or os.path.exists(args.out + ".partial.csv"):
            done = {r["point_id"] for r in read_results(args.out)}
        todo = sum(p.id not in done for p in points)
        if args.json:
            emit_json({"points": len(points), "to_run": todo, "out": args.out})
        else:
            print(f"{len(points)} points, {todo} to run, {len(points) - todo} already in "
                  f"{args.out}")
        return 0
    prog = Bar(args.grid or "sweep", unit="point",
               on=enabled(args.json or getattr(args, "quiet", False)))
    try:
        res = run_sweep(points, args.out, engine=args.engine, workers=args.workers,
                        ray_address=args.ray_address, ray_ship_code=args.ray_ship_code,
                        progress=prog)
    finally:
        prog.close()
    if args.plot:
        plot_sweep(res.rows, args.plot, title=args.grid or "")
    unstable = sum(not r["stable"] for r in res.rows)
    errors = [r for r in res.rows if r["error"]]
    best = best_rows(res.rows)
    if args.json:
        emit_json({"points": len(res.rows), "computed": res.computed, "reused": res.reused,
                   "unstable": unstable, "errors": len(errors), "engine": args.engine,
                   "wall_time": round(res.wall_time, 3), "out": res.out, "plot": args.plot,
                   "notes": res.notes,
                   "best": [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                             for k, v in b.items()} for b in best]})
        return 0
    for n in res.notes:
        print("note:", n, file=sys.stderr)
    print(f"{len(res.rows)} points: {res.computed} computed, {res.reused} already in "
          f"{res.out}; {unstable} unstable, {len(errors)} errors; "
          f"{res.wall_time:.1f} s on engine {args.engine}")
    for r in errors[:3]:
        print(f"  error at {r['point_id']} ({r['scheme']} eta={r['eta']}): {r['error']}")
    if len({r["eta"] for r in res.rows}) > 1:
        print(f"{'scheme':<10} {'trajectory':<12} {'gains':<16} {'options':<28} "
              f"{'best eta':>10} {'E_p2':>10} {'E_c2':>10}  stable")
        for b in best[:40]:
            opts = "" if b["options"] in ("", "{}") else b["options"]
            print(f"{b['scheme']:<10} {b['trajectory']:<12} {b['gains']:<16} {opts:<28} "
                  f"{_fmt(b['eta']):>10} {_fmt(b['E_p2']):>10} {_fmt(b['E_c2']):>10}  "
                  f"{b['n_stable']}/{b['n_eta']}")
        if len(best) > 40:
            print(f"... {len(best) - 40} more groups in {res.out}")
    if args.plot:
        print("plot:", args.plot)
    return 0
