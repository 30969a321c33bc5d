"""``nnctl run``: the controller on the robot control PC, from one deployment config.

Sequence (libfranka-like: small, explicit, every step bounded in time):
  1. load and validate the config (firmware_py.config; a bad file is exit 2);
  2. pre-flight checks, each reported: the bus opens; every drive answers a SYNC with its TPDO
     (NMT start only: the power stage stays off); the calibration file loads and belongs to this
     robot id; the limits are sane; the real-time settings are granted, or waived explicitly;
  3. ``--dry-run`` stops here, exit 0 if every check passed;
  4. CiA 402 arming (shutdown -> switch on -> enable operation), then the executive at the
     configured rate with the safety layer and telemetry, for the configured cycles or until
     SIGINT/SIGTERM;
  5. clean stop: the torque ramps to zero over ``RAMP_S``, the drives brake and are disabled,
     the network's weights are checkpointed, the bus is released.

Exit codes (EXIT_*): 0 completed or stopped on request, 2 bad config, 3 a pre-flight check
failed, 4 the safety layer stopped the robot, 5 the bus or a drive failed during the run.
"""
from __future__ import annotations

import math
import signal

import numpy as np

from firmware_py.errors import ConfigError

EXIT_OK, EXIT_CONFIG, EXIT_PREFLIGHT, EXIT_SAFE_STOP, EXIT_DRIVE = 0, 2, 3, 4, 5
RAMP_S = 0.2            # torque ramp to zero on a requested stop


class StopRequested(BaseException):
    """Raised by the SIGINT/SIGTERM handler inside the loop (BaseException: never swallowed by
    an ``except Exception`` in a driver)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _check(report, name, ok, detail=""):
    report.append({"check": name, "ok": bool(ok), "detail": detail})
    return ok


def open_drives(cfg, T, time_fn, cal_file=None):
    """The CAN drive set; with a calibration file (``load_calibration``) its zero offsets and
    torque constants."""
    from drivers.can_drives import CanDriveSet, DriveCalibration

    can = cfg.sections["drivers.can"]
    calib = DriveCalibration()
    cal = cfg.sections.get("calibration")
    if cal_file is not None:
        calib = cal_file.drive_calibration()
    elif cal is not None and getattr(cal, "file", None):
        calib = drive_calibration_json(cal.file)
    kw = dict(node_ids=tuple(can.node_ids), calibration=calib, read_timeout=0.8 * T,
              enable_timeout=5.0, probe_timeout=0.2, time_fn=time_fn)
    if can.interface == "socketcand":
        return CanDriveSet(interface="socketcand", channel=can.channel,
                           bus_kwargs={"host": can.host, "port": can.port}, **kw)
    return CanDriveSet(interface=can.interface, channel=can.channel, bitrate=can.bitrate, **kw)


def load_calibration(cfg):
    """The ``[calibration] file`` of ``nnctl calibrate`` (.toml) as a CalibrationFile of this
    robot, or None (no file, or a legacy JSON drive calibration: drives only)."""
    from calibration.file import load

    sec = cfg.sections.get("calibration")
    path = getattr(sec, "file", None) if sec is not None else None
    if not path or not str(path).lower().endswith(".toml"):
        return None
    cal = load(path)              # named ConfigError("calibration", ...) if corrupt
    if cal.robot_id != cfg.robot.id:
        raise ConfigError("calibration.file", path, f"a calibration of robot '{cfg.robot.id}' "
                          f"(this file is for '{cal.robot_id}')")
    return cal


def drive_calibration_json(path):
    """DriveCalibration (zero offsets, torque constants) from a legacy JSON drive calibration
    (``{"drives": {...}}`` or the DriveCalibration fields; firmware_py.config validates it)."""
    import json

    from drivers.can_drives import DriveCalibration

    with open(path, "rb") as f:
        d = json.loads(f.read(1 << 20).decode("utf-8"))
    return DriveCalibration.from_dict(d.get("drives", d))


def open_force_sensor(cfg, ds, cal_file, q_now):
    """(encoder, F/T sensor of ``[drivers.ft]``, a line for the pre-flight report); sensor and
    line None if the sensor is disabled. With the tool values of the calibration file the sensor is wrapped in
    :class:`drivers.tool_compensation.ToolCompensation` (the controllers see the contact wrench
    only) and the returned encoder is the compensation's; otherwise it is ``ds``. With the
    file's ``force_sensor.bias`` the sensor's own tare is cleared (the bias was measured that
    way); without, the sensor is tared here, at ``q_now`` (the arm at rest, out of contact)."""
    ft = cfg.sections.get("drivers.ft")
    if ft is None or not ft.enabled:
        return ds, None, None
    from drivers.serial_ft import SerialForceSensor
    from drivers.tool_compensation import ToolCompensation

    sensor = SerialForceSensor(ft.port, baud=ft.baud, rate_hz=ft.rate_hz)
    try:
        comp = None if cal_file is None else ToolCompensation.from_calibration(cal_file, ds, sensor)
        if comp is None:
            sensor.tare()
            return ds, sensor, f"{ft.port}: tared, no tool compensation (no tool in the calibration)"
        if cal_file.force_bias() is not None:
            sensor.clear_tare()
            how = "calibrated bias"
        else:
            comp.tare(q=q_now)
            how = "tared at the start pose"
        return comp.encoder, comp.force_sensor, (f"{ft.port}: tool {comp.mass:.4g} kg at "
                                                 f"{', '.join(f'{c:.4g}' for c in comp.cog)} m "
                                                 f"compensated, {how}")
    except BaseException:
        sensor.close()
        raise


START_TOLERANCE = 0.05  # rad: the arm must rest this close to the trajectory's first sample


def preflight(cfg, ds, waive_rt: bool, rt_session, q_start=None) -> list:
    report = []
    _check(report, "config", True, cfg.source + (f" ({len(cfg.warnings)} warnings)"
                                                   if cfg.warnings else ""))
    lim = cfg.limits
    _check(report, "limits", all(a < b for a, b in zip(lim.q_min, lim.q_max)),
           "q_min < q_max on every joint")
    # every drive answers a SYNC (NMT start; CiA 402 stays switch-on-disabled: no torque)
    answered = ds.probe(attempts=10)
    _check(report, "drives", all(answered),
           "nodes " + ", ".join(f"{n}: {'answers' if a else 'SILENT'}"
                                for n, a in zip(ds.node_ids, answered)))
    if q_start is not None and all(answered):
        q, qd = np.zeros(3), np.zeros(3)
        ds.read(q, qd)
        dev = float(np.max(np.abs(q - q_start)))
        _check(report, "start pose", dev <= START_TOLERANCE,
               f"max |q - q_d(0)| = {dev:.4f} rad (allowed {START_TOLERANCE} rad: move the arm "
               "to the trajectory's start first)")
    cal = cfg.sections.get("calibration")
    _check(report, "calibration", True,
           f"{cal.file} for robot {cfg.robot.id}" if cal is not None and getattr(cal, "file", None)
           else "none configured: nominal encoder/amplifier parameters")
    refused = rt_session.refused
    _check(report, "realtime", not refused or waive_rt,
           "granted" if not refused else f"refused: {', '.join(refused)}"
           + (" (waived by --waive-rt)" if waive_rt else " (use --waive-rt to run anyway)"))
    return report


def run(cfg, *, dry_run=False, waive_rt=False, duration=None, out=print) -> int:
    from drivers.base import Hardware
    from firmware_py.executive import Executive
    from firmware_py.rt.realtime import RealtimeClock, RealtimeConfig, RealtimeSession
    from hil.simulation import RunSetup

    c = cfg.controller
    T = 1.0 / c.rate_hz
    nn = cfg.sections.get("nn")
    options = {}
    if nn is not None and c.name in _nn_schemes():
        options = {k: getattr(nn, a) for k, a in (("eta", "eta"), ("alpha", "alpha"),
                                                  ("hidden", "n_hidden"))
                   if getattr(nn, a, None) is not None}
    from firmware_py.controllers.neural import safe_start

    options = safe_start(c.name, options)       # the NN schemes' safe start (docs/schemes.md)
    cal_file = load_calibration(cfg)
    # the model-based schemes know the identified payload and friction (nominal without a file)
    setup = RunSetup(c.name, c.trajectory or "circle", gains=cfg.gains(), cycles=c.cycles or 1,
                     T=T, options=options,
                     model=None if cal_file is None else cal_file.robot_params())
    n_steps = setup.n_steps if duration is None else max(1, int(round(duration / T)))
    clock = RealtimeClock()
    rts = cfg.sections.get("realtime")
    rt = RealtimeSession(RealtimeConfig(priority=rts.priority if rts is not None else 20,
                                        cpus=rts.cpus if rts is not None else None,
                                        require=False))
    ds = open_drives(cfg, T, clock.now, cal_file)
    encoder, sensor = ds, None
    status = {"armed": False, "stopped": None}
    code = EXIT_OK
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):
        raise StopRequested(signum)

    try:
        rt.apply()
        checks = preflight(cfg, ds, waive_rt, rt, q_start=setup.table.q[0])
        ft = cfg.sections.get("drivers.ft")
        if ft is not None and ft.enabled and all(ch["ok"] for ch in checks):
            q_now, qd_now = np.zeros(3), np.zeros(3)
            ds.read(q_now, qd_now)
            try:
                encoder, sensor, detail = open_force_sensor(cfg, ds, cal_file, q_now)
                if detail is not None:
                    _check(checks, "force sensor", True, detail)
            except ConfigError as exc:
                _check(checks, "force sensor", False, str(exc))
        if cal_file is not None and setup.model.params.payload > 0:
            p = setup.model.params
            _check(checks, "model", True, f"identified payload {p.payload:.4g} kg, friction "
                   f"{', '.join(f'{a:.3g}+{b:.3g} qd' for a, b in zip(p.coulomb, p.viscous))}")
        for ch in checks:
            out(f"pre-flight {ch['check']:<12} {'ok  ' if ch['ok'] else 'FAIL'} {ch['detail']}")
        if not all(ch["ok"] for ch in checks):
            return EXIT_PREFLIGHT
        if dry_run:
            out("dry run: every check passed; drives not enabled")
            return EXIT_OK
        from firmware_py.executive import Recorder

        offset = None if cal_file is None else cal_file.torque_offset()
        if offset is not None:
            from hil.runner import OffsetAmplifier

            amp = OffsetAmplifier(ds, offset)       # the amplifiers' measured offsets
        else:
            amp = ds
        hw = Hardware(encoder, amp, sensor)
        rec = Recorder(n_steps + 1)
        from firmware_py.safety import limits_line, peak_line, with_drive_limits

        safety = with_drive_limits(cfg.safety_config(), ds)   # never above the drives' range
        out(limits_line(safety, source="config"))
        ex = Executive(setup.controller, hw, setup.table, clock, rec, safety=safety)
        ex.warmup()             # compile every kernel now: the first armed cycle runs at speed
        for s in old:
            signal.signal(s, on_signal)
        ds.enable()
        status["armed"] = True
        out(f"armed: drives {', '.join(map(str, ds.node_ids))} operation enabled; running "
            f"{c.name} on {setup.table.name} at {c.rate_hz:g} Hz")
        try:
            ex.run(n_steps)
            status["stopped"] = ex.stopped_reason or "completed"
            if ex.stopped_reason:
                code = EXIT_SAFE_STOP
        except StopRequested as sig:
            status["stopped"] = f"{sig} (requested)"
            _ramp_to_zero(ds, ex.tau, T, clock)
        except Exception as exc:  # noqa: BLE001 - a transport failure ends in the safe state
            status["stopped"] = f"DRIVE_OR_BUS: {exc}"
            code = EXIT_DRIVE
        out(f"stopped: {status['stopped']} after {ex.k} cycles")
        out(peak_line(ex.safety.peak_torque()))
        _tracking(rec, setup.table.n, out)
        _checkpoint(cfg, setup.controller, out)
        return code
    except StopRequested as sig:
        out(f"stopped: {sig} before arming")
        return EXIT_OK
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        try:
            ds.brake()
            ds.disable()
            if status["armed"]:
                out("drives braked and disabled")
        finally:
            if sensor is not None:
                sensor.close()
            ds.close()
            rt.restore()


def _ramp_to_zero(ds, tau_last, T, clock):
    """Scale the last command to zero over RAMP_S, one write per period, then brake."""
    n = max(1, int(math.ceil(RAMP_S / T)))
    q, qd = np.zeros(3), np.zeros(3)
    tau = np.array(tau_last, dtype=float)
    t_next = clock.now()
    for i in range(n):
        ds.read(q, qd)
        ds.write(tau * (1.0 - (i + 1) / n))
        t_next += T
        clock.sleep_until(t_next)


def _tracking(rec, n, out):
    """E_p = sum ||q_d - q||^2 of every completed trajectory cycle (5.21)."""
    for c in range(rec.n // n):
        s = slice(c * n + 1, min((c + 1) * n + 1, rec.n))
        e = float(np.sum((rec.q_d[s] - rec.q[s]) ** 2))
        out(f"tracking: cycle {c + 1} E_p = {e:.6g} rad^2")


def _checkpoint(cfg, controller, out):
    net = getattr(controller, "net", None)
    ck = cfg.sections.get("checkpoint")
    if net is None or ck is None or not getattr(ck, "path", None):
        return
    try:
        from firmware_py.checkpoint import save_checkpoint
    except ImportError:
        return
    save_checkpoint(ck.path, net, robot_id=cfg.robot.id)
    out(f"checkpoint: {ck.path}")


def _nn_schemes():
    from firmware_py.controllers.neural import SCHEMES

    return SCHEMES
