"""``nnctl hil``: the executive with the real CAN (and serial) drivers against the emulator."""
from __future__ import annotations

import sys

from nnctl import names
from nnctl.common import (add_arm_args, arm_home, add_gain_args, emit_json, finite_float,
                          gains_from_args)
from firmware_py.errors import ConfigError

EXIT_SAFE_STOP = 4      # the safety layer stopped the run (nnctl run, hil and bench alike)
EXIT_DATA = 6           # the run ended, but its telemetry or CAN log is incomplete (as nnctl run)


def exit_code(r: dict) -> int:
    """4 after a safe stop; else 6 if the telemetry or the CAN log lost records (the reason is
    in telemetry_error / can_log_error); else 0 (docs/reliability.md)."""
    if "safe_stop" in r:
        return EXIT_SAFE_STOP
    if r.get("telemetry_complete") is False or r.get("can_log_complete") is False:
        return EXIT_DATA
    return 0


def register(sub):
    p = sub.add_parser("hil", help="hardware-in-the-loop run against the emulator",
                       description="Start the emulator process, run the controller through the "
                       "CAN drives (CiA 402 PDOs) against it, print tracking metrics plus loop "
                       "and bus statistics, shut everything down.")
    p.add_argument("--controller", help="scheme: " + ", ".join(names.JOINT_CONTROLLERS) +
                   " (required unless --scenario)")
    p.add_argument("--trajectory", help="one of " + ", ".join(names.TRAJECTORIES) +
                   " (required unless --scenario)")
    add_gain_args(p)
    p.add_argument("--cycles", type=int, default=2, help="trajectory cycles to run (default 2)")
    p.add_argument("--rate", type=finite_float, default=None,
                   help="control rate, Hz (default 200; --robot panda 1000, as nnctl simulate)")
    p.add_argument("--transport", default="socketcand", help="socketcand (default), slcan or virtual")
    p.add_argument("--clock", default=None,
                   help="lockstep (default) or realtime (the default with --scenario)")
    p.add_argument("--can-log", default=None, metavar="FILE.blf|.asc",
                   help="log every CAN frame with python-can's can.Logger (format by suffix)")
    p.add_argument("--seed", type=int, default=0, help="seed of the emulator's imperfections")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate (default 1 Mbit/s)")
    p.add_argument("--ft", action="store_true", help="also open and tare the serial F/T sensor")
    p.add_argument("--ft-baud", type=int, default=921_600,
                   help="F/T sensor baud rate on the host side (default 921600; implies --ft)")
    p.add_argument("--node-ids", default=None,
                   help="CAN node ids of joints 1..n (default 1,2,3; an n-joint arm 1..n)")
    add_arm_args(p, "n CiA 402 drives of the emulator")
    p.add_argument("--channel", default=None,
                   help="attach to a running bus instead of starting the emulator: the SLCAN "
                        "tty, or HOST:PORT of a socketcand server")
    p.add_argument("--ft-port", default=None, help="the F/T sensor's tty when attaching")
    p.add_argument("--no-uncertainty", action="store_true", help="plant = nominal model")
    p.add_argument("--calibration", default=None, metavar="CALIB.toml",
                   help="calibration file (nnctl calibrate): encoder zero offsets, amplifier "
                        "gains and offsets for the drivers; identified payload and friction for "
                        "the model-based controllers; with --scenario also the tool's mass and "
                        "CoG (F/T tool-gravity compensation)")
    p.add_argument("--sync-offset", type=finite_float, default=0.0, metavar="S",
                   help="predict each sample S seconds ahead, to when its torque acts "
                        "(real-time clock: ~0.0008; docs/schemes.md, 'Actuation latency')")
    p.add_argument("--eta", type=finite_float, default=None,
                   help="NN schemes: update rate (scheme default; overrides --config's nn.eta)")
    p.add_argument("--alpha", type=finite_float, default=None,
                   help="NN schemes: momentum (overrides --config's nn.alpha)")
    p.add_argument("--no-limits", action="store_true",
                   help="run without the robot's joint, speed, following-error and "
                        "plausibility limits and with the thesis's zero NN start; the torque "
                        "stays clamped to the drives' range before the codec (said in the output)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--telemetry", default=None, metavar="FILE.mcap|FILE.csv",
                   help="per-cycle telemetry log (docs/deploy.md columns; overrides --config's "
                        "[telemetry] path)")
    p.add_argument("--live", action="store_true",
                   help="stream the telemetry live to Foxglove through a WebSocket server on "
                        "127.0.0.1 (extra live: foxglove-sdk)")
    p.add_argument("--live-port", type=int, default=8765,
                   help="port of the --live server (default 8765; 0: any free port)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar (there is none either when stdout is not a terminal)")
    p.add_argument("--faults", default=None, metavar="SCENARIO.toml",
                   help="fault campaign: one episode per [[fault]] of the scenario "
                        "(docs/reliability.md); 'random' with --duration: soak")
    p.add_argument("--duration", type=finite_float, default=None, metavar="S",
                   help="soak: random faults for S seconds of wall time")
    p.add_argument("--scenario", default=None, metavar="fig-8.15|fig-8.16",
                   help="the 8.2.6 PUMA force experiment (raic on a hidden surface; "
                        "docs/hil.md): replaces --controller/--trajectory")
    p.add_argument("--conditions", default=None, choices=("firmware", "thesis"),
                   help="--scenario: the world (hidden surface, approach; hil/scenarios.py): "
                        "firmware (default, as published) or thesis (docs/hil.md)")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="--scenario: force/position plot")
    p.add_argument("--tool", default=None, metavar="KG,X,Y,Z|seed",
                   help="--scenario: a tool on the emulator's F/T sensor (mass kg, CoG m in the "
                        "sensor frame; 'seed': the one nnctl calibrate tool --emulator-seed SEED "
                        "identifies); default none. --calibration's tool values compensate it")
    p.add_argument("--config", default=None, metavar="DEPLOY.toml",
                   help="deployment file (firmware_py.config, examples/deploy.toml): controller, "
                        "gains, eta, limits and recovery, drivers, calibration, telemetry, "
                        "[faults]; a flag left at its default takes the file's value")
    p.set_defaults(func=run)


# flag -> key of DeploymentConfig.hil_options() (a flag at its parser default takes the file's)
_CONFIG_FLAGS = {"controller": "controller", "trajectory": "trajectory", "cycles": "cycles",
                 "rate": "rate", "transport": "transport", "bitrate": "bitrate", "ft": "ft",
                 "ft_baud": "ft_baud", "ft_port": "ft_port", "channel": "channel",
                 "faults": "faults", "duration": "duration", "seed": "seed"}
_FLAG_DEFAULTS = {"controller": None, "trajectory": None, "cycles": 2, "rate": None,
                  "transport": "socketcand", "bitrate": 1_000_000, "ft": False,
                  "ft_baud": 921_600, "ft_port": None, "channel": None, "faults": None,
                  "duration": None, "seed": 0}


def apply_config(args) -> dict:
    """Fill ``args`` from ``--config`` (flags given on the command line win); returns the
    run_hil keywords with no flag: safety, telemetry_path, options, gains, calibration."""
    from firmware_py.config import load_config

    cfg = load_config(args.config)             # a bad file: ConfigError naming the field
    opts = cfg.hil_options()
    for flag, key in _CONFIG_FLAGS.items():
        if getattr(args, flag, None) == _FLAG_DEFAULTS[flag] and opts.get(key) is not None:
            setattr(args, flag, opts[key])
    if args.node_ids is None:
        args.node_ids = ",".join(map(str, opts["node_ids"]))
    if opts["uncertainty"] is False:
        args.no_uncertainty = True
    if not args.sync_offset and cfg.controller.sync_offset:   # the file's, unless the flag is given
        args.sync_offset = cfg.controller.sync_offset
    extra = {"safety": opts["safety"], "telemetry_path": opts["telemetry_path"],
             "options": opts.get("options"), "robot_id": cfg.robot.id, "config": cfg}
    if args.gains is None and args.kp is None and args.kd is None and opts["gains"] is not None:
        extra["gains"] = opts["gains"]
    cal = opts["calibration"]
    if cal is not None and args.calibration is None:
        if cal.lower().endswith(".toml"):
            args.calibration = cal
        else:                                  # a JSON drive calibration
            from firmware_py.system.builder import drive_calibration_json

            extra["calibration"] = drive_calibration_json(cal)
    return extra


def _nn_options(args) -> dict | None:
    """Controller options: the config file's, then --eta/--alpha (for the schemes that learn)."""
    opts = dict(args._config.get("options") or {})
    for k in ("eta", "alpha"):
        v = getattr(args, k, None)
        if v is not None:
            opts[k] = v
    return opts or None


def run_faults(args, gains) -> int:
    import math

    from hil import fault_campaign as campaign
    from hil import faults as hf

    rate = args.rate
    if not math.isfinite(rate) or not 1 <= rate <= 10_000:
        raise ConfigError("rate", rate, "a control rate in 1..10000 Hz")
    kw = dict(controller=args.controller, trajectory=args.trajectory, cycles=args.cycles,
              rate=rate, transport=args.transport, clock=args.clock, gains=gains,
              safety=getattr(args, "_config", {}).get("safety"))
    progress = None if args.json else (lambda ln: print(
        f"{ln['kind']:<18} injected {ln.get('injected')!s:>5}  detected {ln['detected']!s:<5} "
        f"{ln['reaction']:<10} {ln['reason']:<17} recovered {ln['recovered']}", flush=True))
    if args.duration is not None:
        from nnctl.common import check_seconds

        check_seconds("duration", args.duration, 0.0, 86_400.0)   # a soak of at most a day
        r = campaign.run_soak(args.duration, seed=args.seed, progress=progress, **kw)
    else:
        if args.faults is None or args.faults == "random":
            raise ConfigError("faults", args.faults, "a scenario file (or --duration for a soak)")
        sc = hf.load_scenario(args.faults, 1.0 / rate)
        r = campaign.run_campaign(sc, seed=args.seed, progress=progress, **kw)
    if args.json:
        emit_json(r)
    else:
        print(f"crashes {r['crashes']}, hangs {r['hangs']}, telemetry cycles lost "
              f"{r['telemetry_cycles_lost']}, all detected {r['all_detected']}, "
              f"all as documented {r['all_as_documented']}")
    if r["crashes"] or r["hangs"]:
        return 1
    return EXIT_DATA if r["telemetry_cycles_lost"] else 0   # lost records: 6, as a single run


def run(args) -> int:
    try:
        return _run(args)
    finally:
        from hil.emulator_process import discard_started

        discard_started()       # the emulator prestarted below, if the run never took it


def _run(args) -> int:
    from nnctl.common import announce_compile

    if args.scenario is not None:
        from nnctl.scenario import run_cli

        announce_compile(getattr(args, "quiet", False))
        return run_cli(args)
    if getattr(args, "tool", None) is not None:
        raise ConfigError("tool", args.tool, "a tool only with --scenario (the force runs)")
    if getattr(args, "conditions", None) is not None:
        raise ConfigError("conditions", args.conditions, "only with --scenario (the force runs)")
    args.clock = args.clock or "lockstep"
    args._config = apply_config(args) if getattr(args, "config", None) else {}
    cfg = args._config.get("config")
    if args.robot != "puma3" or args.urdf is not None or \
            (cfg is not None and cfg.robot.urdf is not None):
        from hil.emulator_process import prestart

        if args.channel is None and args.transport in ("socketcand", "slcan"):
            prestart()
        announce_compile(getattr(args, "quiet", False))
        return _run_arm(args)
    if args.rate is None:
        args.rate = 200.0
    if args.node_ids is None:
        args.node_ids = "1,2,3"
    if args._config and args.clock == "lockstep":     # simulated time: no wall-clock watchdog
        args._config["safety"] = args._config["safety"].with_(watchdog_timeout=None)
    if args.faults is None and args.duration is None and args.channel is None and \
            args.transport in ("socketcand", "slcan"):
        from hil.emulator_process import prestart

        prestart()      # the emulator starts up while we import and plan (hil.harness.run)
        from firmware_py._jit import start_helper

        start_helper("firmware_py.executive.cycle")   # first run: a second process compiles
        # the executive's kernels while this one compiles the controller's (docs/executive.md)
    announce_compile(getattr(args, "quiet", False))
    from firmware_py.controllers import CONTROLLERS
    from firmware_py.system.setup import default_gains
    from firmware_py.trajectories import TRAJECTORIES
    from hil.emulator_process import HilError
    from hil.runner import run_hil

    if args.controller not in CONTROLLERS:
        raise ConfigError("controller", args.controller, "one of " + ", ".join(sorted(CONTROLLERS)))
    if args.trajectory not in TRAJECTORIES:
        raise ConfigError("trajectory", args.trajectory, "one of " + ", ".join(TRAJECTORIES))
    gains = args._config.get("gains") or \
        gains_from_args(args, default_gains(CONTROLLERS[args.controller][1]))
    try:
        node_ids = tuple(int(x) for x in args.node_ids.split(","))
    except ValueError:
        raise ConfigError("node-ids", args.node_ids, "three comma-separated node ids 1..127") from None
    if args.faults is not None or args.duration is not None:
        return run_faults(args, gains)
    calibration, torque_offset, model = args._config.get("calibration"), None, None
    if args.calibration is not None:
        from firmware_py import calibration_file as cf

        # a bad file, or one of another robot: named error, exit 2
        cal = cf.load(args.calibration, robot_id=_robot_id(args))
        calibration, torque_offset = cal.drive_calibration(), cal.torque_offset()
        model = cal.robot_params()            # identified payload/friction (nominal if none)
    safety, relaxed, source = _limits(args, model)
    options = _nn_options(args)
    if not relaxed:
        from firmware_py.controllers.neural import safe_start

        options = safe_start(args.controller, options)
    elif options is None:
        options = {}            # the thesis's zero start (not the builder's safe start)
    if args.live and not args.json and args.live_port:
        print(f"live: ws://127.0.0.1:{args.live_port} (Foxglove: Open connection)", flush=True)
    from nnctl.progress import Bar, enabled

    bar = Bar(f"{args.controller} on {args.trajectory}", unit="cycle",
              on=enabled(args.quiet or args.json))
    try:
        r = run_hil(args.controller, args.trajectory, cycles=args.cycles, rate=args.rate,
                    transport=args.transport, clock=args.clock, can_log=args.can_log,
                    gains=gains, seed=args.seed, imperfections=args.imperfections,
                    uncertainty=not args.no_uncertainty, bitrate=args.bitrate, ft=args.ft,
                    node_ids=node_ids, channel=args.channel, ft_port=args.ft_port,
                    ft_baud=args.ft_baud, calibration=calibration,
                    torque_offset=torque_offset, model=model, sync_offset=args.sync_offset,
                    safety=safety,
                    telemetry_path=args.telemetry or args._config.get("telemetry_path"),
                    live_port=args.live_port if args.live else None,
                    options=options, config=args._config.get("config"),
                    progress=bar.set)
    except HilError as exc:
        print(f"nnctl hil: error: {exc}", file=sys.stderr)
        return 1
    except TypeError as exc:  # an option the scheme does not take (as nnctl simulate)
        if "unexpected keyword argument" not in str(exc):
            raise
        name = str(exc).split("got an unexpected keyword argument ")[-1].strip("'\"")
        raise ConfigError("option", "--" + name.replace("_", "-"),
                          f"an option that '{args.controller}' takes") from None
    finally:
        bar.close()
    r["limits"].update(relaxed=relaxed, source=source)
    return _report(args, r, relaxed, source)           # as nnctl run (docs/reliability.md)


def _arm_setup(args, urdf, cfg=None):
    """The n-joint run (firmware_py.system.setup.ArmRunSetup) of --robot / --urdf / a config's
    robot.urdf, with nnctl simulate --robot's gains, eta, circle and period."""
    from firmware_py.system.setup import ArmRunSetup
    from nnctl.simulate import _unit_gains

    if args.trajectory not in (None, "circle"):
        raise ConfigError("trajectory", args.trajectory, "circle (the tip circle of an n-joint "
                          "arm)")
    for flag in ("calibration", "faults", "duration", "sync_offset", "ft_port", "can_log"):
        if getattr(args, flag, None) not in (None, False, 0.0):
            raise ConfigError(flag.replace("_", "-"), getattr(args, flag),
                              "unset for an n-joint arm (a 3-link option)")
    if args.ft:
        raise ConfigError("ft", True, "off for an n-joint arm (the F/T sensor and force "
                          "control are of the 3-link arm)")
    if args.cycles < 1:
        raise ConfigError("cycles", args.cycles, "an integer >= 1")
    home = arm_home(args)
    rob = getattr(cfg, "robot", None)
    if home is None and rob is not None and rob.urdf is not None and rob.home is not None:
        home = list(rob.home)                 # the config's circle (flags win)
    radius = args.radius
    if radius is None and rob is not None and rob.urdf is not None:
        radius = rob.radius
    kp, kd = _unit_gains(args)
    options = _nn_options(args) or {}
    if not args.no_limits:     # the NN schemes' safe start in every limited run, as for 3 links
        from firmware_py.controllers.neural import safe_start

        options = safe_start(args.controller, options)
    T = None if args.rate is None else 1.0 / args.rate
    if args.rate is not None and not 1 <= args.rate <= 10_000:
        raise ConfigError("rate", args.rate, "a control rate in 1..10000 Hz")
    return ArmRunSetup(args.controller, robot=None if urdf else args.robot, urdf=urdf,
                       kp=kp, kd=kd, cycles=args.cycles, T=T, options=options, home=home,
                       radius=radius)


def _run_arm(args) -> int:
    """``nnctl hil --robot puma560|panda`` / ``--urdf`` / a config with robot.urdf: the emulator
    with n CiA 402 drives of that arm, the same builder, executive and safety layer sized n."""
    import os

    from firmware_py import limits
    from firmware_py.config import validate
    from firmware_py.model import robots
    from firmware_py.safety import run_safety
    from hil.emulator_process import HilError
    from hil.runner import run_hil

    cfg = args._config.get("config")
    if cfg is not None and cfg.robot.urdf is not None:
        urdf = cfg.robot.urdf
    elif args.urdf is not None:
        if args.robot != "puma3":
            raise ConfigError("urdf", args.urdf, "either --robot or --urdf, not both")
        urdf = args.urdf
    else:
        urdf = None
    setup = _arm_setup(args, urdf, cfg)
    n = setup.n
    if args.node_ids is None:
        node_ids = tuple(range(1, n + 1))
    else:
        try:
            node_ids = tuple(int(x) for x in args.node_ids.split(","))
        except ValueError:
            raise ConfigError("node-ids", args.node_ids, f"{n} comma-separated node ids "
                              "1..127") from None
    rate = 1.0 / setup.T
    if cfg is None:        # the run's deployment config: the arm's URDF, n drives
        path = urdf or os.path.join(os.path.dirname(robots.__file__), f"{args.robot}.urdf")
        cfg = validate({"robot": {"id": "emulator", "urdf": path,
                                  "uncertainty": not args.no_uncertainty},
                        "controller": {"name": args.controller, "trajectory": "circle",
                                       "rate_hz": rate, "cycles": args.cycles},
                        "drivers.can": {"interface": args.transport, "bitrate": args.bitrate,
                                        "node_ids": list(node_ids)}},
                       "nnctl hil", bus_timing=args.clock == "realtime")
    relaxed = bool(args.no_limits)
    safety = run_safety(limits.arm_limits(setup.arm), relaxed=True) if relaxed else None
    from nnctl.progress import Bar, enabled

    bar = Bar(f"{args.controller} on {setup.name}", unit="cycle",
              on=enabled(args.quiet or args.json))
    try:
        r = run_hil(args.controller, None, cycles=args.cycles, rate=rate,
                    transport=args.transport, clock=args.clock, seed=args.seed,
                    imperfections=args.imperfections, uncertainty=not args.no_uncertainty,
                    bitrate=args.bitrate, node_ids=node_ids, channel=args.channel,
                    safety=safety, setup=setup, config=cfg,
                    telemetry_path=args.telemetry or args._config.get("telemetry_path"),
                    live_port=args.live_port if args.live else None, progress=bar.set)
    except HilError as exc:
        print(f"nnctl hil: error: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    source = "config" if args._config.get("config") is not None else "urdf"
    r["limits"].update(relaxed=relaxed, source=source)
    r["bus"]["warnings"] = [w for w in cfg.warnings if w.startswith("drivers.can")]
    return _report(args, r, relaxed, source)


def _report(args, r, relaxed, source) -> int:
    """Print the run (text or --json); the exit code (exit_code)."""
    code = exit_code(r)
    if args.json:
        emit_json(r)
        return code
    h, loop, bus = r["hil"], r["loop"], r["bus"]
    arm = f"{r['robot']} ({r['joints']} joints, {r['joints']} nodes)  " if "joints" in r else ""
    print(f"{r['controller']} on {r['trajectory']}  {arm}HIL {h['transport']} {h['clock']}  "
          f"{h['rate_hz']:g} Hz  CAN {h['bitrate'] / 1e6:g} Mbit/s  reference: {r['reference']}")
    print(f"{'cycle':>5}  {'E_p (rad^2)':>14}  {'E_v (rad/s)^2':>14}  {'E_c (m^2)':>14}  "
          f"{'E_p true':>14}")
    true = r.get("cycles_true", [{}] * len(r["cycles"]))
    for i, (c, t) in enumerate(zip(r["cycles"], true), 1):
        print(f"{i:>5}  {c['E_p']:>14.6g}  {c['E_v']:>14.6g}  {c['E_c']:>14.6g}  "
              f"{t.get('E_p', float('nan')):>14.6g}")
    lat = loop["latency_us"]
    print(f"loop: {h['cycles_run']} cycles in {h['wall_s']:.2f} s, missed {loop['missed']} "
          f"(overruns {loop['overruns']}, stale reads {loop['stale_reads']}), latency us "
          f"p50 {lat.get('p50', 0):.0f} p99 {lat.get('p99', 0):.0f} max {lat.get('max', 0):.0f}")
    load = bus["load_pct"]
    print(f"bus: load {load if load is None else round(load, 1)} %, frames lost {bus['frames_lost']}, "
          f"{bus['frames_tx']} sent, {bus['frames_rx']} received")
    for w in bus.get("warnings", ()):
        print("bus:", w)
    from firmware_py.safety import limits_line, peak_line

    print(limits_line(r["limits"], relaxed, source))
    print(peak_line(r["peak_torque"]))
    if r.get("telemetry_complete") is False:
        print("telemetry: INCOMPLETE:", r.get("telemetry_error"))
    if r.get("can_log_complete") is False:
        print(f"can log: INCOMPLETE ({r.get('can_log')}): {r.get('can_log_error')}; "
              f"{r.get('can_log_frames_dropped')} frames not logged")
    if "safe_stop" in r:
        print("SAFE STOP:", r["safe_stop"])
    from nnctl.common import print_verdict

    print_verdict(r, f"HIL {h['transport']} {h['clock']} {h['rate_hz']:g} Hz")
    return code


def _robot_id(args):
    """The robot a calibration file must belong to: the config's robot.id, else the emulator
    this run starts (hil.calibration_campaign.robot_id of --seed / --imperfections)."""
    cfg_id = args._config.get("robot_id")
    if cfg_id is not None:
        return cfg_id
    if args.channel is not None:
        raise ConfigError("calibration", args.calibration, "a --config whose robot.id names the "
                          "attached robot (the file's robot_id cannot be checked otherwise)")
    from hil.calibration_campaign import robot_id

    return robot_id(args.seed, args.imperfections)


def _limits(args, model):
    """(SafetyConfig, relaxed, source) of this run: the config's [limits], else the robot's
    defaults (firmware_py.safety.run_safety); --no-limits relaxes either."""
    from firmware_py.safety import robot_limits, run_safety

    if args.no_limits:
        return run_safety(robot_limits(model), relaxed=True), True, "robot"
    if args._config.get("safety") is not None:
        return args._config["safety"], False, "config"
    return run_safety(robot_limits(model), realtime=args.clock == "realtime"), False, "robot"
