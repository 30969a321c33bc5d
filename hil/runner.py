"""The HIL job behind ``nnctl hil``: :func:`run_hil` and the emulator process it starts.

:func:`run_hil` turns its settings into a deployment config (:func:`hil_config`: ``--config``
with the flags laid over it) and hands it to :func:`hil.harness.run`, which starts the emulator,
points the config's bus at it, builds the system with the same builder as ``nnctl run``
(firmware_py.system.builder), runs it and scores it against the emulator's truth. Also here:
:class:`EmulatorProcess` (``python -m hil.emulator`` in its own process group, watching its
stdin, PR_SET_PDEATHSIG; stopped with a timeout, then SIGTERM / SIGKILL, also after Ctrl-C,
SIGTERM, an error on our side or at interpreter exit), the HIL clocks (lockstep: the SYNC
handshake paces the loop; real time: sleep + a short spin to each release) and :func:`densify`.

The result is the ``nnctl simulate`` JSON (:func:`firmware_py.system.setup.tracking_result`,
scored on the measured joint states the controller saw) plus ``cycles_true`` (the same metrics
on the emulator's true states: encoder zero offsets show up here), ``loop`` and ``bus``.
"""
from __future__ import annotations

import math
import os


from drivers.can_drives import DriveCalibration
from firmware_py.errors import ConfigError

HIL_TRANSPORTS = ("socketcand", "slcan", "virtual")
HIL_CLOCKS = ("lockstep", "realtime")
CAN_LOG_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc")



def check_options(*, transport: str, clock: str, rate: float, can_log: str | None,
                  cycles: int) -> float:
    """Validate the HIL-specific options; returns the period T."""
    if transport not in HIL_TRANSPORTS:
        raise ConfigError("transport", transport, "one of " + ", ".join(HIL_TRANSPORTS))
    if clock not in HIL_CLOCKS:
        raise ConfigError("clock", clock, "one of " + ", ".join(HIL_CLOCKS))
    if not isinstance(rate, (int, float)) or not math.isfinite(rate) or not 1 <= rate <= 10_000:
        raise ConfigError("rate", rate, "a control rate in 1..10000 Hz")
    if isinstance(cycles, bool) or not isinstance(cycles, int) or cycles < 1:
        raise ConfigError("cycles", cycles, "an integer >= 1")
    if can_log is not None:
        suffix = os.path.splitext(can_log)[1].lower()
        if suffix not in CAN_LOG_SUFFIXES:
            raise ConfigError("can-log", can_log, "a file name ending in " + ", ".join(CAN_LOG_SUFFIXES))
        from firmware_py import files

        files.check_output(can_log, "can-log", what="CAN log")   # no dir / FIFO / device
    return 1.0 / rate


def hil_config(controller: str, trajectory: str | None, *, cycles: int = 2, rate: float = 200.0,
               transport: str = "socketcand", bitrate: int = 1_000_000, node_ids=(1, 2, 3),
               ft: bool = False, ft_baud: int = 921_600, telemetry_path: str | None = None,
               uncertainty: bool = True, sync_offset: float = 0.0, base=None,
               live_port: int | None = None):
    """The deployment config of a HIL run: ``base`` (``--config``; None: the defaults of
    firmware_py.config, robot id ``emulator``) with these settings laid over it. The bus
    endpoints are filled in once the emulator runs (:meth:`hil.harness.HilRun.point_bus`)."""
    from drivers import ft_protocol as ftp
    from firmware_py.config import validate

    doc = {"robot": {"uncertainty": bool(uncertainty)},
           "controller": {"name": controller, "cycles": cycles, "rate_hz": rate,
                          "sync_offset": float(sync_offset)},
           "drivers.can": {"interface": transport, "bitrate": bitrate,
                           "node_ids": list(node_ids)},
           "drivers.ft": {"enabled": bool(ft), "baud": ft_baud,
                          "rate_hz": min(1000, ftp.max_rate_hz(ft_baud))}}
    if trajectory is not None:
        doc["controller"]["trajectory"] = trajectory
    if telemetry_path is not None or live_port is not None:
        doc["telemetry"] = {k: v for k, v in (("path", telemetry_path), ("live_port", live_port))
                            if v is not None}
    if base is None:
        doc["robot"]["id"] = "emulator"
        return validate(doc, "nnctl hil")
    return base.override(doc, source=f"{base.source} (+ nnctl hil flags)")


def run_hil(controller: str, trajectory: str, *, cycles: int = 2, rate: float = 200.0,
            transport: str = "socketcand", clock: str = "lockstep", can_log: str | None = None,
            gains=None, options: dict | None = None, seed: int = 0,
            imperfections: str = "default", uncertainty: bool = True, bitrate: int = 1_000_000,
            ft: bool = False, calibration: DriveCalibration | None = None, torque_offset=None,
            read_timeout: float | None = None, spin_s: float = 0.0002,
            rt_priority: int | None = None, busy_poll: bool = False,
            node_ids=(1, 2, 3), channel: str | None = None, ft_port: str | None = None,
            ft_baud: int = 921_600, faults=None, safety=None,
            telemetry_path: str | None = None, model=None, setup=None,
            sync_offset: float = 0.0, config=None, progress=None,
            live_port: int | None = None) -> dict:
    """Run one scheme on one trajectory against the emulator; the JSON-ready result.

    The run's deployment config is ``config`` (a DeploymentConfig, e.g. ``--config``; None: the
    defaults) with the keyword settings laid over it (:func:`hil_config`); it goes through the
    same builder as ``nnctl run`` (:mod:`hil.harness`). ``safety`` (default: the config's
    [limits] and [recovery]; without a config the arm's limits of
    firmware_py.limits as nnctl simulate uses them; the watchdog off in lockstep), ``gains``, ``options``, ``model``,
    ``calibration``/``torque_offset`` and a prepared ``setup`` (e.g. a force scenario's) override
    the config's values.

    ``channel`` attaches to a bus that is already there instead of starting the emulator: the
    SLCAN adapter's tty, or ``HOST:PORT`` of a socketcand server (``nnctl emulate``, or the
    robot); ``ft_port`` likewise for the F/T sensor. Without the emulator's report the result
    lacks ``cycles_true`` and the drive-side counters (bus load: None).

    ``faults``: a :class:`hil.faults.Scenario` to inject (emulator side and controller side;
    the result gets ``fault_run``). ``rt_priority`` (default: 20 with the real-time clock, 0 in
    lockstep): SCHED_FIFO priority of this process and of the emulator; refused permission
    falls back to normal scheduling, and the result says which was in effect. ``busy_poll``:
    master and emulator poll without sleeping (only sensible on otherwise idle CPUs).
    """
    from hil import harness

    check_options(transport=transport, clock=clock, rate=rate, can_log=can_log, cycles=cycles)
    opts = _hil_options(transport=transport, clock=clock, channel=channel, ft_port=ft_port,
                        seed=seed, imperfections=imperfections, can_log=can_log, faults=faults,
                        read_timeout=read_timeout, spin_s=spin_s, rt_priority=rt_priority,
                        busy_poll=busy_poll)
    opts.progress = progress        # progress(done, total) while the loop runs (nnctl's bar)
    ft = bool(ft or ft_port is not None or ft_baud != 921_600)
    if setup is not None:
        controller, trajectory = getattr(setup, "controller_name", controller), None
    try:
        cfg = hil_config(controller, trajectory, cycles=cycles, rate=rate, transport=transport,
                         bitrate=bitrate, node_ids=node_ids, ft=ft, ft_baud=ft_baud,
                         telemetry_path=telemetry_path, uncertainty=uncertainty,
                         sync_offset=sync_offset, base=config, live_port=live_port)
    except ConfigError as exc:      # name the flag, not the config key
        raise ConfigError(_FLAG_OF.get(exc.field, exc.field), exc.value, exc.allowed) from None
    if safety is None:
        # limits in every run: the config's [limits], else the arm's table (firmware_py.limits
        # via run_safety, as nnctl simulate and nnctl hil); SafetyConfig() only if passed
        from firmware_py.safety import robot_limits, run_safety

        safety = cfg.safety_config() if config is not None else \
            run_safety(robot_limits(model), realtime=clock == "realtime")
    if clock == "lockstep":         # simulated time: no wall-clock watchdog
        safety = safety.with_(watchdog_timeout=None)
    overrides = {"safety": safety}
    for k, v in (("gains", gains), ("options", options), ("model", model),
                 ("calibration", calibration), ("torque_offset", torque_offset)):
        if v is not None:
            overrides[k] = v
    try:
        return harness.run(cfg, opts, setup=setup, **overrides)
    except ConfigError as exc:
        if exc.field == "drivers.can.host" and channel is not None:    # security.allow_remote
            raise ConfigError("channel", channel, exc.allowed) from None
        if exc.field == "T":
            raise ConfigError("rate", rate, f"a rate whose period divides the trajectory cycle "
                              f"({exc.allowed})") from None
        raise


#: config keys -> the nnctl hil flag that sets them (for error messages)
_FLAG_OF = {"drivers.can.node_ids": "node-ids", "drivers.can.bitrate": "bitrate",
            "drivers.can.interface": "transport", "controller.rate_hz": "rate",
            "controller.cycles": "cycles", "controller.name": "controller",
            "controller.trajectory": "trajectory", "drivers.ft.baud": "ft-baud",
            "telemetry.path": "telemetry", "controller.sync_offset": "sync-offset",
            "telemetry.live_port": "live-port"}


def _hil_options(*, transport, clock, channel, ft_port, seed, imperfections, can_log, faults,
                 read_timeout, spin_s, rt_priority, busy_poll):
    """Validate the HIL-only settings into :class:`hil.harness.HilOptions`."""
    from hil.harness import HilOptions

    if imperfections not in ("default", "none"):
        raise ConfigError("imperfections", imperfections, "default or none")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise ConfigError("seed", seed, "an integer in [0, 2^32)")
    attach = channel
    if attach is not None and transport == "virtual":
        raise ConfigError("channel", channel, "only with --transport socketcand or slcan")
    if attach is not None and transport == "socketcand":
        host, _, port = str(channel).rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError("channel", channel, "HOST:PORT of a socketcand server, e.g. 127.0.0.1:29536")
    if attach is not None and transport == "slcan" and not os.path.exists(channel):
        raise ConfigError("channel", channel, "an existing tty of the SLCAN adapter")
    if ft_port is not None and not os.path.exists(ft_port):
        raise ConfigError("ft-port", ft_port, "an existing tty of the F/T sensor")
    if rt_priority is None:
        rt_priority = 20 if clock == "realtime" else 0
    if isinstance(rt_priority, bool) or not isinstance(rt_priority, int) or not 0 <= rt_priority <= 99:
        raise ConfigError("rt-priority", rt_priority, "an integer 0..99 (0: normal scheduling)")
    return HilOptions(clock=clock, transport=transport, attach=attach, ft_port=ft_port,
                      seed=seed, imperfections=imperfections, can_log=can_log, faults=faults,
                      read_timeout=read_timeout, spin_s=spin_s, rt_priority=rt_priority,
                      busy_poll=busy_poll)
