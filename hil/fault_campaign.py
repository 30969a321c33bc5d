"""The fault campaign behind ``nnctl hil --faults`` and the real-time soak: one HIL run per
fault (an episode), scored against the reaction table of :mod:`hil.faults`."""
from __future__ import annotations

import os
import time

import numpy as np

from hil.faults import KINDS, Fault, Scenario, episode_report, fault_events, secure_file


def _max_error(fr: dict, fault: Fault, T: float, settle: int = 20):
    t = fr.get("t")
    if t is None or len(t) == 0:
        return None
    k = np.rint(np.asarray(t) / T).astype(np.int64)
    sel = (k >= fault.at) & (k < fault.at + fault.duration + settle)
    if not sel.any():
        return None
    e = np.abs(np.asarray(fr["q"])[sel] - np.asarray(fr["q_d"])[sel])
    e = e[np.isfinite(e)]
    return float(e.max()) if e.size else None


def _episode_log(path):
    """(rows, [(cycle, safety_flags)]) of an episode's telemetry CSV; (None, None) if unreadable."""
    from firmware_py.errors import ConfigError
    from firmware_py.telemetry import read_log

    try:
        log = read_log(path)
    except ConfigError:
        return None, None
    k, fl = log.get("cycle"), log.get("safety_flags")
    if k is None or fl is None:
        return int(log["t"].size), None
    return int(k.size), list(zip(k.tolist(), fl.tolist()))


def _stops(fr: dict) -> list:
    """(cycle, reason) of every safe stop of a run: each recovery's, and the one that stood."""
    out = [(r["stop_cycle"], r["reason"]) for r in fr.get("recoveries") or []]
    final = fr.get("final_stop")
    if final:
        out.append((int(fr.get("k_end", 0)), final.split(":", 1)[0]))
    return out


def run_campaign(scenario: Scenario, *, controller: str, trajectory: str, cycles: int = 1,
                 rate: float = 200.0, transport: str = "virtual", clock: str = "lockstep",
                 seed: int = 0, telemetry_dir: str | None = None, gains=None,
                 episode_timeout: float = 600.0, progress=None, safety=None) -> dict:
    """One HIL run per fault (an episode: the drives are enabled afresh, the fault is
    injected at its cycle, the reaction observed, then re-armed if the table says so). Never
    raises for a fault's consequences: an exception is a crash, counted."""
    import tempfile

    from firmware_py.safety import SafetyConfig
    from hil.runner import run_hil

    if safety is None:
        safety = SafetyConfig.deployment()
    if clock == "lockstep":     # simulated time: no wall-clock watchdog thread
        safety = safety.with_(watchdog_timeout=None)
    T = 1.0 / rate
    out = {"faults": [], "telemetry_cycles_lost": 0, "crashes": 0, "hangs": 0,
           "controller": controller, "trajectory": trajectory, "transport": transport,
           "clock": clock, "rate_hz": rate, "source": scenario.source}
    tdir = telemetry_dir or tempfile.mkdtemp(prefix="nnctl-faults-")
    t0 = time.perf_counter()
    for i, fault in enumerate(scenario.faults):
        spec = KINDS[fault.kind]
        ctrl = controller
        if spec.needs == "nn" and controller in ("pd", "ct", "tdc", "craig"):
            ctrl = "rct2"       # rct1 trips VELOCITY_LIMIT at start under the deployment limits
            if clock == "realtime":
                # RCT's zero-weight start transient has no margin for the ~0.8 ms actuation
                # latency of the real-time clock (docs/schemes.md, "Actuation latency"): under
                # the deployment limits it trips VELOCITY_LIMIT before the fault; nn-fb (NN on
                # top of computed torque) is insensitive to 1 ms of latency
                ctrl = "nn-fb"
        tr = transport
        if spec.needs == "process" and tr == "virtual" or spec.needs == "socketcand":
            tr = "socketcand"
        tel_path = os.path.join(tdir, f"episode-{i:03d}-{fault.kind}.csv")
        t_ep = time.perf_counter()
        line = None
        try:
            r = run_hil(ctrl, trajectory, cycles=cycles, rate=rate, transport=tr, clock=clock,
                        seed=seed + i, ft=spec.needs == "ft", faults=Scenario([fault],
                                                                              scenario.seed + i),
                        safety=safety, telemetry_path=tel_path, gains=gains,
                        read_timeout=0.05 if clock == "lockstep" else None)
            fr = r.get("fault_run", {})
            emu = fr.get("emulator") or {}
            inj = (emu.get("injected") or [0])[0] if spec.side == "emulator" else \
                (fr.get("master_injected") or [0])[0]
            r["completed"] = r.get("safe_stop") is None and r.get("stopped_reason") is None
            rows, flags = _episode_log(tel_path)
            late = (fr.get("late_after") or [None])[0]
            line = episode_report(fault, r, inj, events=fault_events(flags, _stops(fr)),
                                  rearmed=fr.get("rearmed"), late_after=late,
                                  max_error=_max_error(fr, fault, T), stale_hold=safety.stale_hold,
                                  frozen_frames=safety.force_frozen_frames)
            line["completed"] = bool(r["completed"])
            tel = fr.get("telemetry") or {}
            ran = int(fr.get("cycles_run", 0))
            lost = int(tel.get("dropped", 0)) + (max(0, ran - rows) if rows is not None else ran)
            line["telemetry_rows"] = rows
            line["cycles_run"] = ran
            line["telemetry_cycles_lost"] = lost
            out["telemetry_cycles_lost"] += lost
        except Exception as exc:  # noqa: BLE001 - counted: a crash of the fault run
            out["crashes"] += 1
            line = {"kind": fault.kind, "at": fault.at, "duration": fault.duration,
                    "injected": None, "detected": False, "reaction": "crash",
                    "reason": type(exc).__name__, "recovered": False, "max_error": None,
                    "error": f"{type(exc).__name__}: {exc}"}
        wall = time.perf_counter() - t_ep
        line["wall_s"] = round(wall, 3)
        if wall > episode_timeout:
            out["hangs"] += 1
        secure_file(tel_path)
        out["faults"].append(line)
        if progress is not None:
            progress(line)
    out["wall_s"] = time.perf_counter() - t0
    out["all_detected"] = all(f["detected"] for f in out["faults"])
    out["all_as_documented"] = all(f.get("as_documented") for f in out["faults"])
    return out


def summarise(lines: list) -> list:
    """Per fault kind: episodes, injected, detected, reactions seen, recovered, max error."""
    out = {}
    for ln in lines:
        d = out.setdefault(ln["kind"], {"kind": ln["kind"], "episodes": 0, "injected": 0,
                                        "detected": 0, "reaction": {}, "reason": {},
                                        "recovered": 0, "as_documented": 0, "max_error": None})
        d["episodes"] += 1
        d["injected"] += int(ln.get("injected") or 0)
        d["detected"] += int(bool(ln.get("detected")))
        d["recovered"] += int(bool(ln.get("recovered")))
        d["as_documented"] += int(bool(ln.get("as_documented")))
        for key in ("reaction", "reason"):
            d[key][ln.get(key)] = d[key].get(ln.get(key), 0) + 1
        e = ln.get("max_error")
        if e is not None:
            d["max_error"] = e if d["max_error"] is None else max(d["max_error"], e)
    return list(out.values())


def run_soak(duration_s: float, *, seed: int = 0, kinds=None, progress=None, **kw) -> dict:
    """Random faults for ``duration_s`` of wall time: one episode per fault (random kind,
    random start cycle 40..200, random duration 1..4 cycles; ft_stuck 20..60, it is seen only
    after force_frozen_frames repeats), aggregated per kind."""
    rng = np.random.default_rng(seed)
    kinds = list(kinds or KINDS)
    t_end = time.perf_counter() + duration_s
    lines = []
    total = {"telemetry_cycles_lost": 0, "crashes": 0, "hangs": 0}
    n = 0
    while time.perf_counter() < t_end:
        kind = kinds[int(rng.integers(len(kinds)))]
        spec = KINDS[kind]
        dur = 1000 if kind == "nn_divergence" else int(rng.integers(20, 61)) \
            if kind == "ft_stuck" else int(rng.integers(1, 5))
        f = Fault(kind, int(rng.integers(40, 200)), dur,
                  {p: d for p, (d, _, _) in spec.params.items()})
        r = run_campaign(Scenario([f], seed + n, f"soak(seed={seed})"), seed=seed + n,
                         progress=progress, **kw)
        lines += r["faults"]
        for k in total:
            total[k] += r[k]
        n += 1
    kinds_summary = summarise(lines)
    return {"faults": kinds_summary, "episodes": lines, **total,
            "all_detected": all(ln["detected"] for ln in lines),
            "all_as_documented": all(ln.get("as_documented") for ln in lines),
            "duration_s": duration_s, "seed": seed}
