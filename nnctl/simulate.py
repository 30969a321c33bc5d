"""``nnctl simulate``: one scheme on one trajectory, offline (in-memory drivers, lockstep plant)."""
from __future__ import annotations

import math

from nnctl import names
from nnctl.common import (add_arm_args, arm_home, add_gain_args, check_seconds, emit_json,
                          finite_float, gains_from_args)
from firmware_py.errors import (ConfigError, check_period, check_positive, check_range,
                                check_steps)

#: exit status of a run that ended in a safe stop (as nnctl run and nnctl hil)
EXIT_SAFE_STOP = 4


def register(sub):
    p = sub.add_parser("simulate", help="simulate one controller on one trajectory",
                       description="Simulate a controller on the true robot (10 kg payload, "
                       "friction 5 sgn + 8 qdot) and print E_p, E_v, E_c per cycle.")
    p.add_argument("--controller", required=True,
                   help="joint scheme: " + ", ".join(names.JOINT_CONTROLLERS)
                   + "; force scheme: " + ", ".join(names.FORCE_CONTROLLERS))
    p.add_argument("--trajectory", default=None,
                   help="joint schemes: one of " + ", ".join(names.TRAJECTORIES))
    fc = p.add_argument_group("force schemes")
    fc.add_argument("--environment", choices=names.ENVIRONMENTS, default="flat",
                    help="contact surface (default flat)")
    fc.add_argument("--ke", default="1000",
                    help="environment stiffness N/m, or a profile: 7.43, 7.85, 7.93, 8.45")
    fc.add_argument("--xe-error", type=finite_float, default=0.0,
                    help="error of the controller's surface estimate dx_e (m)")
    fc.add_argument("--fd", default="5", help="desired force N, or a profile: 7.86, 7.94")
    fc.add_argument("--duration", type=finite_float, default=None, help="run length (s), 6")
    fc.add_argument("--noise", type=finite_float, default=0.0,
                    help="force-sensor noise, relative (e.g. 0.05)")
    fc.add_argument("--force", action="store_true",
                    help="run a robust adaptive impedance eta outside the exact stable interval")
    add_gain_args(p)
    p.add_argument("--cycles", type=int, default=2, help="trajectory cycles to run (default 2)")
    p.add_argument("--T", "--period", dest="T", type=finite_float, default=None,
                   help="sampling period in s (default 0.005; panda 0.001)")
    add_arm_args(p, "offline")
    p.add_argument("--no-uncertainty", action="store_true",
                   help="plant = nominal model (no payload, no friction)")
    p.add_argument("--friction", choices=["thesis", "light"], default="thesis",
                   help="thesis: 5 sgn + 8 qdot; light: 0.5 sgn + 0.8 qdot (Ch. 7.9.6)")
    p.add_argument("--gamma", type=finite_float, default=None,
                   help="Craig: adaptive gain, a per-sample increment (continuous gain gamma / T)")
    p.add_argument("--beta", type=finite_float, default=None, help="Craig: filter parameter")
    nn = p.add_argument_group("neural schemes")
    nn.add_argument("--eta", type=finite_float, default=None, help="update rate (scheme default)")
    nn.add_argument("--alpha", type=finite_float, default=None, help="momentum (0.9)")
    nn.add_argument("--hidden", type=int, default=None, help="hidden units n_H (6)")
    nn.add_argument("--inputs", default=None,
                    help="network inputs: qd_hist, q_hist, qd_derivs, q_derivs, q_vel")
    nn.add_argument("--taps", type=int, default=None, help="history length of *_hist inputs (3)")
    nn.add_argument("--init", choices=["zero", "uniform", "quiet"], default=None,
                    help="initial weights: zero (thesis), uniform +-0.5, or quiet (hidden layer "
                         "off; the safe start of the Ch. 5 schemes in a limited run)")
    nn.add_argument("--seed", type=int, default=None, help="seed of the uniform initial weights")
    nn.add_argument("--signal", default=None, help="training signal: v, v_pd, v_p, jacobian, ishiguro")
    nn.add_argument("--bound", type=finite_float, default=None, help="Ishiguro's output bound BR")
    nn.add_argument("--recurrent", action="store_true", default=None,
                    help="diagonal recurrent network (2.2.2)")
    p.add_argument("--ct-eval", choices=["midpoint", "sample"], default=None,
                   help="model-based schemes: evaluate the model at the hold midpoint "
                        "(default) or at the sample")
    p.add_argument("--calibration", default=None, metavar="CALIB.toml",
                   help="joint schemes: the model-based controllers use the payload and friction "
                        "identified in this calibration file (nnctl calibrate payload) instead of "
                        "the nominal model; the plant is unchanged")
    p.add_argument("--no-limits", action="store_true",
                   help="joint schemes: run without the robot's joint, speed, torque, "
                        "following-error and plausibility limits and with the thesis's zero "
                        "start (the unlimited simulation of nnctl reproduce; said in the output)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", default=None,
                   help="joint errors over time and tip path vs desired")
    p.set_defaults(func=run)


def _number_or_profile(field, text, profiles):
    if text in profiles:
        return text
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0 < v <= 1e9):
        raise ConfigError(field, text, "a number in (0, 1e9] or one of " + ", ".join(profiles))
    return v


def run_force(args) -> int:
    from lab.force_simulation import force_figure, simulate_force

    options = {k: getattr(args, k) for k in ("eta", "alpha", "hidden", "seed")
               if getattr(args, k) is not None}
    if args.kp is not None or args.kd is not None:
        g = gains_from_args(args, "ch4")
        options["gains"] = (g.kp, g.kd)
    friction = (5.0, 8.0) if args.friction == "thesis" else (0.5, 0.8)
    ke = _number_or_profile("ke", args.ke, ("7.43", "7.85", "7.93", "8.45"))
    if args.controller == "raic" and not isinstance(ke, str):
        # the law's eta is checked against the exact sampled-loop interval for this k_e
        options["ke_estimate"] = ke
        options["force_unstable"] = bool(args.force)
    T = check_period("T", args.T)
    duration = check_seconds("duration", args.duration, 0.0, 3600.0) or 6.0
    check_steps("duration", duration, duration / T)         # bounded before it is allocated
    check_range("noise", args.noise, 0.0, 1.0)
    check_range("xe-error", args.xe_error, -1.0, 1.0)
    r = simulate_force(args.controller, args.environment, ke, args.xe_error, _number_or_profile("fd", args.fd, ("7.86", "7.94")),
                       T=T, duration=duration,
                       uncertainty=not args.no_uncertainty, friction=friction,
                       noise_pct=args.noise, keep_log=bool(args.plot), **options)
    if args.plot:
        force_figure([(args.controller, r)], args.plot, args.controller)
    r.pop("_log", None)
    if args.json:
        emit_json(r)
    else:
        print(f"{args.controller} on {args.environment}  T = {args.T * 1000:g} ms")
        for k, v in r.get("metrics", {}).items():
            print(f"  {k:<22} {v}")
        if args.plot:
            print("plot:", args.plot)
        from firmware_py.system.verdict import force_sim_verdict

        print("\n".join(force_sim_verdict(r, (r.get("diagnostics") or {}).get("eta",
                                                                             args.eta))))
    return 0


def _unit_gains(args):
    """(kp, kd) per unit joint inertia for an n-joint arm: K_P = kp M_ii(q0), K_D = kd M_ii(q0)
    for pd, rct1, rct2, fel1 (controllers/nlink.scaled_setup), K_P = kp, K_D = kd for the
    acceleration-level ct, tdc, nn-fb; from --gains or one --kp/--kd (default: the scheme's
    chapter, as for 3 links: ch4 for ct, tdc, nn-fb, high otherwise); None: that default."""
    from firmware_py.controllers import GAIN_PRESETS

    kp, kd = GAIN_PRESETS[args.gains] if args.gains else (None, None)
    out = []
    for field, text, default in (("kp", args.kp, kp), ("kd", args.kd, kd)):
        if text is None:
            out.append(default)
            continue
        try:
            v = float(text)
        except ValueError:
            v = float("nan")
        if not (v > 0 and v < float("inf")):
            raise ConfigError(field, text, "one finite number > 0 (per unit joint inertia, "
                              "for an n-joint arm)")
        out.append(v)
    return tuple(out)


def run_arm(args) -> int:
    """``--robot puma560|panda`` or ``--urdf``: lab.simulate_n (tip circle, n-joint laws), with
    the arm's limits (its URDF's) unless ``--no-limits``."""
    from lab.simulate_n import ArmSetup, run

    if args.trajectory not in (None, "circle"):
        raise ConfigError("trajectory", args.trajectory, "circle (the tip circle of an n-joint "
                          "arm)")
    for flag in ("calibration", "gamma", "beta", "inputs", "signal", "bound", "recurrent"):
        if getattr(args, flag) not in (None, False):
            raise ConfigError(flag, getattr(args, flag), "unset for an n-joint arm "
                              "(a 3-link option)")
    if args.cycles < 1:
        raise ConfigError("cycles", args.cycles, "an integer >= 1")
    kp, kd = _unit_gains(args)
    options = {k: getattr(args, k) for k in ("eta", "alpha", "hidden", "taps", "init", "seed",
                                              "ct_eval") if getattr(args, k) is not None}
    T = None if args.T is None else check_positive("T", args.T)
    home = arm_home(args)
    from firmware_py.controllers.neural import safe_start
    from firmware_py.limits import arm_limits
    from firmware_py.safety import limits_report, run_safety

    relaxed = bool(args.no_limits)
    if not relaxed:          # the NN schemes' safe start in every limited run, as for 3 links
        options = safe_start(args.controller, options)
    setup = ArmSetup(args.robot, args.controller, T=T, cycles=args.cycles,
                     urdf_path=args.urdf, uncertainty=not args.no_uncertainty,
                     kp=kp, kd=kd, options=options, radius=args.radius, home=home)
    safety = run_safety(arm_limits(setup.arm), relaxed=relaxed)
    result = run(setup, keep_log=bool(args.plot), safety=safety)
    result["limits"] = limits_report(safety, relaxed)
    log = result.pop("_log", None)
    if args.plot:
        from lab.plots import tracking_figure

        tracking_figure(log, args.plot, title=f"{args.controller} on {result['robot']}")
    if args.json:
        emit_json(result)
    else:
        print(f"{args.controller} on {result['robot']} ({result['joints']} joints), tip circle  "
              f"T = {result['T'] * 1000:g} ms  uncertainty: "
              f"{'on' if result['uncertainty'] else 'off'}  reference: {result['reference']}")
        _print_cycles(result, safety, relaxed, args.plot)
    return EXIT_SAFE_STOP if "safe_stop" in result else 0


def run(args) -> int:
    from nnctl.common import announce_compile

    announce_compile(getattr(args, "quiet", False))
    from firmware_py.controllers import CONTROLLERS
    from firmware_py.system.setup import default_gains
    from firmware_py.trajectories import TRAJECTORIES
    from lab.force_simulation import FORCE_CONTROLLERS
    from lab.simulate import simulate

    if args.plot:                           # checked before the run, not after it
        from firmware_py import files

        files.check_output(args.plot, "plot", what="figure")
    if args.robot != "puma3" or args.urdf is not None:
        return run_arm(args)
    if args.T is None:
        args.T = 0.005
    if args.controller in FORCE_CONTROLLERS:
        if args.calibration is not None:
            raise ConfigError("calibration", args.calibration, "joint schemes only (the force "
                              "schemes' model is set by the force simulation)")
        return run_force(args)
    if args.trajectory is None:
        raise ConfigError("trajectory", None, "one of " + ", ".join(TRAJECTORIES)
                          + " (required for joint schemes)")
    if args.controller not in CONTROLLERS:
        raise ConfigError("controller", args.controller, "one of " + ", ".join(
            sorted(set(CONTROLLERS) | set(FORCE_CONTROLLERS))))
    if args.trajectory not in TRAJECTORIES:
        raise ConfigError("trajectory", args.trajectory, "one of " + ", ".join(TRAJECTORIES))
    if args.cycles < 1:
        raise ConfigError("cycles", args.cycles, "an integer >= 1")
    T = check_positive("T", args.T)
    chapter = CONTROLLERS[args.controller][1]
    gains = gains_from_args(args, default_gains(chapter))
    options = {}
    for name in ("gamma", "beta", "ct_eval", "eta", "alpha", "hidden", "inputs", "taps", "init",
                 "seed", "signal", "bound", "recurrent"):
        v = getattr(args, name)
        if v is not None:
            options[name] = v
    friction = (5.0, 8.0) if args.friction == "thesis" else (0.5, 0.8)
    model = None
    if args.calibration is not None:
        from firmware_py import calibration_file as cf

        # a bad file, or one of another robot: named error, exit 2
        model = cf.load(args.calibration, robot_id=cf.SIMULATED_ROBOT).robot_params()
    from firmware_py.controllers.neural import safe_start
    from firmware_py.safety import limits_report, robot_limits, run_safety

    relaxed = bool(args.no_limits)
    safety = run_safety(robot_limits(model), relaxed=relaxed)
    if not relaxed:
        options = safe_start(args.controller, options)
    try:
        result = simulate(args.controller, args.trajectory, gains=gains, cycles=args.cycles, T=T,
                          uncertainty=not args.no_uncertainty, friction=friction,
                          options=options or None, keep_log=bool(args.plot), model=model,
                          safety=safety)
    except TypeError as exc:  # an option the scheme does not take
        name = str(exc).split("got an unexpected keyword argument ")[-1].strip("'\"")
        raise ConfigError("option", "--" + name.replace("_", "-"),
                          f"an option that '{args.controller}' takes") from None
    log = result.pop("_log", None)
    result["limits"] = limits_report(safety, relaxed)
    if args.plot:
        from lab.plots import tracking_figure

        from firmware_py.trajectories import make

        tracking_figure(log, args.plot, title=f"{args.controller} on {args.trajectory}",
                        cycle_s=make(args.trajectory, chapter).cycle)
    if args.json:
        emit_json(result)
    else:
        print(f"{args.controller} on {args.trajectory}  T = {T * 1000:g} ms  "
              f"uncertainty: {'on' if result['uncertainty'] else 'off'}  "
              f"reference: {result['reference']}")
        _print_cycles(result, safety, relaxed, args.plot)
        from nnctl.common import print_verdict

        print_verdict(result, f"offline simulation T = {T * 1000:g} ms")
    return EXIT_SAFE_STOP if "safe_stop" in result else 0


def _print_cycles(result, safety, relaxed, plot) -> None:
    """The per-cycle table and the limits / peak / safe-stop / plot lines of a tracking run."""
    from firmware_py.safety import limits_line, peak_line

    print(f"{'cycle':>5}  {'E_p (rad^2)':>14}  {'E_v (rad/s)^2':>14}  {'E_c (m^2)':>14}")
    for i, c in enumerate(result["cycles"], 1):
        print(f"{i:>5}  {c['E_p']:>14.6g}  {c['E_v']:>14.6g}  {c['E_c']:>14.6g}")
    print(limits_line(safety, relaxed))
    print(peak_line(result["peak_torque"]))
    if "safe_stop" in result:
        print("SAFE STOP:", result["safe_stop"])
    if plot:
        print("plot:", plot)
