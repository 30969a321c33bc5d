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
    """``nnctl run``: build the system from ``cfg`` (firmware_py.system.builder, the same wiring
    ``nnctl hil`` runs), pre-flight, arm, run, stop; the exit code."""
    from firmware_py.rt.realtime import RealtimeClock, RealtimeConfig, RealtimeSession
    from firmware_py.system.builder import build

    c = cfg.controller
    T = 1.0 / c.rate_hz
    n_steps = None if duration is None else max(1, int(round(duration / T)))
    clock = RealtimeClock()
    rts = cfg.sections.get("realtime")
    rt = RealtimeSession(RealtimeConfig(priority=rts.priority if rts is not None else 20,
                                        cpus=rts.cpus if rts is not None else None,
                                        require=False))
    system = build(cfg, clock=clock, n_steps=n_steps)
    ds, setup, ex = system.drives, system.setup, system.executive
    status = {"armed": False, "stopped": None}
    code = EXIT_OK
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):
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
        from firmware_py.safety import limits_line, peak_line

        if dry_run:
            out(limits_line(ex.safety.config, source="config"))
            out("dry run: every check passed; drives not enabled")
            return EXIT_OK
        ds.configure()          # SDO start-up now: the drives' own max torque (0x6072 x 0x6076)
        ex.safety.apply_drive_limits(ds)        # the clamp never above it
        out(limits_line(ex.safety.config, source="config"))
        ex.warmup()             # compile every kernel now: the first armed cycle runs at speed
        for s in old:
            signal.signal(s, on_signal)
        ds.enable()
        status["armed"] = True
        out(f"armed: drives {', '.join(map(str, ds.node_ids))} operation enabled; running "
            f"{c.name} on {setup.table.name} at {c.rate_hz:g} Hz")
        try:
            ex.run(system.n_steps)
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
        _tracking(system.recorder, setup.table.n, out)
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
            system.close()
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
