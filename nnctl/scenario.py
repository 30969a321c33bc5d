"""``nnctl hil --scenario NAME``: the thesis 8.2.6 force experiment over the real drivers."""
from __future__ import annotations

from firmware_py.errors import ConfigError


def run_cli(args) -> int:
    """``nnctl hil --scenario NAME [--clock ...] [--json] [--plot FILE.png]``."""
    import sys

    from hil.force_hil import run_scenario_hil
    from hil.emulator_process import HilError
    from nnctl.common import emit_json

    if args.faults is not None or args.duration is not None:
        raise ConfigError("scenario", args.scenario, "a run without --faults / --duration")
    if args.controller not in (None, "raic"):
        raise ConfigError("controller", args.controller, "raic (or none) with --scenario")
    if args.plot is not None:
        import lab.plots  # noqa: F401 - matplotlib present: fail before the run
        from firmware_py import files

        files.check_output(args.plot, "plot", suffixes=(".png",), what="figure")
    from nnctl.progress import Bar, enabled

    bar = Bar(args.scenario, unit="cycle", on=enabled(getattr(args, "quiet", False) or args.json))
    try:
        r = run_scenario_hil(args.scenario, clock=args.clock or "realtime",
                             transport=args.transport,
                             rate=200.0 if args.rate is None else args.rate, seed=args.seed,
                             imperfections=args.imperfections,
                             bitrate=args.bitrate, can_log=args.can_log,
                             uncertainty=not args.no_uncertainty,
                             tool=getattr(args, "tool", None),
                             calibration=getattr(args, "calibration", None),
                             conditions=getattr(args, "conditions", None) or "firmware",
                             progress=bar.set, telemetry_path=getattr(args, "telemetry", None),
                             live_port=args.live_port if getattr(args, "live", False) else None)
    except HilError as exc:
        print(f"nnctl hil: error: {exc}", file=sys.stderr)
        return 1
    finally:
        bar.close()
    setup = r.pop("_setup")
    if args.plot is not None:
        from lab.force_scenarios import figure

        figure(setup, r, args.plot)
    code = 4 if "safe_stop" in r else 0       # a safe stop is exit 4 (docs/reliability.md)
    if args.json:
        emit_json(r)
        return code
    print(summary(r))
    from firmware_py.system.verdict import force_verdict

    print("\n".join(force_verdict(r)))
    return code


def summary(r: dict) -> str:
    """The telemetry-free text summary of a scenario run."""
    f, p, k, h, loop = r["force"], r["position_x"], r["ke_online"], r["hil"], r["loop"]

    def g(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    lat = loop["latency_us"]
    lines = [
        f"{r['scenario']}: {r['title']}  raic eta = {r['eta']:g}  HIL {h['transport']} "
        f"{h['clock']} {h['rate_hz']:g} Hz  [conditions: {r.get('conditions', 'firmware')}]",
        f"force: contact at {g(f['contact_s'], '{:.2f}')} s, overshoot {g(f['overshoot_pct'])} % "
        f"(peak {g(f['peak_n'])} N), settling to +-{f['settling_band_pct']:g} % in "
        f"{g(f['settling_s'], '{:.2f}')} s, motion max |f - f_d|/f_d {g(f['motion_max_dev_pct'])} %"
        f", steady error {g(f['steady_error_n'], '{:.2f}')} N   (thesis: ~60 %, ~2 s, +-20 %)",
        f"x tracking during the move: rms {g(p['rms_error_mm'], '{:.2f}')} mm, max "
        f"{g(p['max_error_mm'], '{:.2f}')} mm, travel {g(p['travel_m'], '{:.4f}')} m",
        f"k_e on-line: {g(k['ke'], '{:.0f}')} N/m (+-{g(k['ke_sigma'], '{:.0f}')}) vs hidden "
        f"{g(k.get('hidden_ke'), '{:.0f}')} N/m: {g(k.get('ke_error_pct'), '{:+.2f}')} %; surface "
        f"{g(k.get('surface_error_mm'), '{:+.3f}')} mm off",
        f"loop: {h['cycles_run']} cycles in {h['wall_s']:.2f} s, missed {loop['missed']}, latency "
        f"us p50 {lat.get('p50', 0):.0f} p99 {lat.get('p99', 0):.0f} max {lat.get('max', 0):.0f}",
    ]
    tl = r.get("tool") or {}
    if tl.get("emulator") or tl.get("compensation"):
        em, comp, err = tl.get("emulator"), tl.get("compensation"), tl.get("tare_only_error")
        lines.append(
            "tool: " + (f"{em['mass_kg']:.4g} kg on the sensor" if em else "none on the sensor")
            + (f" (tare alone leaves up to {err['normal_max_abs_n']:.2f} N along n, "
               f"{err['tangent_max_abs_n']:.2f} N along x on the path)" if err else "")
            + "; " + (f"compensated: {comp['mass_kg']:.4g} kg from {comp['source']}"
                      if comp else "not compensated (tare only)"))
    tb = r.get("thesis_bands")
    if tb is not None:
        lines.append("thesis bands (overshoot 45-75 %, settling 1.4-2.6 s, motion <= 20 %): "
                     + ", ".join(f"{k} {'in' if b['inside'] else 'OUT'}" for k, b in tb.items()
                                 if k != "all") + ("  -> inside" if tb["all"] else
                                                   "  -> outside"))
    ft = r.get("force_true")
    if ft is not None:
        lines.append(f"true contact force: overshoot {g(ft['overshoot_pct'])} %, settling "
                     f"{g(ft['settling_s'], '{:.2f}')} s, motion max |f - f_d|/f_d "
                     f"{g(ft['motion_max_dev_pct'])} %, steady error "
                     f"{g(ft['steady_error_n'], '{:.2f}')} N, final error "
                     f"{g(ft['final_error_n'], '{:.2f}')} N")
    if "safe_stop" in r:
        lines.append("SAFE STOP: " + r["safe_stop"])
    return "\n".join(lines)
