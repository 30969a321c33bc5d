"""The calibration campaign behind ``nnctl calibrate``: start the emulator, hand its drives to a
calibration procedure (:mod:`calibration`), put the values (with uncertainties) into the
calibration file, and score them against the emulator's hidden imperfections (known only
because the emulator is ours)."""
from __future__ import annotations

import math
import os

import numpy as np

from calibration.session import Session
from drivers.can_drives import (DEFAULT_COUNTS_PER_RAD, DEFAULT_RATED_TORQUE, CanDriveSet,
                                DriveCalibration)
from firmware_py import calibration_file as cf
from firmware_py.errors import ConfigError

TRANSPORTS = ("virtual", "socketcand")

PROCEDURES = ("encoders", "amplifiers", "force-sensor", "tool", "payload", "environment")

#: stated tolerances (the issue's, and where it is silent, ours: docs/calibration.md)
TOL = {"zero_offset_counts": 1.0, "counts_per_rad_rel": 1e-3, "gain_rel": 0.02,
       "offset_x_rated": 1e-3, "ft_bias_x_range": 0.01, "ft_noise_rel": 0.1, "tool_mass_rel": 0.03,
       "tool_cog_m": 0.002, "payload_rel": 0.05, "friction_rel": 0.10, "ke_rel": 0.05}


def robot_id(seed: int, imperfections: str = "default") -> str:
    return f"emulator-{imperfections}-seed-{seed}"


def _row(rows, name, est, hidden, tol):
    est, hidden = float(est), (None if hidden is None else float(hidden))
    ok = None if hidden is None else bool(abs(est - hidden) <= tol)
    rows.append({"name": name, "estimate": est, "hidden": hidden, "tolerance": float(tol), "ok": ok})


def run(procedure: str, cal: cf.CalibrationFile, *, seed: int = 0, transport: str = "virtual",
        imperfections: str = "default") -> list:
    """Run ``procedure``; update ``cal`` in memory (the caller saves it); the scored rows."""
    rows: list = []
    P = procedure
    if P == "encoders":
        from calibration.encoders import home

        with open_session(seed=seed, transport=transport, imperfections=imperfections) as s:
            r = home(s)
            hid = s.hidden
        z, zu = r["zero_offset_counts"]
        c, cu = r["counts_per_rad"]
        d, du = r["direction"]
        cal.set("encoders", "zero_offset_counts", z, zu, "counts", P)
        cal.set("encoders", "counts_per_rad_check", c, cu, "counts/rad", P)
        cal.set("encoders", "direction", d, du, "", P)
        for j in range(3):
            _row(rows, f"zero_offset_counts[{j + 1}]", z[j], hid.zero_offset_counts[j],
                 TOL["zero_offset_counts"])
        for j in range(3):
            _row(rows, f"counts_per_rad[{j + 1}]", c[j], hid.counts_per_rad[j],
                 TOL["counts_per_rad_rel"] * DEFAULT_COUNTS_PER_RAD)
        for j in range(3):
            _row(rows, f"direction[{j + 1}]", d[j], 1.0, 0.0)
    elif P == "amplifiers":
        from calibration.amplifiers import identify

        with open_session(seed=seed, transport=transport, imperfections=imperfections,
                     calibration=_encoder_only(cal)) as s:
            r = identify(s)
            hid = s.hidden
        g, gu = r["gain"]
        o, ou = r["offset"]
        cal.set("amplifiers", "gain", g, gu, "", P)
        cal.set("amplifiers", "offset", o, ou, "N m", P)
        for j in range(3):
            _row(rows, f"gain[{j + 1}]", g[j], hid.amp_gain[j], TOL["gain_rel"] * hid.amp_gain[j])
        for j in range(3):
            _row(rows, f"offset[{j + 1}]", o[j], hid.amp_offset[j],
                 TOL["offset_x_rated"] * DEFAULT_RATED_TORQUE[j])
    elif P in ("force-sensor", "tool"):
        from calibration import force_sensor as fs

        with open_session(seed=seed, transport=transport, imperfections=imperfections, ft=True,
                     tool=(P == "tool"), calibration=cal.drive_calibration(),
                     torque_offset=cal.torque_offset()) as s:
            r = fs.bias_and_noise(s) if P == "force-sensor" else fs.tool(s)
            hid = s.hidden
        b, bu = r["bias"]
        names = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
        cal.set("force_sensor", "bias", b, bu, "N, N m", P)
        for i in range(6):
            _row(rows, f"ft_bias[{names[i]}]", b[i], hid.ft_bias[i], TOL["ft_bias_x_range"] * fs.RANGE[i])
        if P == "force-sensor":
            n, nu = r["noise"]
            cal.set("force_sensor", "noise", n, nu, "N, N m (1 sigma)", P)
            for i in range(6):
                _row(rows, f"ft_noise[{names[i]}]", n[i], hid.ft_noise[i],
                     TOL["ft_noise_rel"] * hid.ft_noise[i])
        else:
            m, mu = r["mass"]
            c, cu = r["cog"]
            cal.set("tool", "mass", m, mu, "kg", P)
            cal.set("tool", "cog", c, cu, "m (sensor frame)", P)
            _row(rows, "tool_mass", m, hid.tool_mass, TOL["tool_mass_rel"] * hid.tool_mass)
            for i, ax in enumerate("xyz"):
                _row(rows, f"tool_cog[{ax}]", c[i], hid.tool_cog[i], TOL["tool_cog_m"])
    elif P == "payload":
        from calibration.payload import NAMES, identify
        from firmware_py.model import true_robot

        with open_session(seed=seed, transport=transport, imperfections=imperfections,
                     calibration=cal.drive_calibration(), torque_offset=cal.torque_offset()) as s:
            r = identify(s)
        th, tu = r["theta"]
        truth = true_robot()
        cal.set("payload", "mass", th[2], tu[2], "kg", P)
        cal.set("payload", "link_masses", th[0:2], tu[0:2], "kg (M2, M3)", P)
        cal.set("friction", "coulomb", th[3::2], tu[3::2], "N m", P)
        cal.set("friction", "viscous", th[4::2], tu[4::2], "N m s/rad", P)
        _row(rows, "payload_mass", th[2], truth.payload, TOL["payload_rel"] * truth.payload)
        for j in range(3):
            _row(rows, f"coulomb[{j + 1}]", th[3 + 2 * j], truth.coulomb[j],
                 TOL["friction_rel"] * truth.coulomb[j])
            _row(rows, f"viscous[{j + 1}]", th[4 + 2 * j], truth.viscous[j],
                 TOL["friction_rel"] * truth.viscous[j])
        for i, nm in enumerate(NAMES[:2]):
            _row(rows, nm, th[i], (truth.M2, truth.M3)[i], TOL["payload_rel"] * (truth.M2, truth.M3)[i])
    elif P == "environment":
        ke = float(math.exp(np.random.default_rng([seed, 7]).uniform(math.log(1e3), math.log(2e4))))
        # the emulator (thread or process) with the wall in it, the real drivers
        from calibration import stiffness
        from firmware_py.model import RobotModel, nominal

        q0 = RobotModel(nominal()).ik(np.array(stiffness.START))
        with open_session(seed=seed, transport=transport, imperfections=imperfections, ft=True,
                          q0=tuple(q0), contact=("flat", ke, 0.01),
                          calibration=cal.drive_calibration(),
                          torque_offset=cal.torque_offset()) as s:
            r = stiffness.identify(s)
        cal.set("environment", "ke", r["ke"], r["uncertainty"], "N/m", P)
        _row(rows, "ke", r["ke"], ke, TOL["ke_rel"] * ke)
    else:
        raise ConfigError("procedure", procedure, "one of " + ", ".join(PROCEDURES))
    return rows


def _encoder_only(cal: cf.CalibrationFile):
    """The drive calibration with the encoder values only (the amplifier procedure measures the
    raw amplifier: its commands must not already carry a gain correction)."""
    from drivers.can_drives import DriveCalibration

    d = cal.drive_calibration().to_dict()
    d["rated_torque"] = list(DEFAULT_RATED_TORQUE)
    return DriveCalibration.from_dict(d)


def open_session(*, seed: int = 0, transport: str = "virtual", imperfections: str = "default",
                 q0=(0.0, 0.0, 0.0), period: float = 0.005, ft: bool = False, tool: bool = False,
                 calibration: DriveCalibration | None = None, torque_offset=None,
                 uncertainty: bool = True, contact=None) -> Session:
    """A :class:`calibration.session.Session` on a freshly started emulator (lockstep).

    ``virtual``: a thread on python-can's virtual bus; ``socketcand``: the ``python -m
    hil.emulator`` process on 127.0.0.1. ``tool``: the tool drawn for ``seed`` on the sensor;
    ``contact`` = (surface kind, k_e N/m, relative F/T noise) puts a wall into the emulator.
    The session's ``hidden`` are the emulator's drawn imperfections."""
    from hil.imperfections import Imperfections, draw_tool

    if transport not in TRANSPORTS:
        raise ConfigError("transport", transport, "one of " + ", ".join(TRANSPORTS))
    overrides = draw_tool(seed) if tool else {}
    hidden = Imperfections.seeded(seed, imperfections, **overrides)
    common = dict(calibration=calibration, read_timeout=0.5, enable_timeout=5.0,
                  probe_timeout=0.2)
    held = {}          # the drivers' clock is the session's cycle time (no wall clock in lockstep)

    def now():
        return held["session"].t if "session" in held else 0.0

    thread = proc = ds = sensor = None

    def stop_emulator():
        if thread is not None:
            thread.stop()
        if proc is not None:
            proc.stop(timeout=5.0)
            proc.close()

    try:
        if transport == "virtual":
            from hil.emulator import EmulatorThread, make_emulator

            env = noise_pct = None
            if contact is not None:
                from hil.environment import Environment

                env, noise_pct = Environment(contact[0], contact[1]), contact[2]
            emu, ft_dev = make_emulator(period=period, q0=q0, seed=seed,
                                        imperfections=imperfections, ft=ft,
                                        uncertainty=uncertainty, contact=env,
                                        ft_noise_pct=noise_pct or 0.0,
                                        imperfection_overrides=overrides, truth_capacity=1 << 16)
            channel = f"nnctl-calibrate-{os.getpid()}-{id(emu)}"
            thread = EmulatorThread(emu, channel, ft=ft_dev).start()
            ds = CanDriveSet(interface="virtual", channel=channel, time_fn=now,
                             **common)
            ft_path = ft_dev.path if ft_dev is not None else None
        else:
            from hil.emulator_process import EmulatorProcess

            argv = ["--transport", "socketcand", "--port", "0", "--clock", "lockstep",
                    "--period", repr(period), "--q0", ",".join(repr(float(v)) for v in q0),
                    "--seed", str(seed), "--imperfections", imperfections,
                    "--exit-on-disconnect", "--exit-on-stdin-eof"] + ([] if ft else ["--no-ft"])
            if not uncertainty:
                argv.append("--no-uncertainty")
            if contact is not None:    # a surface in the process (hidden from the procedure)
                argv += ["--contact", contact[0], "--contact-ke", repr(float(contact[1])),
                         "--ft-noise-pct", repr(float(contact[2]))]
            if overrides:          # the tool drawn for this seed, mounted on the process's sensor
                argv += ["--tool", ",".join(repr(float(v)) for v in
                                            (overrides["tool_mass"], *overrides["tool_cog"]))]
            proc = EmulatorProcess(argv)
            ep = proc.info["endpoints"]
            sc = ep["socketcand"]
            ds = CanDriveSet(interface="socketcand", channel=sc["channel"],
                             bus_kwargs={"host": sc["host"], "port": sc["port"]},
                             time_fn=now, **common)
            ft_path = ep.get("ft")
        if ft:
            from drivers.serial_ft import SerialForceSensor

            sensor = SerialForceSensor(ft_path, read_timeout=0.2)
            sensor.clear_tare()
        ds.enable()
        session = Session(ds, sensor=sensor, period=period, torque_offset=torque_offset,
                          hidden=hidden, on_close=stop_emulator)
    except BaseException:
        for obj in (sensor, ds):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - closing must not raise
                    pass
        stop_emulator()
        raise
    held["session"] = session
    return session
