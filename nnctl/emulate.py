"""``nnctl emulate``: the HIL emulator standalone (true plant, drives, F/T sensor; docs/hil.md).

Prints one JSON line with its endpoints (socketcand host/port, SLCAN and F/T pty paths) and
serves until Ctrl-C / SIGTERM. A master that connects starts a new session (plant reset,
drives rebooted). Same options as ``python -m hil.emulator``.
"""
from __future__ import annotations


def register(sub):
    from hil.emulator_args import add_arguments

    p = sub.add_parser("emulate", help="run the HIL emulator (CAN drives + F/T sensor)",
                       description="Emulate the robot: the true plant with sensor and actuator "
                       "imperfections behind CANopen/CiA 402 drives (socketcand server on "
                       "127.0.0.1 and/or SLCAN on a pty) and the serial F/T sensor on a pty.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.emulator import run as run_emulator

    return run_emulator(args)
