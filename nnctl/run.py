"""``nnctl run --config robot.toml [--dry-run]``: run the controller on the robot (docs/deploy.md)."""
from __future__ import annotations

from nnctl.common import finite_float


def register(sub):
    p = sub.add_parser("run", help="run the controller on the robot from a deployment config",
                       description="Pre-flight checks, CiA 402 arming, the real-time loop, and a "
                       "clean stop on SIGINT/SIGTERM. Exit codes: 0 done or stopped on request, "
                       "2 bad config, 3 pre-flight failed, 4 safety stop, 5 drive/bus failure, "
                       "6 checkpoint or telemetry not saved as configured "
                       "(docs/reliability.md).")
    p.add_argument("--config", required=True, help="deployment TOML (see examples/deploy.toml)")
    p.add_argument("--dry-run", action="store_true",
                   help="everything except enabling the drives")
    p.add_argument("--waive-rt", action="store_true",
                   help="run even if SCHED_FIFO / mlockall are refused")
    p.add_argument("--duration", type=finite_float, default=None,
                   help="run this many seconds instead of the configured cycles")
    p.set_defaults(func=run)


def run(args) -> int:
    from firmware_py.system import deploy
    from firmware_py.config import load_config

    from nnctl.common import announce_compile

    announce_compile()
    cfg = load_config(args.config)
    for w in cfg.warnings:
        print("warning:", w)
    return deploy.run(cfg, dry_run=args.dry_run, waive_rt=args.waive_rt, duration=args.duration,
                      out=lambda s: print(s, flush=True), restore_signals=False)
