"""The plain verdict at the end of every run: ``nnctl simulate``, ``nnctl hil`` (tracking and
``--scenario``) and ``nnctl run`` all print these lines, built here and nowhere else.

A verdict says what ran (scheme, gains, eta), whether it tracked, the peak torque against the
limit, the loop misses, and what the columns mean. It is computed from the run's result only:

- **tracked** means the RMS joint position error of the *last* cycle, sqrt(E_p / N) with N the
  samples per cycle, is at most :data:`TRACK_RMS_RAD`; on a HIL run it is judged on the
  emulator's true joint states (what the arm did), not on the encoder readings. A safe stop or
  a non-finite error is "did not track". The threshold is printed with the figure.
- the thesis's figure (``thesis``, from :func:`lab.reproduce.tables.thesis_figure`) is printed
  beside ours as a ratio; it never decides the verdict.
- a **miss** is a cycle the executive skipped (overrun skip-ahead) or one that ran on a stale
  read; **latency** is the wall time from a cycle's release to the end of its work. In
  lockstep the simulated clock waits for a slow cycle, so a long latency is not a miss there;
  the line says how many cycles took longer than the period.
"""
from __future__ import annotations

import math

#: "tracked": RMS joint position error of the last cycle at most this (rad, ~0.57 degrees)
TRACK_RMS_RAD = 0.01
METRICS_DOC = "docs/trajectories.md#metrics"
COLUMNS = ("columns: E_p = sum over one cycle's samples of |q_d - q|^2 (rad^2), E_v the same "
           "for the joint velocities ((rad/s)^2), E_c for the tip position (m^2)")
TRUE_COLUMN = ("'E_p true' = E_p on the emulator's true joint states instead of the encoder "
               "readings the controller saw (encoder zero offsets and noise show up there)")


def _fmt_vec(v, fmt="{:g}") -> str:
    vals = [fmt.format(x) for x in v]
    return vals[0] if len(set(vals)) == 1 else "/".join(vals)


def samples_per_cycle(result: dict) -> int | None:
    """N of the run's trajectory at its period (None if unknown)."""
    try:
        from firmware_py.controllers import CONTROLLERS
        from firmware_py.trajectories import make

        chapter = CONTROLLERS[result["controller"]][1]
        return int(round(make(result["trajectory"], chapter).cycle / float(result["T"])))
    except (KeyError, TypeError, ValueError, ImportError):
        return None


def ran_line(result: dict, where: str) -> str:
    g = result.get("gains") or {}
    diag = result.get("diagnostics") or {}
    parts = [f"ran: {result.get('controller')} on {result.get('trajectory')}, {where}, "
             f"{len(result.get('cycles', []))} complete trajectory cycles"]
    if g:
        parts.append(f"K_P {_fmt_vec(g['kp'])}, K_D {_fmt_vec(g['kd'])}")
    if diag.get("eta") is not None:
        parts.append(f"eta {diag['eta']:g}" + (f" (alpha {diag['alpha']:g})"
                                               if diag.get("alpha") is not None else ""))
    else:
        parts.append("no learning (no eta)")
    return ", ".join(parts)


def tracking_line(result: dict, thesis: dict | None = None) -> str:
    """'tracked' / 'did not track', from the last cycle's measured E_p against the threshold."""
    cycles = result.get("cycles") or []
    n = samples_per_cycle(result)
    true = result.get("cycles_true")
    judged = true if true else cycles
    on = "the emulator's true joint states" if true else "the measured joint states"
    if not judged or n is None:
        return "tracking: no complete cycle, no verdict"
    ep = judged[-1]["E_p"]
    rms = math.sqrt(ep / n) if isinstance(ep, (int, float)) and math.isfinite(ep) and ep >= 0 \
        else math.inf
    stopped = result.get("safe_stop")
    ok = rms <= TRACK_RMS_RAD and not stopped
    word = "tracked" if ok else "did NOT track"
    err = f"{rms * 1e3:.3g} mrad" if rms < 0.1 else f"{rms:.3g} rad"
    line = (f"tracking: {word}: last-cycle RMS joint error {err} on {on} "
            f"(threshold {TRACK_RMS_RAD * 1e3:g} mrad = sqrt(E_p / {n}))")
    if stopped:
        line += f"; safe stop: {stopped}"
    if thesis and thesis.get("E_p") is not None and cycles:
        ours = cycles[-1]["E_p"]
        ratio = ours / thesis["E_p"] if thesis["E_p"] else math.inf
        eta = thesis.get("eta")
        line += (f"\n  thesis {thesis['id']} ({thesis['label']}, {thesis['which']}"
                 + (f", eta {eta:g}" if eta is not None else "") + f"): E_p {thesis['E_p']:g}; "
                 f"ours {ours:.3g} measured, {ratio:.3g}x the thesis")
    elif thesis is None:
        line += "\n  thesis: no published figure for this scheme, trajectory and gains"
    return line


def torque_line(torque: dict | None) -> str:
    if not torque or torque.get("peak_nm") is None:
        return "torque: not recorded"
    peak = torque["peak_nm"]
    mx = torque.get("max_nm")
    joints = "/".join(str(i + 1) for i in range(len(peak)))
    line = f"torque: peak commanded |tau| {_fmt_vec(peak, '{:.1f}')} N m (joints {joints})"
    if mx is None or all(m is None or not math.isfinite(m) for m in mx):
        return line + f" vs max: none ({torque.get('max_source', 'no limit set')})"
    pct = [100.0 * p / m if m and math.isfinite(m) else float("nan") for p, m in zip(peak, mx)]
    line += (f" vs max {_fmt_vec(mx, '{:.0f}')} N m ({torque.get('max_source', 'limit')}): "
             f"{_fmt_vec(pct, '{:.0f}')} %")
    sat = torque.get("saturated")
    if sat is not None:
        line += f"; the drives clamped {sum(sat)} updates to their max"
    return line


def loop_line(result: dict) -> str:
    loop, h = result.get("loop"), result.get("hil") or result.get("run") or {}
    if not loop:
        return "loop: offline simulation (simulated time: no deadlines, no misses possible)"
    cycles = h.get("cycles_run", loop.get("cycles"))
    lat = loop.get("latency_us") or {}
    period_us = 1e6 / h["rate_hz"] if h.get("rate_hz") else None
    line = (f"loop: missed {loop['missed']} of {cycles} cycles (a miss = a skipped cycle or a "
            f"stale read)")
    if lat:
        line += (f"; latency (release to end of the cycle's work, wall time) p50 "
                 f"{lat.get('p50', lat.get('median', 0)):.0f} us, max {lat.get('max', 0):.0f} us")
    over = loop.get("over_period")
    if period_us is not None and over is not None:
        line += f", {over} cycles longer than the {period_us:.0f} us period"
    if h.get("clock") == "lockstep":
        line += "; lockstep: the simulated clock waits for a slow cycle, so those are not misses"
    elif h.get("clock") == "realtime" and over:
        line += "; real time: each of those is an overrun or ran late"
    return line


def joint_verdict(result: dict, where: str, thesis: dict | None = None) -> list[str]:
    """The verdict lines of a joint tracking run (simulate, hil, run)."""
    lines = ["verdict:", "  " + ran_line(result, where)]
    lines += ["  " + ln for ln in tracking_line(result, thesis).split("\n")]
    lines += ["  " + torque_line(result.get("torque")), "  " + loop_line(result),
              "  " + COLUMNS + (";\n  " + TRUE_COLUMN if result.get("cycles_true") else "")
              + f" ({METRICS_DOC})"]
    return lines


#: force scenarios: the thesis's 8.2.6 figures the verdict compares with
FORCE_THESIS = {"overshoot_pct": 60.0, "settling_s": 2.0, "motion_max_dev_pct": 20.0}
FORCE_TRACK_PCT = 20.0     # "held the force": steady error within this % of f_d


def force_verdict(r: dict) -> list[str]:
    """The verdict lines of a force scenario (``nnctl hil --scenario``)."""
    f = r.get("force_true") or r["force"]
    on = "the true contact force" if r.get("force_true") else "the measured force"
    lines = ["verdict:", f"  ran: {r['scenario']} (raic, eta {r['eta']:g}), HIL "
             f"{r['hil']['transport']} {r['hil']['clock']} {r['hil']['rate_hz']:g} Hz"]
    fd = r.get("fd_n") or f.get("fd_n")
    ss, over, settle = f.get("steady_error_n"), f.get("overshoot_pct"), f.get("settling_s")
    if ss is None or fd is None:
        ok, fig = False, "no contact or no steady state"
    else:
        ok = abs(ss) <= FORCE_TRACK_PCT / 100.0 * fd and settle is not None and \
            not r.get("safe_stop")
        fig = f"steady error {ss:.2f} N of f_d {fd:g} N"
    lines.append(f"  force: {'held' if ok else 'did NOT hold'} the force on {on}: {fig} "
                 f"(threshold {FORCE_TRACK_PCT:g} % of f_d, and settled)")
    th = FORCE_THESIS
    lines.append("  thesis 8.2.6: overshoot ~{:g} %, settling ~{:g} s, motion deviation +-{:g} %; "
                 "ours {} %, {} s, {} %".format(
                     th["overshoot_pct"], th["settling_s"], th["motion_max_dev_pct"],
                     "-" if over is None else f"{over:.0f}",
                     "-" if settle is None else f"{settle:.2f}",
                     "-" if f.get("motion_max_dev_pct") is None
                     else f"{f['motion_max_dev_pct']:.0f}"))
    lines.append("  " + torque_line(r.get("torque")))
    lines.append("  " + loop_line(r))
    lines.append("  columns: overshoot = max (f - f_d)/f_d after contact; settling = time from "
                 "contact until |f - f_d| stays in the band; docs/force.md")
    return lines


def torque_summary(tau, limit=None, source: str = "", saturated=None) -> dict:
    """The ``torque`` block of a result: peak |tau| per joint from a (n, 3) torque log."""
    import numpy as np

    tau = np.asarray(tau, float)
    peak = np.max(np.abs(tau), axis=0).tolist() if tau.size else [0.0, 0.0, 0.0]
    out = {"peak_nm": peak, "max_nm": None if limit is None else [float(x) for x in limit],
           "max_source": source}
    if saturated is not None:
        out["saturated"] = list(saturated)
    return out


def force_sim_verdict(r: dict, eta=None) -> list[str]:
    """The verdict lines of an offline force simulation (``nnctl simulate --controller raic``)."""
    m = r.get("metrics") or {}
    ss, fd, settle = m.get("ss_error"), m.get("fd_ss"), m.get("settling_s")
    g = r.get("gains") or {}
    env = r.get("environment") if isinstance(r.get("environment"), dict) else {}
    ran = (f"  ran: {r.get('controller')} on the {env.get('surface', '?')} surface "
           f"(k_e {env.get('ke', '?')}), offline T = {float(r.get('T', 0)) * 1e3:g} ms")
    if g:
        ran += f", K_P {_fmt_vec(g['kp'])}, K_D {_fmt_vec(g['kd'])}"
    ran += f", eta {eta:g}" if eta is not None else ""
    if ss is None or fd is None or not fd:
        held, fig = False, "no steady state"
    else:
        held = abs(ss) <= FORCE_TRACK_PCT / 100.0 * abs(fd) and settle is not None
        st = "-" if settle is None else f"{settle:.2f}"
        fig = f"steady error {ss:.3g} N of f_d {fd:.3g} N, settling {st} s"
    return ["verdict:", ran,
            f"  force: {'held' if held else 'did NOT hold'} the force: {fig} (threshold "
            f"{FORCE_TRACK_PCT:g} % of f_d over the last 20 % of the run, and settled)",
            "  thesis: see nnctl reproduce list (Ch. 7-8 figures) for the published runs",
            "  torque: not recorded in the force simulation",
            "  loop: offline simulation (simulated time: no deadlines, no misses possible)",
            "  columns: docs/force.md (contact_s, overshoot_pct, settling_s, f_ss, ss_error, "
            "rms_force_error)"]
