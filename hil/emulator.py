"""The HIL emulator process: true plant + drives (CANopen / CiA 402) + F/T sensor behind real
transports. ``nnctl emulate`` / ``python -m hil.emulator`` run it (see :func:`main`).

The parts: :mod:`hil.emulator_core` (:class:`Emulator`: the bus side, clocks, bus model),
:mod:`hil.drive_node` (one drive: the object dictionary of ``drivers/eds/firmware_py_drive.eds``,
the ``canopen`` library's SDO server, NMT, CiA 402, PDOs compiled from the mapping),
:mod:`hil.mechanics` (the plant stepped under the drives' torques, brakes, F/T wrench, true
states), :mod:`hil.emulator_transports` (:func:`serve`, :class:`EmulatorThread`: socketcand,
SLCAN, virtual, F/T pty). This module builds them from the command line and runs the process.

The arm: ``--robot puma3`` (default: the thesis's 3 links, closed form, node ids 1, 2, 3, the
PUMA table of drive ratings) or an arm from a URDF, ``--robot puma560|panda`` / ``--urdf PATH``:
n drives (node ids 1..n, ``--node-ids``), the same EDS and mapping on each, the true plant
:class:`hil.plant_n.PlantN` of ``nnctl simulate --robot`` (the robot's default payload and
friction), the period of ``nnctl simulate`` unless ``--period`` (PUMA 560 5 ms, Panda 1 ms),
``--q0``/``--qd0`` n values (default the arm's home pose), rated torque 0x6076 = the URDF's
effort limit / 3 with the 3x peak (0x6072 = 3000 per mille in the default profile) at the
effort limit. The F/T sensor (off by default), tool, contact environment, 3-link trajectories
and fault injection are the 3-link arm's: refused by name (exit 2) for n joints.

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

from firmware_py._jit import ANNOUNCE_ENV, announce_compile
from firmware_py.errors import ConfigError, check_positive
from drivers.can_timing import check_bitrate
from hil.emulator_core import (CLOCKS, ROBOTS, TRANSPORTS, Emulator, arm_drive_overrides,  # noqa: F401
                               drive_factory, load_arm)
from hil.emulator_transports import EmulatorThread, VirtualPort, serve  # noqa: F401
from hil.emulator_args import add_arguments, add_contact_arguments  # noqa: F401 - re-exported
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


def make_emulator(*, clock="lockstep", period=0.005, q0=None, qd0=None,
                  seed=0, imperfections="default", bitrate=1_000_000, enforce_timing=None,
                  uncertainty=True, ft=False, ft_rate=1000, ft_baud=921_600, contact=None,
                  truth_capacity=1 << 17, imperfection_overrides: dict | None = None,
                  ft_noise_pct: float = 0.0, robot: str | None = None, urdf=None,
                  node_ids=None, arm=None):
    """An Emulator with seeded imperfections and (optionally) its F/T sensor pty.
    ``imperfection_overrides``: fields replacing the seeded ones (e.g. a tool, calibration).
    ``robot`` / ``urdf``: the arm (:func:`hil.emulator_core.load_arm`; default the 3-link
    ``puma3``): n drives with node ids ``node_ids`` (default 1..n), drive scaling from the
    URDF's effort limits (:func:`hil.emulator_core.arm_drive_overrides`); ``q0``/``qd0`` n
    values (default the arm's home pose, at rest). ``arm``: an ArmSpec already loaded (instead
    of ``robot``/``urdf``)."""
    if arm is None:
        arm = load_arm(robot, urdf)
    overrides = dict(imperfection_overrides or {})
    if arm is not None:
        if ft or contact is not None or overrides.get("tool_mass", 0.0) > 0.0:
            raise ConfigError("contact" if contact is not None else "ft" if ft else "tool",
                              "on", f"off for {arm.name} ({arm.n} joints): the F/T sensor, "
                              "tool and contact environment are the 3-link arm's")
        overrides = {**arm_drive_overrides(arm), **overrides}
    imp = Imperfections.seeded(seed, imperfections, **overrides)
    sensor = None
    if ft:
        from hil.ft_pty import FtSensorPty

        sensor = FtSensorPty(rate_hz=ft_rate, baud=ft_baud, bias=imp.ft_bias, noise=imp.ft_noise,
                             seed=seed)
    try:
        emu = Emulator(period=period, clock=clock, q0=q0, qd0=qd0, uncertainty=uncertainty,
                       imperfections=imp, bitrate=bitrate, enforce_timing=enforce_timing,
                       ft=sensor, contact=contact, truth_capacity=truth_capacity,
                       ft_noise_pct=ft_noise_pct, seed=seed, arm=arm, node_ids=node_ids)
    except BaseException:
        if sensor is not None:
            sensor.close()
        raise
    return emu, sensor


def _floats_n(field: str, text: str | None, n: int):
    """``text``: n comma-separated finite numbers (None: None)."""
    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ConfigError(field, text, f"{n} comma-separated numbers (one per joint)") from None
    if len(v) != n or not all(math.isfinite(x) for x in v):
        raise ConfigError(field, text, f"{n} comma-separated finite numbers (one per joint)")
    return v


def _node_ids(text: str | None, n: int):
    if text is None:
        return None
    try:
        ids = tuple(int(x) for x in str(text).split(","))
    except ValueError:
        ids = ()
    if len(ids) != n or len(set(ids)) != n or not all(1 <= i <= 127 for i in ids):
        raise ConfigError("node-ids", text, f"{n} different comma-separated node ids 1..127 "
                          "(joints 1..n)")
    return ids


def _arm_args(args, arm) -> None:
    """What an n-joint arm (``--robot``/``--urdf``) refuses by name and defaults differently:
    the F/T sensor, tool, contact environment, 3-link trajectories and fault injection are the
    3-link arm's (hil.environment, hil.ft_pty, hil.faults work on its closed form)."""
    what = f"{arm.name} ({arm.n} joints)"
    kind = getattr(args, "contact", "none")
    if kind not in (None, "none"):
        raise ConfigError("contact", kind, f"none for {what}: the contact environment is the "
                          "3-link arm's (--robot puma3)")
    if args.ft:
        raise ConfigError("ft", "on", f"off for {what}: the F/T sensor is the 3-link arm's")
    if getattr(args, "tool", None) is not None:
        raise ConfigError("tool", args.tool, f"none for {what}: the tool on the F/T sensor is "
                          "the 3-link arm's")
    if args.trajectory is not None:
        raise ConfigError("trajectory", args.trajectory, f"none for {what} (the 3-link "
                          "trajectories): give the start state with --q0/--qd0")
    if getattr(args, "faults_json", None):
        raise ConfigError("faults-json", "a scenario", f"none for {what}: fault injection "
                          "(hil.faults) is sized for the 3-link arm")


def _default_period(arm) -> float:
    """The arm's ``nnctl simulate`` period: 5 ms, the Panda's 1 ms (trajectories_n.CIRCLES)."""
    if arm is None or arm.name not in ("puma560", "panda"):
        return 0.005
    from firmware_py.trajectories_n import CIRCLES

    return float(CIRCLES[arm.name]["T"])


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
    arm = load_arm(getattr(args, "robot", None), getattr(args, "urdf", None))
    n = 3 if arm is None else arm.n
    if arm is None:
        ft_on = True if args.ft is None else bool(args.ft)
    else:
        _arm_args(args, arm)
        ft_on = False
    period = _default_period(arm) if args.period is None else args.period
    check_positive("period", period)
    check_bitrate(args.bitrate)
    if ft_on:
        ftp.check_stream_config(args.ft_rate, args.ft_baud)
    node_ids = _node_ids(getattr(args, "node_ids", None), n)
    if arm is None:
        q0, qd0 = _floats3("q0", args.q0), _floats3("qd0", args.qd0)
    else:
        q0, qd0 = _floats_n("q0", args.q0, n), _floats_n("qd0", args.qd0, n)
    if args.trajectory is not None:
        from firmware_py import trajectories

        table = trajectories.make(args.trajectory, chapter=args.chapter).table(period)
        q0, qd0 = tuple(table.q[0]), tuple(table.qd[0])
    enforce = {"auto": None, "on": True, "off": False}[args.enforce_timing]
    contact = contact_from_args(args)
    noise_pct = getattr(args, "ft_noise_pct", 0.0)
    if not (math.isfinite(noise_pct) and 0.0 <= noise_pct <= 0.5):
        raise ConfigError("ft-noise-pct", noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
    emu, ft = make_emulator(clock=args.clock, period=period, q0=q0, qd0=qd0, seed=args.seed,
                            imperfections=args.imperfections, bitrate=args.bitrate,
                            enforce_timing=enforce, uncertainty=not args.no_uncertainty,
                            ft=ft_on, ft_rate=args.ft_rate, ft_baud=args.ft_baud,
                            truth_capacity=args.truth_capacity, contact=contact,
                            ft_noise_pct=noise_pct, imperfection_overrides=_tool_from_args(args),
                            arm=arm, node_ids=node_ids)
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
    _announce_to_parent()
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
                "robot": emu.robot, "joints": emu.n, "node_ids": list(emu.node_ids),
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


#: the only argument: the real ones come as one JSON line (a list of strings) on stdin, once the
#: kernels are loaded. A parent (hil.emulator_process) starts the process before it knows the
#: start state and overlaps the child's imports and kernel loading with its own set-up.
ARGV_STDIN = "--argv-stdin"


def preload() -> None:
    """Load (or compile) the kernels of every emulator: those of a throwaway one, with the
    defaults (kernels are global to the process; the real emulator is built afresh)."""
    emu, _ = make_emulator(truth_capacity=1)
    emu.warmup()


def argv_from_stdin() -> list[str] | None:
    """One JSON line from fd 0, read unbuffered (stdin stays the parent's EOF watch); None if
    stdin closes first (the parent gave up)."""
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = os.read(0, 1)
        if not chunk:
            return None
        buf += chunk
    try:
        argv = json.loads(buf)
    except ValueError:
        argv = None
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        raise ConfigError("argv-stdin", buf.decode("utf-8", "replace").strip(),
                          "one JSON list of argument strings")
    return argv


def _announce_to_parent() -> None:
    if os.environ.get(ANNOUNCE_ENV):       # tell the parent (one JSON line) if we compile
        announce_compile(lambda line: (sys.stdout.write(json.dumps({"event": "compiling"})
                                                        + "\n"), sys.stdout.flush()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.emulator", description=__doc__.split("\n")[0])
    add_arguments(p)
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv == [ARGV_STDIN]:
            _die_with_parent()
            _announce_to_parent()
            preload()
            argv = argv_from_stdin()
            if argv is None:
                return 0
    except ConfigError as exc:
        print(f"emulate: error: {exc}", file=sys.stderr)
        return 2
    args = p.parse_args(argv)
    try:
        return run(args)
    except ConfigError as exc:
        print(f"emulate: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
