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

# Modules of nnctl that provide a subcommand, in help order.
SUBCOMMANDS = ["simulate", "reproduce", "stability", "sweep", "bench", "plot", "emulate", "hil",
               "calibrate", "run"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nnctl",
        description="Neural-network robot controllers (Jung 1996, PUMA 560 links 1-3): "
        "simulation, reproduction, HIL and deployment.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"nnctl.{name}")
        except ModuleNotFoundError as exc:  # a subcommand not built yet must not break the others
            if exc.name == f"nnctl.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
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
