"""``nnctl hil``: the executive with the real CAN (and serial) drivers against the emulator."""
from __future__ import annotations

import sys

from firmware_py.cli.common import add_gain_args, emit_json, finite_float, gains_from_args
from firmware_py.controllers import CONTROLLERS
from firmware_py.errors import ConfigError
from firmware_py.trajectories import TRAJECTORIES


def register(sub):
    p = sub.add_parser("hil", help="hardware-in-the-loop run against the emulator",
                       description="Start the emulator process, run the controller through the "
                       "CAN drives (CiA 402 PDOs) against it, print tracking metrics plus loop "
                       "and bus statistics, shut everything down.")
    p.add_argument("--controller", required=True, help="scheme: " + ", ".join(sorted(CONTROLLERS)))
    p.add_argument("--trajectory", required=True, help="one of " + ", ".join(TRAJECTORIES))
    add_gain_args(p)
    p.add_argument("--cycles", type=int, default=2, help="trajectory cycles to run (default 2)")
    p.add_argument("--rate", type=finite_float, default=200.0, help="control rate, Hz (default 200)")
    p.add_argument("--transport", default="socketcand", help="socketcand (default), slcan or virtual")
    p.add_argument("--clock", default="lockstep", help="lockstep (default) or realtime")
    p.add_argument("--can-log", default=None, metavar="FILE.blf|.asc",
                   help="log every CAN frame with python-can's can.Logger (format by suffix)")
    p.add_argument("--seed", type=int, default=0, help="seed of the emulator's imperfections")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate (default 1 Mbit/s)")
    p.add_argument("--ft", action="store_true", help="also open and tare the serial F/T sensor")
    p.add_argument("--ft-baud", type=int, default=921_600,
                   help="F/T sensor baud rate on the host side (default 921600; implies --ft)")
    p.add_argument("--node-ids", default="1,2,3", help="CAN node ids of joints 1,2,3 (default 1,2,3)")
    p.add_argument("--channel", default=None,
                   help="attach to a running bus instead of starting the emulator: the SLCAN "
                        "tty, or HOST:PORT of a socketcand server")
    p.add_argument("--ft-port", default=None, help="the F/T sensor's tty when attaching")
    p.add_argument("--no-uncertainty", action="store_true", help="plant = nominal model")
    p.add_argument("--calibration", default=None, metavar="CALIB.toml",
                   help="calibration file (nnctl calibrate): encoder zero offsets, amplifier "
                        "gains and offsets for the drivers")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--faults", default=None, metavar="SCENARIO.toml",
                   help="fault campaign: one episode per [[fault]] of the scenario "
                        "(docs/reliability.md); 'random' with --duration: soak")
    p.add_argument("--duration", type=finite_float, default=None, metavar="S",
                   help="soak: random faults for S seconds of wall time")
    p.set_defaults(func=run)


def run_faults(args, gains) -> int:
    import math

    from hil import faults as hf

    rate = args.rate
    if not math.isfinite(rate) or not 1 <= rate <= 10_000:
        raise ConfigError("rate", rate, "a control rate in 1..10000 Hz")
    kw = dict(controller=args.controller, trajectory=args.trajectory, cycles=args.cycles,
              rate=rate, transport=args.transport, clock=args.clock, gains=gains)
    progress = None if args.json else (lambda ln: print(
        f"{ln['kind']:<18} injected {ln.get('injected')!s:>5}  detected {ln['detected']!s:<5} "
        f"{ln['reaction']:<10} {ln['reason']:<17} recovered {ln['recovered']}", flush=True))
    if args.duration is not None:
        if not (args.duration > 0):
            raise ConfigError("duration", args.duration, "a number of seconds > 0")
        r = hf.run_soak(args.duration, seed=args.seed, progress=progress, **kw)
    else:
        if args.faults is None or args.faults == "random":
            raise ConfigError("faults", args.faults, "a scenario file (or --duration for a soak)")
        sc = hf.load_scenario(args.faults, 1.0 / rate)
        r = hf.run_campaign(sc, seed=args.seed, progress=progress, **kw)
    if args.json:
        emit_json(r)
    else:
        print(f"crashes {r['crashes']}, hangs {r['hangs']}, telemetry cycles lost "
              f"{r['telemetry_cycles_lost']}, all detected {r['all_detected']}, "
              f"all as documented {r['all_as_documented']}")
    return 0 if r["crashes"] == 0 and r["hangs"] == 0 else 1


def run(args) -> int:
    from hil.runner import HilError, run_hil
    from hil.simulation import default_gains

    if args.controller not in CONTROLLERS:
        raise ConfigError("controller", args.controller, "one of " + ", ".join(sorted(CONTROLLERS)))
    if args.trajectory not in TRAJECTORIES:
        raise ConfigError("trajectory", args.trajectory, "one of " + ", ".join(TRAJECTORIES))
    gains = gains_from_args(args, default_gains(CONTROLLERS[args.controller][1]))
    try:
        node_ids = tuple(int(x) for x in args.node_ids.split(","))
    except ValueError:
        raise ConfigError("node-ids", args.node_ids, "three comma-separated node ids 1..127") from None
    if args.faults is not None or args.duration is not None:
        return run_faults(args, gains)
    calibration = torque_offset = None
    if args.calibration is not None:
        from calibration import file as cf

        cal = cf.load(args.calibration)       # a bad file: named error, exit 2
        calibration, torque_offset = cal.drive_calibration(), cal.torque_offset()
    try:
        r = run_hil(args.controller, args.trajectory, cycles=args.cycles, rate=args.rate,
                    transport=args.transport, clock=args.clock, can_log=args.can_log,
                    gains=gains, seed=args.seed, imperfections=args.imperfections,
                    uncertainty=not args.no_uncertainty, bitrate=args.bitrate, ft=args.ft,
                    node_ids=node_ids, channel=args.channel, ft_port=args.ft_port,
                    ft_baud=args.ft_baud, calibration=calibration,
                    torque_offset=torque_offset)
    except HilError as exc:
        print(f"nnctl hil: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        emit_json(r)
        return 0
    h, loop, bus = r["hil"], r["loop"], r["bus"]
    print(f"{r['controller']} on {r['trajectory']}  HIL {h['transport']} {h['clock']}  "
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
    if "safe_stop" in r:
        print("SAFE STOP:", r["safe_stop"])
    return 0
