"""The HIL emulator process: true plant + drives (CANopen / CiA 402) + F/T sensor behind real
transports. ``nnctl emulate`` / ``python -m hil.emulator`` run it (see :func:`main`).

The parts: :mod:`hil.emulator_core` (:class:`Emulator`: the bus side, clocks, bus model),
:mod:`hil.drive_node` (one drive: the object dictionary of ``drivers/eds/firmware_py_drive.eds``,
the ``canopen`` library's SDO server, NMT, CiA 402, PDOs compiled from the mapping),
:mod:`hil.mechanics` (the plant stepped under the drives' torques, brakes, F/T wrench, true
states), :mod:`hil.emulator_transports` (:func:`serve`, :class:`EmulatorThread`: socketcand,
SLCAN, virtual, F/T pty). This module builds them from the command line and runs the process.

Contact: ``contact`` (e.g. :class:`hil.environment.Environment`; ``nnctl emulate --contact``)
is handed to the plant, which evaluates the contact force in every RK4 stage. The F/T sensor
streams the true contact force in the *sensor frame* (:func:`firmware_py.model.kinematics.sensor_rotation`
of the true joint angles: x along link 3) with a relative noise (``ft_noise_pct``, uniform
+-, per component and sample) and then the sensor's own bias and white noise (tared in free
space by the master). In lockstep it is sampled at each SYNC; in real time the wrench follows
the physics at every event and the sensor free-runs. The hidden truth (surface, k_e) is in
``stats()["contact"]`` and the true force per SYNC in ``truth()["f_contact"]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading

import numpy as np

from firmware_py.errors import ConfigError, check_positive
from drivers.can_timing import check_bitrate
from hil.emulator_core import CLOCKS, TRANSPORTS, Emulator, drive_factory  # noqa: F401
from hil.emulator_transports import EmulatorThread, VirtualPort, serve  # noqa: F401
from hil.imperfections import Imperfections


def _floats3(field: str, text: str | None):
    if text is None:
        return (0.0, 0.0, 0.0)
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(field, text, "three comma-separated numbers") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError(field, text, "three comma-separated finite numbers")
    return v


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
    p.add_argument("--clock", default="lockstep", help="lockstep or realtime")
    p.add_argument("--period", type=float, default=0.005, help="control period T in s")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="CAN bit rate (default 1 Mbit/s)")
    p.add_argument("--enforce-timing", choices=["auto", "on", "off"], default="auto",
                   help="serialise frames at the bit rate (auto: on in realtime)")
    p.add_argument("--seed", type=int, default=0, help="seed of the imperfections and noise")
    p.add_argument("--imperfections", default="default", help="default or none")
    p.add_argument("--trajectory", default=None,
                   help="start on this trajectory (q0, qd0 of its first sample)")
    p.add_argument("--chapter", type=int, default=4, help="chapter variant of the trajectory")
    p.add_argument("--q0", default=None, help="initial joint angles q1,q2,q3 (rad)")
    p.add_argument("--qd0", default=None, help="initial joint velocities (rad/s)")
    p.add_argument("--no-uncertainty", action="store_true", help="plant = nominal model")
    p.add_argument("--ft", dest="ft", action="store_true", default=True,
                   help="serve the F/T sensor on a pty (default)")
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
    from hil.environment import ALL_SURFACES, PROFILES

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


def _tool_from_args(args) -> dict:
    """Imperfection overrides of ``--tool KG,X,Y,Z`` ({} without it)."""
    text = getattr(args, "tool", None)
    if text is None:
        return {}
    try:
        v = [float(x) for x in str(text).split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not all(math.isfinite(x) for x in v) or not 0 < v[0] <= 50:
        raise ConfigError("tool", text, "KG,X,Y,Z: a mass in (0, 50] kg and a centre of gravity (m)")
    return {"tool_mass": v[0], "tool_cog": tuple(v[1:])}


def contact_from_args(args):
    """The Environment of ``--contact ...`` (None for ``none``); ConfigError on bad input."""
    kind = getattr(args, "contact", "none")
    if kind in (None, "none"):
        return None
    from hil.environment import ALL_SURFACES, Environment

    if kind not in ALL_SURFACES:
        raise ConfigError("contact", kind, "none or one of " + ", ".join(ALL_SURFACES))
    ke = args.contact_ke
    try:
        ke = float(ke)
    except (TypeError, ValueError):
        pass                                  # a profile name: Environment checks it
    kw = {}
    for name, attr in (("p0", "contact_p0"), ("normal", "contact_normal"),
                       ("tangent", "contact_tangent")):
        v = getattr(args, attr)
        if v is not None:
            kw[name] = _floats3("contact-" + name, v)
    if kind == "curved":
        kw["radius"] = args.contact_radius
    if kind in ("curved", "crack", "sine"):
        kw["centre"] = args.contact_centre
    try:
        return Environment(kind, ke, args.contact_be, **kw)
    except ConfigError as exc:
        raise ConfigError("contact-" + exc.field.replace("_", "-"), exc.value, exc.allowed) from None


def make_emulator(*, clock="lockstep", period=0.005, q0=(0.0, 0.0, 0.0), qd0=(0.0, 0.0, 0.0),
                  seed=0, imperfections="default", bitrate=1_000_000, enforce_timing=None,
                  uncertainty=True, ft=False, ft_rate=1000, ft_baud=921_600, contact=None,
                  truth_capacity=1 << 17, imperfection_overrides: dict | None = None,
                  ft_noise_pct: float = 0.0):
    """An Emulator with seeded imperfections and (optionally) its F/T sensor pty.
    ``imperfection_overrides``: fields replacing the seeded ones (e.g. a tool, calibration)."""
    imp = Imperfections.seeded(seed, imperfections, **(imperfection_overrides or {}))
    sensor = None
    if ft:
        from hil.ft_pty import FtSensorPty

        sensor = FtSensorPty(rate_hz=ft_rate, baud=ft_baud, bias=imp.ft_bias, noise=imp.ft_noise,
                             seed=seed)
    try:
        emu = Emulator(period=period, clock=clock, q0=q0, qd0=qd0, uncertainty=uncertainty,
                       imperfections=imp, bitrate=bitrate, enforce_timing=enforce_timing,
                       ft=sensor, contact=contact, truth_capacity=truth_capacity,
                       ft_noise_pct=ft_noise_pct, seed=seed)
    except BaseException:
        if sensor is not None:
            sensor.close()
        raise
    return emu, sensor


def build(args):
    """Emulator and its transports from parsed arguments (validated; ConfigError on bad input)."""
    from drivers import ft_protocol as ftp

    if args.clock not in CLOCKS:
        raise ConfigError("clock", args.clock, "one of " + ", ".join(CLOCKS))
    kinds = [k.strip() for k in str(args.transport).split(",") if k.strip()]
    for k in kinds:
        if k not in ("socketcand", "slcan"):
            raise ConfigError("transport", k, "socketcand, slcan or socketcand,slcan "
                              "(virtual runs in-process: nnctl hil --transport virtual)")
    if not kinds:
        raise ConfigError("transport", args.transport, "socketcand, slcan or socketcand,slcan")
    if args.imperfections not in ("default", "none"):
        raise ConfigError("imperfections", args.imperfections, "default or none")
    check_positive("period", args.period)
    check_bitrate(args.bitrate)
    if args.ft:
        ftp.check_stream_config(args.ft_rate, args.ft_baud)
    q0, qd0 = _floats3("q0", args.q0), _floats3("qd0", args.qd0)
    if args.trajectory is not None:
        from firmware_py import trajectories

        table = trajectories.make(args.trajectory, chapter=args.chapter).table(args.period)
        q0, qd0 = tuple(table.q[0]), tuple(table.qd[0])
    enforce = {"auto": None, "on": True, "off": False}[args.enforce_timing]
    contact = contact_from_args(args)
    noise_pct = getattr(args, "ft_noise_pct", 0.0)
    if not (math.isfinite(noise_pct) and 0.0 <= noise_pct <= 0.5):
        raise ConfigError("ft-noise-pct", noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
    emu, ft = make_emulator(clock=args.clock, period=args.period, q0=q0, qd0=qd0, seed=args.seed,
                            imperfections=args.imperfections, bitrate=args.bitrate,
                            enforce_timing=enforce, uncertainty=not args.no_uncertainty,
                            ft=args.ft, ft_rate=args.ft_rate, ft_baud=args.ft_baud,
                            truth_capacity=args.truth_capacity, contact=contact,
                            ft_noise_pct=noise_pct, imperfection_overrides=_tool_from_args(args))
    if getattr(args, "faults_json", None):
        from hil.faults import attach_emulator_faults

        attach_emulator_faults(emu, ft, args.faults_json)
    server = slcan = None
    try:
        if "socketcand" in kinds:
            from hil.socketcand_server import SocketcandServer

            from drivers.can_bus import socketcand_token

            server = SocketcandServer(args.host, args.port, args.channel,
                                      token=socketcand_token(getattr(args, "token_file", None)))
        if "slcan" in kinds:
            from hil.slcan_pty import SlcanPty

            slcan = SlcanPty(args.bitrate)
    except BaseException:
        if ft is not None:
            ft.close()
        raise
    return emu, server, slcan, ft


def endpoints(server, slcan, ft) -> dict:
    ep = {}
    if server is not None:
        ep["socketcand"] = {"host": server.host, "port": server.port, "channel": server.channel}
    if slcan is not None:
        ep["slcan"] = slcan.path
    if ft is not None:
        ep["ft"] = ft.path
    return ep


def set_rt_priority(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for this process if allowed; returns what is in effect."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ConfigError("rt-priority", priority, "an integer 0..99 (0: normal scheduling)")
    from firmware_py.rt.realtime import fifo_or_other

    return fifo_or_other(priority)


def _die_with_parent() -> None:
    """Linux: get SIGTERM when the parent process dies (belt and braces with stdin EOF)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run(args) -> int:
    emu, server, slcan, ft = build(args)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    if args.exit_on_stdin_eof:
        _die_with_parent()
    reason = "stopped"
    try:
        emu.warmup()
        sched = set_rt_priority(args.rt_priority)
        import gc

        gc.collect()
        gc.freeze()     # everything allocated so far is permanent: later collections stay short
        info = {"event": "ready", "pid": os.getpid(), "clock": emu.clock, "period": emu.period,
                "bitrate": emu.bitrate, "sched": sched, "endpoints": endpoints(server, slcan, ft)}
        sys.stdout.write(json.dumps(info) + "\n")
        sys.stdout.flush()
        reason = serve(emu, socketcand=server, slcan=slcan, ft=ft, stop=stop,
                       exit_on_disconnect=args.exit_on_disconnect,
                       watch_fd=0 if args.exit_on_stdin_eof else None, busy_poll=args.busy_poll)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        st = emu.stats()
        st["reason"] = reason
        if emu.faults is not None:
            st["fault_injection"] = emu.faults.report()
        st["sched"] = sched if "sched" in locals() else None
        st["transports"] = {k: v.stats() for k, v in (("socketcand", server), ("slcan", slcan))
                            if v is not None}
        if args.report:
            tmp = args.report + ".tmp"
            with open(tmp, "w") as f:
                json.dump(st, f)
            os.replace(tmp, args.report)
        if args.truth:
            tmp = args.truth + ".tmp.npz"
            np.savez(tmp, **emu.truth())
            os.replace(tmp, args.truth)
        for dev in (server, slcan, ft):
            if dev is not None:
                dev.close()
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.emulator", description=__doc__.split("\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"emulate: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
