"""``nnctl``: the command-line entry point.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` to a callable ``(args) -> int``. Bad input raises
:class:`firmware_py.errors.ConfigError`; it is printed as one line naming the field and the
allowed values, and the exit status is 2 (as argparse does for its own usage errors).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from firmware_py.errors import ConfigError

# The subcommands, in help order, with their one-line help: each lives in its own module
# ``nnctl.NAME``, imported only when that subcommand runs (``nnctl run`` on the robot PC must not
# load the lab or the emulated world; ``nnctl --help`` imports none of them).
SUBCOMMANDS = {
    "simulate": "simulate one controller on one trajectory",
    "reproduce": "reproduce a table or figure of the thesis",
    "stability": "stability bounds of the force controllers (thesis 7.9, 8.2)",
    "sweep": "parameter sweep (local pool or Ray), resumable, to CSV/Parquet",
    "bench": "benchmark controllers, plant and the real-time loop",
    "plot": "standard figures from a telemetry log (CSV or MCAP)",
    "emulate": "run the HIL emulator (CAN drives + F/T sensor)",
    "hil": "hardware-in-the-loop run against the emulator",
    "calibrate": "calibrate encoders, amplifiers, F/T sensor, tool, payload",
    "run": "run the controller on the robot from a deployment config",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (None: every one, for the docs)."""
    parser = argparse.ArgumentParser(
        prog="nnctl",
        description="Neural-network robot controllers (Jung 1996, PUMA 560 links 1-3): "
        "simulation, reproduction, HIL and deployment.",
    )
    from firmware_py import __version__

    parser.add_argument("--version", action="version", version=f"nnctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, text in SUBCOMMANDS.items():
        if command is None or name == command:
            importlib.import_module(f"nnctl.{name}").register(sub)
        else:
            sub.add_parser(name, help=text)      # listed in --help; never parsed
    return parser


def _command(argv) -> str:
    """The subcommand named in ``argv`` ("" if none: the top-level parser handles it)."""
    for a in argv:
        if a in SUBCOMMANDS:
            return a
        if not a.startswith("-"):
            return ""
    return ""


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"nnctl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"nnctl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
