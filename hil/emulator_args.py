"""The emulator's command-line arguments (``python -m hil.emulator``, ``nnctl emulate``).

Kept apart from :mod:`hil.emulator` so that ``nnctl emulate --help`` imports neither numpy nor
numba: this module imports only argparse. The surface kinds and stiffness profiles are listed
statically; ``tests/test_cli_fast.py`` checks them against :mod:`hil.environment`.
"""
from __future__ import annotations

import argparse

# hil.environment.ALL_SURFACES and PROFILES
ALL_SURFACES = ("flat", "tilted", "crack", "sine", "curved")
PROFILES = ("7.43", "7.85", "7.93", "8.45")
# hil.emulator_core.ROBOTS (tests/test_emulator_n.py checks they agree)
ROBOTS = ("puma3", "puma560", "panda")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--transport", default="socketcand",
                   help="socketcand, slcan or both (socketcand,slcan); default socketcand")
    p.add_argument("--host", default="127.0.0.1", help="socketcand address (loopback only)")
    p.add_argument("--port", type=int, default=29536,
                   help="socketcand TCP port (default 29536, socketcand's; 0: any free port)")
    p.add_argument("--channel", default="can0", help="socketcand bus name (default can0)")
    p.add_argument("--token-file", default=None,
                   help="socketcand clients must present this file's token (< open can0 TOKEN >;"
                        " default: $NNCTL_SOCKETCAND_TOKEN if set, else no token)")
    p.add_argument("--robot", default="puma3",
                   help="the arm: puma3 (the thesis's 3 links, closed form; default), puma560 "
                        "(6 joints), panda (7): one CiA 402 drive per joint, node ids 1..n")
    p.add_argument("--urdf", default=None, metavar="PATH",
                   help="a serial arm from this URDF instead of --robot (n joints, n drives)")
    p.add_argument("--node-ids", default=None, metavar="ID1,...,IDn",
                   help="CAN node ids of joints 1..n (default 1..n)")
    p.add_argument("--clock", default="lockstep", help="lockstep or realtime")
    p.add_argument("--period", type=float, default=None,
                   help="control period T in s (default: 0.005; panda 0.001, as nnctl simulate)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate (default 1 Mbit/s)")
    p.add_argument("--enforce-timing", choices=["auto", "on", "off"], default="auto",
                   help="serialise frames at the bit rate (auto: on in realtime)")
    p.add_argument("--seed", type=int, default=0, help="seed of the imperfections and noise")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--trajectory", default=None,
                   help="start on this trajectory (q0, qd0 of its first sample)")
    p.add_argument("--chapter", type=int, default=4, help="chapter variant of the trajectory")
    p.add_argument("--q0", default=None,
                   help="initial joint angles q1,...,qn (rad; default 0 for puma3, else the "
                        "arm's home pose)")
    p.add_argument("--qd0", default=None, help="initial joint velocities qd1,...,qdn (rad/s)")
    p.add_argument("--no-uncertainty", action="store_true", help="plant = nominal model")
    p.add_argument("--ft", dest="ft", action="store_true", default=None,
                   help="serve the F/T sensor on a pty (default for puma3; 3-link arm only)")
    p.add_argument("--no-ft", dest="ft", action="store_false")
    p.add_argument("--ft-rate", type=int, default=1000, help="F/T output rate, Hz")
    p.add_argument("--ft-baud", type=int, default=921_600, help="F/T sensor baud rate")
    p.add_argument("--report", default=None, help="write the statistics JSON here on exit")
    p.add_argument("--truth", default=None, help="write the true joint states (.npz) on exit")
    p.add_argument("--truth-capacity", type=int, default=1 << 17,
                   help="SYNCs of true states kept (default 131072)")
    p.add_argument("--exit-on-disconnect", action="store_true",
                   help="exit when the master disconnects")
    p.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="exit when stdin reaches EOF (the parent died)")
    p.add_argument("--rt-priority", type=int, default=0,
                   help="run under SCHED_FIFO at this priority (1..99; 0: normal scheduling)")
    p.add_argument("--busy-poll", action="store_true",
                   help="poll without sleeping while connected (uses a whole CPU)")
    p.add_argument("--faults-json", default=None,
                   help="fault scenario (hil.faults.Scenario JSON) to inject")
    p.add_argument("--tool", default=None, metavar="KG,X,Y,Z",
                   help="a tool on the F/T sensor: mass (kg) and centre of gravity (m, sensor "
                        "frame); its weight is in the sensed wrench (nnctl calibrate tool)")
    add_contact_arguments(p)


def add_contact_arguments(p: argparse.ArgumentParser) -> None:
    """The contact environment in the emulator (hil/environment.py; docs/hil.md)."""

    g = p.add_argument_group("contact environment (hidden from the master)")
    g.add_argument("--contact", default="none",
                   help="surface kind: none (default), " + ", ".join(ALL_SURFACES))
    g.add_argument("--contact-p0", default=None, metavar="X,Y,Z",
                   help="a point of the surface, m (default: the kind's)")
    g.add_argument("--contact-normal", default=None, metavar="NX,NY,NZ",
                   help="surface normal pointing into the environment (the push direction)")
    g.add_argument("--contact-tangent", default=None, metavar="TX,TY,TZ",
                   help="tangent along which the profile varies (crack, sine, curved)")
    g.add_argument("--contact-ke", default="10000",
                   help="stiffness, N/m, or a profile: " + ", ".join(PROFILES))
    g.add_argument("--contact-be", type=float, default=0.0, help="contact damping, N s/m")
    g.add_argument("--contact-radius", type=float, default=1.0,
                   help="curved sheet: radius of curvature, m (default 1)")
    g.add_argument("--contact-centre", type=float, default=0.0,
                   help="tangential coordinate of the curved apex / crack / sine phase, m")
    g.add_argument("--ft-noise-pct", type=float, default=0.0,
                   help="relative F/T noise on the contact force, uniform +-, fraction (0.01 = 1 %%)")
