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
  5. clean stop, on every way out once armed: the torque ramps to zero over ``RAMP_S``, the
     drives brake and are disabled, the telemetry's completeness is reported, the network's
     weights are checkpointed (to the fallback path if the configured one fails), the bus is
     released. A second SIGINT/SIGTERM during the stop is noted and ignored.

Exit codes (EXIT_*, docs/reliability.md): 0 completed or stopped on request, 2 bad config,
3 a pre-flight check failed, 4 the safety layer stopped the robot, 5 the bus or a drive failed
during the run, 6 the run ended with 0 but the checkpoint was not written to checkpoint.path
(it went to the fallback path, or was lost) or the telemetry log is incomplete (the reason is
printed; with 4 or 5 the code stays 4 / 5 and the data problem is printed too).
"""
from __future__ import annotations

import math
import signal

import numpy as np


from firmware_py.errors import ConfigError, check_steps

EXIT_OK, EXIT_CONFIG, EXIT_PREFLIGHT, EXIT_SAFE_STOP, EXIT_DRIVE = 0, 2, 3, 4, 5
EXIT_DATA = 6           # the run ended well, but its checkpoint or telemetry was not saved as set
RAMP_S = 0.2            # torque ramp to zero on a requested stop
MAX_DURATION_S = 86_400.0


class StopRequested(BaseException):
    """Raised by the SIGINT/SIGTERM handler inside the loop (BaseException: never swallowed by
    an ``except Exception`` in a driver)."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _check(report, name, ok, detail=""):
    report.append({"check": name, "ok": bool(ok), "detail": detail})
    return ok


START_TOLERANCE = 0.05  # rad: the arm must rest this close to the trajectory's first sample


def preflight(cfg, ds, waive_rt: bool, rt_session, q_start=None) -> list:
    report = []
    _check(report, "config", True, cfg.source + (f" ({len(cfg.warnings)} warnings)"
                                                   if cfg.warnings else ""))
    lim = cfg.limits if cfg.robot.urdf is None else cfg.safety_config()   # a URDF's: n joints
    _check(report, "limits", all(a < b for a, b in zip(lim.q_min, lim.q_max)),
           "q_min < q_max on every joint")
    # every drive answers a SYNC (NMT start; CiA 402 stays switch-on-disabled: no torque)
    answered = ds.probe(attempts=10)
    _check(report, "drives", all(answered),
           "nodes " + ", ".join(f"{n}: {'answers' if a else 'SILENT'}"
                                for n, a in zip(ds.node_ids, answered)))
    if q_start is not None and all(answered):
        q, qd = np.zeros(len(ds.node_ids)), np.zeros(len(ds.node_ids))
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


def run(cfg, *, dry_run=False, waive_rt=False, duration=None, out=print,
        restore_signals=True) -> int:
    """``nnctl run``: build the system from ``cfg`` (firmware_py.system.builder, the same wiring
    ``nnctl hil`` runs), pre-flight, arm, run, stop; the exit code.

    Once armed, every way out (completed, safe stop, SIGINT/SIGTERM, a second signal during the
    stop, a bus failure) goes through the same clean stop: ramp, brake, tracking, telemetry
    status and the checkpoint (:func:`_checkpoint`: the fallback path if the configured one
    fails). A signal during the stop is noted, never allowed to interrupt it. With
    ``restore_signals`` False (``nnctl run``) SIGINT/SIGTERM are ignored once the stop is
    complete, so that a late signal cannot turn the run's exit code into an interrupt (130, or
    -2 during the interpreter's exit, which resets Python-level handlers)."""
    from firmware_py.rt.realtime import RealtimeClock, RealtimeConfig, RealtimeSession
    from firmware_py.system.builder import build

    c = cfg.controller
    T = 1.0 / c.rate_hz
    n_steps = None
    if duration is not None:
        if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_S):
            raise ConfigError("duration", duration, f"a number of seconds in (0, {MAX_DURATION_S:g}]")
        n_steps = check_steps("duration", duration, max(1, int(round(duration / T))))
    clock = RealtimeClock()
    rts = cfg.sections.get("realtime")
    rt = RealtimeSession(RealtimeConfig(priority=rts.priority if rts is not None else 20,
                                        cpus=rts.cpus if rts is not None else None,
                                        require=False))
    system = build(cfg, clock=clock, n_steps=n_steps)
    ds, setup, ex = system.drives, system.setup, system.executive
    status = {"armed": False, "stopped": None, "signals": 0, "stopping": False,
              "requested": None}
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):
        status["signals"] += 1
        if status["stopping"]:            # the first one stops the run; later ones are noted only
            return
        status["stopping"] = True
        status["requested"] = signal.Signals(signum).name
        if status["armed"] and not ex._running and ex.cycles > 0:
            return    # the loop is winding down (its own finally): noted, the stop follows it
        raise StopRequested(signum)

    try:
        rt.apply()
        checks = preflight(cfg, ds, waive_rt, rt, q_start=setup.table.q[0])
        for name, line in system.preflight:
            _check(checks, name, True, line)
        for ch in checks:
            out(f"pre-flight {ch['check']:<12} {'ok  ' if ch['ok'] else 'FAIL'} {ch['detail']}")
        if not all(ch["ok"] for ch in checks):
            return EXIT_PREFLIGHT
        from firmware_py.safety import limits_line

        if dry_run:
            out(limits_line(ex.safety.config, source="config"))
            out("dry run: every check passed; drives not enabled")
            return EXIT_OK
        ds.configure()          # SDO start-up now: the drives' own max torque (0x6072 x 0x6076)
        ex.safety.apply_drive_limits(ds)        # the clamp never above it
        out(limits_line(ex.safety.config, source="config"))
        ex.warmup()             # compile every kernel now: the first armed cycle runs at speed
        try:
            for s in old:
                signal.signal(s, on_signal)
            ds.enable()
        except StopRequested as sig:
            out(f"stopped: {sig} (requested) before arming: no cycle ran; checkpoint not written "
                "(the network has not run)")
            return EXIT_OK
        return _armed(cfg, system, status, clock, T, out)
    finally:
        status["stopping"] = True         # a signal from here on is noted only: the drives are
        try:                              # braked and disabled, the bus is released
            ds.brake()
            ds.disable()
            if status["armed"]:
                out("drives braked and disabled")
        finally:
            try:
                system.close()
                rt.restore()
            finally:           # the run is over: its exit code stands (see restore_signals)
                for s, h in old.items():
                    signal.signal(s, h if restore_signals else signal.SIG_IGN)


def _armed(cfg, system, status, clock, T, out) -> int:
    """From arming to the end of the clean stop; every path ends in the checkpoint."""
    ds, setup, ex, c = system.drives, system.setup, system.executive, cfg.controller
    code = EXIT_OK
    try:
        try:
            status["armed"] = True
            out(f"armed: drives {', '.join(map(str, ds.node_ids))} operation enabled; running "
                f"{c.name} on {setup.table.name} at {c.rate_hz:g} Hz")
            ex.run(system.n_steps)
        finally:
            status["stopping"] = True     # from here on a signal is noted, never raised
        status["stopped"] = ex.stopped_reason or "completed"
        if ex.stopped_reason:
            code = EXIT_SAFE_STOP
        if status["requested"]:           # it came as the loop was ending: the loop's outcome
            out(f"note: {status['requested']} arrived as the loop ended; the run is reported as "
                "it ended")
            _quietly(_ramp_to_zero, ds, ex.tau, T, clock)
    except StopRequested as sig:
        status["stopped"] = f"{sig} (requested)"
        _quietly(_ramp_to_zero, ds, ex.tau, T, clock)
    except Exception as exc:  # noqa: BLE001 - a transport failure ends in the safe state
        status["stopped"] = f"DRIVE_OR_BUS: {exc}"
        code = EXIT_DRIVE
    out(f"stopped: {status['stopped']} after {ex.k} cycles")
    from firmware_py.safety import peak_line

    out(peak_line(ex.safety.peak_torque()))
    _quietly(_tracking, system.recorder, setup.table.n, out)
    _quietly(_print_verdict, cfg, system, clock, out)
    data_ok = _telemetry_status(system, out)
    data_ok = _checkpoint(cfg, setup.controller, out, cycle=int(ex.k)) and data_ok
    if status["signals"] > 1:
        out(f"note: {status['signals'] - 1} more signal(s) during the stop were ignored: the "
            "stop and the checkpoint always complete")
    if code == EXIT_OK and not data_ok:
        code = EXIT_DATA
    return code


def _quietly(fn, *a):
    """A step of the clean stop that must not prevent the next ones (the checkpoint)."""
    try:
        fn(*a)
    except Exception as exc:  # noqa: BLE001 - reported; the stop goes on
        import sys

        print(f"nnctl run: {getattr(fn, '__name__', fn)} failed during the stop: {exc}",
              file=sys.stderr)


def _telemetry_status(system, out) -> bool:
    """The telemetry log's completeness (the writer is stopped first: the log is final)."""
    tel = system.telemetry
    if tel is None:
        return True
    try:
        tel.stop_writer()
    except Exception:  # noqa: BLE001
        pass
    st = tel.status()
    paths = ", ".join(p for p in st["paths"] if p)
    if st["telemetry_complete"]:
        out(f"telemetry: {st['records']} records in {paths} (complete)")
        return True
    out(f"telemetry: INCOMPLETE ({paths}): {st['telemetry_error']}")
    return False


def _ramp_to_zero(ds, tau_last, T, clock):
    """Scale the last command to zero over RAMP_S, one write per period, then brake."""
    n = max(1, int(math.ceil(RAMP_S / T)))
    tau = np.array(tau_last, dtype=float)
    q, qd = np.zeros(tau.shape[0]), np.zeros(tau.shape[0])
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


def _print_verdict(cfg, system, clock, out) -> None:
    for line in _verdict(cfg, system, clock):
        out(line)


def _verdict(cfg, system, clock) -> list:
    """The run's verdict lines (firmware_py.system.verdict), as nnctl hil prints them."""
    from firmware_py.system.setup import tracking_result
    from firmware_py.system.verdict import joint_verdict, torque_summary

    ex, rec, setup = system.executive, system.recorder, system.setup
    try:
        r = tracking_result(setup, rec, uncertainty=cfg.robot.uncertainty,
                            stopped_reason=ex.stopped_reason)
    except Exception as exc:  # noqa: BLE001 - a report never turns a stop into a crash
        return [f"verdict: not available ({exc})"]
    drive = getattr(system.drives, "max_torque", None)
    tmax = [float(v) for v in cfg.limits.tau_max]
    if drive is not None:
        tmax = [min(a, float(b)) if b == b else a for a, b in zip(tmax, drive)]
    r["torque"] = torque_summary(rec.tau[:rec.n], tmax, "min of drive 0x6072 and [limits] "
                                 "tau_max")
    try:
        lat = ex.summary().get("latency_us") or {}     # the executive's own timing window
    except Exception:  # noqa: BLE001
        lat = {}
    r["run"] = {"rate_hz": cfg.controller.rate_hz, "clock": "realtime", "cycles_run": ex.cycles}
    r["loop"] = {"missed": int(ex.missed), "latency_us": lat}
    return joint_verdict(r, f"robot {cfg.robot.id} {cfg.controller.rate_hz:g} Hz")


def fallback_checkpoint_path(cfg) -> str:
    """Where the shutdown checkpoint goes when ``checkpoint.path`` cannot be written:
    ``checkpoint.fallback_path``, else nnctl-checkpoint-ROBOT-PID.npz in the temp directory."""
    import os
    import tempfile

    ck = cfg.sections.get("checkpoint")
    fb = getattr(ck, "fallback_path", None) if ck is not None else None
    return fb or os.path.join(tempfile.gettempdir(),
                              f"nnctl-checkpoint-{cfg.robot.id}-{os.getpid()}.npz")


def _why(exc) -> str:
    if isinstance(exc, ConfigError):
        return exc.allowed
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror + (f": {exc.filename}" if exc.filename else "")
    return f"{type(exc).__name__}: {exc}"


def _checkpoint(cfg, controller, out, cycle: int = 0) -> bool:
    """The shutdown checkpoint of the network's weights; True if it is where the config says
    (or none is configured). A failed write is retried at the fallback path, and said so."""
    net = getattr(controller, "net", None)
    ck = cfg.sections.get("checkpoint")
    if net is None or ck is None or not getattr(ck, "path", None):
        return True
    from firmware_py.checkpoint import save_checkpoint

    try:
        save_checkpoint(ck.path, net, robot_id=cfg.robot.id, cycle=cycle, field="checkpoint.path")
        out(f"checkpoint: {ck.path}")
        return True
    except Exception as exc:  # noqa: BLE001 - any failure: said so, then the fallback
        first = _why(exc)
    fb = fallback_checkpoint_path(cfg)
    try:
        save_checkpoint(fb, net, robot_id=cfg.robot.id, cycle=cycle,
                        field="checkpoint.fallback_path")
        out(f"checkpoint: FAILED at {ck.path} ({first}); written to the fallback {fb} instead")
    except Exception as exc:  # noqa: BLE001 - reported, exit 6: never a traceback
        second = _why(exc)
        out(f"checkpoint: FAILED at {ck.path} ({first}) and at the fallback {fb} ({second}): "
            "the learned weights of this run are lost")
    return False
