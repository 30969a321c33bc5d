"""The one wiring path: a deployment config -> the running system.

:func:`build` turns a :class:`firmware_py.config.DeploymentConfig` into a :class:`System`: the
controller and reference (:class:`firmware_py.system.setup.RunSetup`), the hardware (the CiA 402
drive set on the configured bus, the F/T sensor, the calibration's zero offsets, amplifier
offsets and tool compensation), the safety layer ([limits], [recovery]), the executive, its
recorder and telemetry ([telemetry]) and the checkpoint policy ([checkpoint]).

``nnctl run`` (:mod:`firmware_py.system.deploy`) calls it against the robot's buses; ``nnctl
hil`` (:mod:`hil.runner`) calls the very same function against the emulator it started, after
pointing ``[drivers.can]`` at it. What the caller may add is explicit and small: the clock
(real time on the robot, the SYNC handshake in lockstep HIL), extra bus listeners (a CAN log),
and wrappers around the encoder (HIL fault injection) or the force sensor (a force scenario's
sensor-frame rotation). Nothing here imports the emulated world.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_py.errors import ConfigError

@dataclass
class System:
    """Everything one run needs, built from one config. ``close()`` releases the hardware."""

    cfg: object
    setup: object                 # RunSetup (or a prepared setup, e.g. a force scenario's)
    drives: object                # CanDriveSet
    hardware: object              # drivers.base.Hardware the executive reads and writes
    executive: object
    recorder: object
    n_steps: int
    calibration: object = None    # CalibrationFile or None
    force_sensor: object = None   # the raw serial sensor (None: no F/T sensor)
    telemetry: object = None
    preflight: list = field(default_factory=list)   # lines the build itself reports (sensor, model)

    def close(self) -> None:
        """Stop telemetry, close the sensor and the drives (disable, NMT stop, bus shutdown)."""
        tel, self.telemetry = self.telemetry, None
        if tel is not None and tel.writer is not None:
            try:
                tel.stop_writer()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
        elif tel is not None:          # never started (a dry run): its sinks are still open
            for sink in getattr(tel, "sinks", None) or ():
                try:
                    sink.close()
                except Exception:  # noqa: BLE001
                    pass
        for obj in (self.force_sensor, self.drives):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001
                    pass
        self.force_sensor = self.drives = None


# ------------------------------------------------------------------------------- the parts
def plan(cfg, *, model=None, gains=None, options=None, cal_file=None):
    """The run's controller and reference from [controller] and [nn]; the model-based schemes
    know ``model``, by default the calibration file's identified payload and friction (the
    nominal model without a file)."""
    from firmware_py.system.setup import RunSetup

    c = cfg.controller
    if cfg.robot.urdf is not None:        # an n-joint arm: its law, tip circle and limits
        from firmware_py.system.setup import ArmRunSetup

        if model is not None:
            raise ConfigError("model", type(model).__name__, "none with robot.urdf (the "
                              "controllers know the URDF's nominal model)")
        g, kp, kd = gains, None, None
        if g is None and c.kp is not None and len(c.kp) > 1:    # n numbers: the joints' gains
            g = cfg.gains()
        elif g is None and c.kp is not None:      # one number: per unit joint inertia (simulate)
            kp, kd = float(c.kp[0]), float(c.kd[0])
        elif g is None and c.gains is not None:   # a preset: per unit joint inertia
            p = cfg.gains()
            kp, kd = float(p.kp[0]), float(p.kd[0])
        if options is None:
            from firmware_py.controllers.neural import safe_start

            options = safe_start(c.name, nn_options(cfg))    # as for 3 links; [nn] wins
        return ArmRunSetup(c.name, urdf=cfg.robot.urdf, gains=g, kp=kp, kd=kd,
                           cycles=c.cycles or 1, T=1.0 / c.rate_hz, options=options,
                           home=cfg.robot.home, radius=cfg.robot.radius)
    if model is None and cal_file is not None:
        model = cal_file.robot_params()
    if options is None:
        from firmware_py.controllers.neural import safe_start

        # the NN schemes' safe start (docs/schemes.md, 'Safe start'); the config's [nn] wins
        options = safe_start(c.name, nn_options(cfg))
    return RunSetup(c.name, c.trajectory or "circle", gains=gains or cfg.gains(),
                    cycles=c.cycles or 1, T=1.0 / c.rate_hz, options=options, model=model)


def nn_options(cfg) -> dict:
    """[nn] eta / alpha / n_hidden for the schemes that learn on line (others take none)."""
    from firmware_py.controllers.neural import SCHEMES

    nn = cfg.sections.get("nn")
    if nn is None or cfg.controller.name not in SCHEMES:
        return {}
    given = getattr(nn, "given", None)
    out = {}
    for key, attr in (("eta", "eta"), ("alpha", "alpha"), ("hidden", "n_hidden")):
        v = getattr(nn, attr, None)
        if v is not None and (given is None or attr in given or attr == "eta"):
            out[key] = v
    return out


def load_calibration(cfg):
    """The ``[calibration] file`` of ``nnctl calibrate`` (.toml) as a CalibrationFile of this
    robot, or None (no file, or a legacy JSON drive calibration: drives only)."""
    from firmware_py.calibration_file import load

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

    from firmware_py import files

    try:
        d = json.loads(files.read_text(path, "calibration.file", what="JSON drive calibration"))
    except (ValueError, RecursionError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError("calibration.file", path, f"JSON ({exc.__class__.__name__})") from None
    if not isinstance(d, dict):
        raise ConfigError("calibration.file", path, "a JSON object")
    return DriveCalibration.from_dict(d.get("drives", d))


def drive_calibration(cfg, cal_file):
    """The drives' encoder and amplifier calibration: the calibration file's, a legacy JSON's,
    or the nominal one."""
    from drivers.can_drives import DriveCalibration

    arm = cfg.arm
    if arm is not None:          # n drives scaled from the URDF's effort limits (limits.arm_limits)
        sec = cfg.sections.get("calibration")
        if cal_file is not None or (sec is not None and getattr(sec, "file", None)):
            raise ConfigError("calibration.file", getattr(sec, "file", None),
                              "unset with robot.urdf (calibration files are of the 3-link arm)")
        from firmware_py.limits import arm_limits

        return DriveCalibration.for_joints(arm.n, arm_limits(arm).rated_torque)
    if cal_file is not None:
        return cal_file.drive_calibration()
    sec = cfg.sections.get("calibration")
    if sec is not None and getattr(sec, "file", None):
        return drive_calibration_json(sec.file)
    return DriveCalibration()


def open_drives(cfg, time_fn, calibration, *, listeners=(), read_timeout=None,
                busy_wait=False):
    """The CiA 402 drive set on the bus of ``[drivers.can]``."""
    from drivers.can_drives import CanDriveSet

    from drivers.canopen_config import default_nodes, default_sync_at

    can = cfg.sections["drivers.can"]
    T = 1.0 / cfg.controller.rate_hz
    # no bus description: our drive's standard mapping, planned for the rate (over 500 Hz the
    # statusword TPDO on every N-th SYNC: docs/protocols.md, "Bus load and the highest rate")
    nodes = can.nodes or default_nodes(cfg.node_ids(), cfg.controller.rate_hz)
    sync_at = default_sync_at(cfg.controller.rate_hz, getattr(can, "sync_at", "auto"))
    if read_timeout is None:
        # SYNC at read: its TPDOs by 0.8 T (update and RPDOs in the rest); SYNC at write: they
        # have had the period already, a late set is waited for up to half a period
        read_timeout = (0.8 if sync_at == "read" else 0.5) * T
    kw = dict(node_ids=cfg.node_ids(), nodes=nodes, calibration=calibration,
              read_timeout=read_timeout, enable_timeout=5.0, probe_timeout=0.2,
              time_fn=time_fn, listeners=list(listeners), busy_wait=busy_wait, sync_at=sync_at)
    if can.interface == "socketcand":
        from drivers.can_bus import socketcand_token

        bus = {"host": can.host, "port": can.port, "token": socketcand_token(can.token_file)}
        return CanDriveSet(interface="socketcand", channel=can.channel, bus_kwargs=bus, **kw)
    if can.interface == "virtual":
        return CanDriveSet(interface="virtual", channel=can.channel, **kw)
    return CanDriveSet(interface=can.interface, channel=can.channel, bitrate=can.bitrate, **kw)


def _read_q(ds):
    """The present joint angles, read when first asked for (the tare of a tool compensation)."""
    def read():
        q, qd = np.zeros(ds.n), np.zeros(ds.n)
        ds.read(q, qd)
        return q
    return read


def open_force_sensor(cfg, ds, cal_file, q_now, *, read_timeout=None, tare=True):
    """(encoder, F/T sensor for the controllers, raw serial sensor, a pre-flight line) of
    ``[drivers.ft]``; sensor, raw and line None if it is disabled.

    With the tool values of the calibration file the sensor is wrapped in
    :class:`firmware_py.tool_compensation.ToolCompensation` (the controllers see the contact
    wrench only) and the returned encoder is the compensation's. With the file's
    ``force_sensor.bias`` the sensor's own tare is cleared (the bias was measured that way);
    without, the sensor is tared here, at ``q_now()`` (the arm at rest, out of contact).
    ``q_now``: the joint angles, or a callable that reads them."""
    ft = cfg.sections.get("drivers.ft")
    if ft is None or not ft.enabled:
        return ds, None, None, None
    from drivers.serial_ft import SerialForceSensor
    from firmware_py.tool_compensation import ToolCompensation

    if not ft.port:
        raise ConfigError("drivers.ft.port", None, "the F/T sensor's tty when drivers.ft.enabled")
    if cfg.robot.urdf is not None:
        raise ConfigError("drivers.ft.enabled", True, "false with robot.urdf (the F/T sensor "
                          "and force control are of the 3-link arm)")
    kw = {} if read_timeout is None else {"read_timeout": read_timeout}
    sensor = SerialForceSensor(ft.port, baud=ft.baud, rate_hz=ft.rate_hz, **kw)
    try:
        comp = None if cal_file is None else ToolCompensation.from_calibration(cal_file, ds, sensor)
        if comp is None:
            if tare:
                sensor.tare(50)
            return ds, sensor, sensor, (f"{ft.port}: " + ("tared, " if tare else "")
                                        + "no tool compensation (no tool in the calibration)")
        if cal_file.force_bias() is not None:
            sensor.clear_tare()
            how = "calibrated bias"
        else:
            comp.tare(q=q_now() if callable(q_now) else q_now)
            how = "tared at the start pose"
        return comp.encoder, comp.force_sensor, sensor, (
            f"{ft.port}: tool {comp.mass:.4g} kg at {', '.join(f'{c:.4g}' for c in comp.cog)} m "
            f"compensated, {how}")
    except BaseException:
        sensor.close()
        raise


def open_telemetry(cfg, controller):
    """The executive's telemetry ring for ``[telemetry] path`` and/or ``live_port`` (the live
    Foxglove view); None: no telemetry."""
    sec = cfg.sections.get("telemetry")
    path = getattr(sec, "path", None) if sec is not None else None
    live = getattr(sec, "live_port", None) if sec is not None else None
    if not path and live is None:
        return None
    from firmware_py.telemetry import Telemetry, sinks_for

    tel = Telemetry.for_controller(controller, capacity=max(1 << 16, sec.capacity),
                                   decimation=sec.decimation)
    tel.sinks = []
    if live is not None:                     # first: a taken port fails before a file opens
        from firmware_py.telemetry_live import LiveSink

        tel.sinks.append(LiveSink(tel.columns, port=live))
    if path:
        try:
            tel.sinks += sinks_for(path, tel.columns)
        except BaseException:
            for sink in tel.sinks:
                sink.close()
            raise
    return tel


# ------------------------------------------------------------------------------- the builder
def build(cfg, *, clock, setup=None, model=None, gains=None, options=None, n_steps=None,
          listeners=(), read_timeout=None, busy_wait=False, safety=None, calibration=None,
          torque_offset=None, wrap_encoder=None, wrap_force_sensor=None,
          ft_read_timeout=None, tare=True) -> System:
    """The running system of ``cfg`` on its buses (not armed: the drives are NMT-started and
    answer SYNCs, the power stage is off until ``system.drives.enable()``).

    ``clock``: the executive's clock. ``setup``: a prepared run (default :func:`plan`; a force
    scenario brings its own); ``model``/``gains``/``options``: overrides of the config's model
    (default: the calibration file's identified payload and friction), gains and [nn].
    ``safety``: a SafetyConfig instead of the config's [limits]/[recovery]. ``calibration``/
    ``torque_offset``: the drives' calibration and the amplifier offsets instead of the file's.
    ``listeners``: extra python-can listeners on the bus (a CAN log). ``wrap_encoder(hw)`` /
    ``wrap_force_sensor(sensor, drives)``: wrappers the caller puts around the hardware.
    """
    from drivers.base import Hardware
    from firmware_py.executive import Executive, Recorder
    from firmware_py.system.hardware import OffsetAmplifier

    cal_file = load_calibration(cfg)
    if setup is None:
        setup = plan(cfg, model=model, gains=gains, options=options, cal_file=cal_file)
    n_steps = setup.n_steps if n_steps is None else int(n_steps)
    if calibration is None:
        calibration = drive_calibration(cfg, cal_file)
    if torque_offset is None and cal_file is not None:
        torque_offset = cal_file.torque_offset()
    lines = []
    ds = open_drives(cfg, clock.now, calibration, listeners=listeners, read_timeout=read_timeout,
                     busy_wait=busy_wait)
    raw = None
    try:
        encoder, sensor = ds, None
        ft = cfg.sections.get("drivers.ft")
        if ft is not None and ft.enabled:
            encoder, sensor, raw, line = open_force_sensor(cfg, ds, cal_file, _read_q(ds),
                                                           read_timeout=ft_read_timeout, tare=tare)
            lines.append(("force sensor", line))
            if wrap_force_sensor is not None:
                sensor = wrap_force_sensor(sensor, ds)
        amp = ds if torque_offset is None else OffsetAmplifier(ds, torque_offset)
        hw = Hardware(encoder, amp, sensor)
        sync_offset = getattr(cfg.controller, "sync_offset", 0.0) or 0.0
        if sync_offset:    # each sample predicted to when its torque acts (docs/schemes.md)
            from firmware_py.controllers.sync_offset import SyncOffsetEncoder

            hw.encoder = SyncOffsetEncoder(hw.encoder, sync_offset, setup.T)
        if wrap_encoder is not None:
            hw = wrap_encoder(hw)
        tel = open_telemetry(cfg, setup.controller)
        for sink in getattr(tel, "sinks", None) or ():
            if getattr(sink, "url", None):
                lines.append(("live view", f"{sink.url} (Foxglove: Open connection)"))
        rec = Recorder(n_steps + 1, setup.table.q.shape[1])
        from firmware_py.safety import with_drive_limits

        # the clamp is before the codec: never above the drives' range (the calibration's rated
        # torque here; the drives' own 0x6072 x 0x6076 once configured: SafetyLayer.
        # apply_drive_limits before enable())
        safety = with_drive_limits(cfg.safety_config() if safety is None else safety, ds)
        ex = Executive(setup.controller, hw, setup.table, clock, rec, safety=safety,
                       telemetry=tel)
    except BaseException:
        for obj in (raw, ds):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001
                    pass
        raise
    if cal_file is not None and getattr(setup.model, "params", None) is not None and \
            setup.model.params.payload > 0:
        p = setup.model.params
        lines.append(("model", f"identified payload {p.payload:.4g} kg, friction "
                      + ", ".join(f"{a:.3g}+{b:.3g} qd" for a, b in zip(p.coulomb, p.viscous))))
    return System(cfg=cfg, setup=setup, drives=ds, hardware=hw, executive=ex, recorder=rec,
                  n_steps=n_steps, calibration=cal_file, force_sensor=raw, telemetry=tel,
                  preflight=lines)
