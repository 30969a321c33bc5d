"""``nnctl calibrate PROCEDURE``: run one calibration procedure, update the calibration file."""
from __future__ import annotations


from nnctl.common import emit_json
from nnctl.names import CALIBRATION_PROCEDURES
from firmware_py.errors import ConfigError


def register(sub):
    p = sub.add_parser("calibrate", help="calibrate encoders, amplifiers, F/T sensor, tool, payload",
                       description="Run one calibration procedure against a freshly started "
                       "emulator (hidden imperfections drawn from --emulator-seed) through the "
                       "real drivers, and write its values with their uncertainties into the "
                       "calibration file (atomically; other sections are kept).")
    p.add_argument("procedure", help="one of " + ", ".join(CALIBRATION_PROCEDURES))
    p.add_argument("--transport", default="virtual", help="virtual (default) or socketcand")
    p.add_argument("--out", required=True, help="calibration file to create or update (TOML)")
    p.add_argument("--emulator-seed", type=int, default=0,
                   help="seed of the emulator's hidden imperfections (default 0)")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from firmware_py import calibration_file as cf
    from hil.calibration_campaign import PROCEDURES, robot_id
    from hil.calibration_campaign import run as run_procedure

    if args.procedure not in PROCEDURES:
        raise ConfigError("procedure", args.procedure, "one of " + ", ".join(PROCEDURES))
    if args.imperfections not in ("default", "none"):
        raise ConfigError("imperfections", args.imperfections, "default or none")
    rid = robot_id(args.emulator_seed, args.imperfections)
    cal = cf.load_or_new(args.out, rid)      # refuses a corrupt / foreign file before running
    from nnctl.common import announce_compile
    from nnctl.progress import Bar, enabled, watch

    announce_compile(args.json or args.quiet)
    bar = Bar(f"calibrate {args.procedure}", unit="s",
              on=enabled(args.json or args.quiet))
    with watch(bar):                         # no per-step count: the elapsed time ticks
        rows = run_procedure(args.procedure, cal, seed=args.emulator_seed,
                             transport=args.transport, imperfections=args.imperfections)
    cf.save(cal, args.out)                   # only now: an interrupted run leaves the old file
    ok = all(r["ok"] is not False for r in rows)
    if args.json:
        emit_json({"procedure": args.procedure, "robot_id": rid, "out": args.out, "ok": ok,
                   "values": rows})
    else:
        print(f"{args.procedure} ({rid}) -> {args.out}")
        for r in rows:
            hid = "" if r["hidden"] is None else f"  hidden {r['hidden']:.6g}"
            flag = "" if r["ok"] is None else ("  ok" if r["ok"] else "  OUT OF TOLERANCE")
            print(f"  {r['name']:<24} {r['estimate']:>14.6g}{hid}  tol {r['tolerance']:.3g}{flag}")
    return 0 if ok else 1
