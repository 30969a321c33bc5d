"""``nnctl bench``: controller step cost, plant speed and the real-time loop's timing.

    nnctl bench [--json] [--duration 10] [--rates 1000,200] [--steps 20000] [--only ...]

* controllers: every scheme of ``nnctl simulate`` (its default gains) along the circle;
  ``controller.update`` alone is timed (perf_counter_ns around the call, collector off, the
  thread at SCHED_FIFO when permitted): median / p99 / p99.9 in us (and ``closed_loop``: the
  same with the true plant integrated between steps), and allocator calls per step
  (:mod:`firmware_py.rt.alloccount`, over ``--alloc-steps`` open-loop steps; all CPython
  allocator domains, i.e. Python objects and numba's per-array-argument MemInfo).
* plant: one ``Plant.advance`` of a 5 ms period, closed loop (PD on the circle) and at rest
  (the friction band: the stiffest case); real-time factor = period / median step.
* cycle: one whole executive cycle (``Executive.step``: read, reference, safety input checks,
  controller, NN guard, safety filter, write, accounting, timing ring, telemetry ring) on
  in-memory drivers that do not step the plant (the robot's place) and a clock that jumps to
  each deadline (no waiting): median / p99 / p99.9 in us and allocator calls per cycle, for
  ``--cycle-controllers`` (default rct1, pd).
* loop: the executive at each rate with :class:`~firmware_py.rt.realtime.RealtimeClock`,
  in-memory (loopback) drivers that step the plant one period per write, telemetry to a
  CSV by the writer thread, SCHED_FIFO / affinity / mlockall / gc freeze when permitted:
  wake-up latency median / p99 / p99.9 / max, missed deadlines, loop-thread and process
  CPU %, the machine's load during the run.

Wall-clock figures on a shared machine: read them with the ``load`` section.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import tempfile
import time

import numpy as np

from firmware_py.errors import ConfigError
from nnctl import names

log = logging.getLogger("firmware_py.bench")


def register(sub):
    p = sub.add_parser("bench", help="benchmark controllers, plant and the real-time loop",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", default="controllers,plant,cycle,loop",
                   help="comma-separated parts: controllers, plant, cycle, loop (default: all)")
    p.add_argument("--cycle-controllers", default="rct1,pd",
                   help="controllers of the whole-cycle benchmark (default rct1,pd)")
    p.add_argument("--controllers", default=None,
                   help="comma-separated controller names (default: all of nnctl simulate)")
    p.add_argument("--steps", type=int, default=20000, help="timed steps per controller")
    p.add_argument("--alloc-steps", type=int, default=2000,
                   help="steps over which allocator calls are counted")
    p.add_argument("--rates", default="1000,200", help="loop rates in Hz (default 1000,200)")
    p.add_argument("--duration", type=float, default=10.0,  # checked: (0, 86400] s
                   help="seconds per loop rate (default 10; the targets use 60 at 1 kHz and "
                        "600 at 200 Hz)")
    p.add_argument("--loop-controller", default="rct1", help="controller the loop runs (rct1)")
    p.add_argument("--pacing", choices=["sleep", "spin"], default="sleep",
                   help="sleep, or sleep then spin for the last --spin-us")
    p.add_argument("--spin-us", type=float, default=100.0,
                   help="spin window (pacing spin), microseconds in [0, 100000]")
    p.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (1-99)")
    p.add_argument("--cpu", default=None,
                   help="CPU(s) for the loop thread, e.g. 1 (default: the last CPU)")
    p.add_argument("--no-rt", action="store_true", help="no real-time setup (SCHED_OTHER)")
    p.add_argument("--require-rt", action="store_true",
                   help="fail (exit 2) if a real-time setting is refused")
    p.add_argument("--telemetry", choices=["csv", "ring", "none"], default="csv",
                   help="loop telemetry: CSV via the writer thread (default), ring only, none")
    p.add_argument("--log", default=None, help="keep the loop's telemetry log here (.csv/.mcap)")
    p.add_argument("--robot", choices=names.ROBOTS, default="puma3",
                   help="puma560 / panda: the n-joint schemes and plant of that arm "
                        "(lab/bench_arm.py) instead of the parts above")
    p.set_defaults(func=run)


# -- controllers -----------------------------------------------------------------------------------

def _stats_us(ns) -> dict:
    us = np.asarray(ns, float) / 1000.0
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "p999_us": float(np.percentile(us, 99.9)), "max_us": float(us.max())}


def bench_controller(name: str, steps: int, alloc_steps: int, T: float = 0.005) -> dict:
    """Per-step compute of ``controller.update``: median / p99 / p99.9 / max us.

    Headline figures: steps along the circle with the measurement a fixed small offset from
    the reference (the learning schemes keep learning), nothing else running between calls,
    as a controller step costs inside the loop minus the cache effects of whatever shares the
    CPU. ``closed_loop``: the same on the true plant, one RK4 period integrated between
    steps (its caches disturbance included; a diverging scheme is restarted, ``resets``)."""
    from firmware_py import controllers as ctl
    from firmware_py import trajectories
    from firmware_py.model import RobotModel, nominal, true_robot
    from firmware_py.rt.alloccount import available, measure
    from hil.plant import Plant
    from firmware_py.system.setup import default_gains

    chapter = ctl.CONTROLLERS[name][1]
    tb = trajectories.make("circle", chapter=chapter).table(T)
    model = RobotModel(nominal())
    c = ctl.make(name, model, ctl.gains_preset(default_gains(chapter)), T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    offset = np.array([0.01, -0.01, 0.005])

    def restart():
        plant.reset(tb.q[0], tb.qd[0])
        m.q[:], m.qd[:] = plant.q, plant.qd
        r.q[:], r.qd[:], r.qdd[:] = tb.q[0], tb.qd[0], tb.qdd[0]
        c.reset(m, r)

    clock = time.perf_counter_ns
    warm = 200
    gc.collect()
    gc.disable()
    try:
        # open loop along the table
        restart()
        ns = np.empty(steps, np.int64)
        for k in range(steps + warm):
            i = k % tb.n
            m.q[:] = tb.q[i] + offset
            m.qd[:] = tb.qd[i]
            r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
            t0 = clock()
            c.update(k * T, T, m, r, tau)
            t1 = clock()
            if k >= warm:
                ns[k - warm] = t1 - t0
            if k % 2000 == 1999:
                c.reset(m, r)               # keep learning schemes in range (not timed)
        # closed loop on the plant
        restart()
        n_cl = max(100, steps // 4)
        ns_cl = np.empty(n_cl, np.int64)
        resets = 0
        for k in range(n_cl + warm):
            i = k % tb.n
            np.copyto(m.q, plant.q)
            np.copyto(m.qd, plant.qd)
            r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
            t0 = clock()
            c.update(k * T, T, m, r, tau)
            t1 = clock()
            if k >= warm:
                ns_cl[k - warm] = t1 - t0
            if not np.isfinite(tau).all() or np.abs(tau).max() > 1e5:
                resets += 1            # a diverging scheme: start the run again
                restart()
                continue
            plant.command(tau)
            plant.advance()
    finally:
        gc.enable()
    out = _stats_us(ns)
    out["closed_loop"] = dict(_stats_us(ns_cl), resets=resets)
    if available():
        restart()
        a = measure(lambda: c.update(0.0, T, m, r, tau), alloc_steps)
        out["allocs_per_step"] = a["per_call"]
        out["allocs_by_domain"] = {k: v / a["n"] for k, v in a["domains"].items()}
    else:
        out["allocs_per_step"] = None
    out["fast_path"] = getattr(c, "_fast", None) is not None
    return out


def bench_task_controller(name: str, steps: int, alloc_steps: int, T: float = 0.005) -> dict:
    """``update`` cost of a force controller (tilted-plane circle, wrench from the contact
    plant) or a Cartesian scheme ("cart-<scheme>", the 45-degree circle), open loop on a
    fixed measurement after a 300-cycle closed-loop run into contact."""
    from firmware_py.rt.alloccount import available, measure
    from lab.force_simulation import bench_rig

    c, step = bench_rig(name, T)
    clock = time.perf_counter_ns
    ns = np.empty(steps, np.int64)
    gc.collect()
    gc.disable()
    try:
        for k in range(steps):
            t0 = clock()
            step()
            ns[k] = clock() - t0
    finally:
        gc.enable()
    out = _stats_us(ns)
    out["allocs_per_step"] = measure(step, alloc_steps)["per_call"] if available() else None
    out["fast_path"] = getattr(c, "_fast", None) is not None
    return out


# -- plant -----------------------------------------------------------------------------------------

def bench_plant(steps: int = 3000, T: float = 0.005) -> dict:
    from firmware_py import controllers as ctl
    from firmware_py import trajectories
    from firmware_py.model import RobotModel, nominal, true_robot
    from hil.plant import Plant

    tb = trajectories.make("circle").table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    pd = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("high"), T)
    m, r, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    clock = time.perf_counter_ns
    ns = np.empty(steps, np.int64)
    gc.disable()
    try:
        for k in range(steps + 50):
            i = k % tb.n
            m.q[:], m.qd[:] = plant.q, plant.qd
            r.q[:], r.qd[:], r.qdd[:] = tb.q[i], tb.qd[i], tb.qdd[i]
            pd.update(k * T, T, m, r, tau)
            plant.command(tau)
            t0 = clock()
            plant.advance()
            t1 = clock()
            if k >= 50:
                ns[k - 50] = t1 - t0
        rest = Plant(true_robot(), T, q0=[0.1, 0.5, -0.8])
        rest.command(RobotModel(true_robot()).gravity(rest.q))
        ns_rest = np.empty(steps, np.int64)
        for k in range(steps + 50):
            t0 = clock()
            rest.advance()
            t1 = clock()
            if k >= 50:
                ns_rest[k - 50] = t1 - t0
    finally:
        gc.enable()
    s, sr = _stats_us(ns), _stats_us(ns_rest)
    # adaptive plant: "substeps" is the finest count per period; the *_mean keys what it took
    return {"period_s": T, "substeps": plant.substeps, "adaptive": plant.adaptive,
            "substeps_mean": plant.substeps_taken / (steps + 50),
            "substeps_mean_at_rest": rest.substeps_taken / (steps + 50),
            "step_us": s, "step_at_rest_us": sr,
            "realtime_factor": T * 1e6 / s["median_us"],
            "realtime_factor_at_rest": T * 1e6 / sr["median_us"]}


# -- one executive cycle ---------------------------------------------------------------------------

def bench_cycle(controller: str, steps: int, alloc_steps: int, T: float = 0.005) -> dict:
    """``Executive.step`` timed alone (see the module docstring): memory drivers, telemetry
    ring (no writer), the deployment safety limits, a deadline-jumping clock."""
    from drivers.memory import memory_hardware
    from firmware_py import controllers as ctl
    from firmware_py import trajectories
    from firmware_py.executive import Executive
    from firmware_py.model import RobotModel, nominal, true_robot
    from firmware_py.rt.alloccount import available, measure
    from firmware_py.rt.clock import DeadlineClock
    from firmware_py.safety import SafetyConfig
    from firmware_py.telemetry import Telemetry
    from hil.plant import Plant
    from firmware_py.system.setup import default_gains

    chapter = ctl.CONTROLLERS[controller][1]
    tb = trajectories.make("circle", chapter=chapter).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    hw = memory_hardware(plant, step_plant=False)
    c = ctl.make(controller, RobotModel(nominal()), ctl.gains_preset(default_gains(chapter)), T)
    if hasattr(c, "eta"):
        c.eta = min(c.eta, 1e-6)     # the measurement stands still: keep the learning finite
    tel = Telemetry.for_controller(c, capacity=4096)        # ring only: the full-ring drop path
    # the memory arm stands still while the reference moves (and reports the start velocity):
    # the checks that exist to catch exactly that (frozen encoder, position vs velocity,
    # following error) still run every cycle, at thresholds the bench never reaches
    safety = SafetyConfig.deployment(watchdog_timeout=None, encoder_frozen_frames=1 << 40,
                                     encoder_consistency_margin=math.inf,
                                     following_error_max=(math.inf,) * 3)
    ex = Executive(c, hw, tb, DeadlineClock(), safety=safety, telemetry=tel)
    ex.warmup()
    ex.start()
    step = ex.step
    clock = time.perf_counter_ns
    ns = np.empty(steps, np.int64)
    gc.collect()
    gc.disable()
    try:
        for _ in range(200):
            step()
        for k in range(steps):
            t0 = clock()
            ok = step()
            ns[k] = clock() - t0
            if not ok:
                raise RuntimeError(f"bench cycle: the loop stopped: {ex.stopped_reason}")
    finally:
        gc.enable()
    out = _stats_us(ns)
    out["allocs_per_cycle"] = measure(step, alloc_steps)["per_call"] if available() else None
    out["path"] = ex.summary()["path"]
    return out


# -- loop ------------------------------------------------------------------------------------------

def bench_loop(rate: float, duration: float, controller: str = "rct1", pacing: str = "sleep",
               spin_us: float = 100.0, rt=None, telemetry: str = "csv", log_path=None) -> dict:
    """The executive at ``rate`` Hz for ``duration`` s on loopback drivers (see module doc)."""
    from firmware_py import controllers as ctl
    from firmware_py import trajectories
    from firmware_py.executive import Executive
    from firmware_py.model import RobotModel, nominal, true_robot
    from drivers.memory import memory_hardware as loopback_hardware
    from firmware_py.rt.realtime import RealtimeClock, cpu_times, machine_load
    from firmware_py.safety import SafetyConfig
    from firmware_py.telemetry import Telemetry, sinks_for
    from hil.plant import Plant
    from firmware_py.system.setup import default_gains

    T = 1.0 / rate
    chapter = ctl.CONTROLLERS[controller][1]
    tb = trajectories.make("circle", chapter=chapter).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    hw = loopback_hardware(plant, step_plant=True)
    warm = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])   # compile/load the plant kernel
    warm.advance()
    c = ctl.make(controller, RobotModel(nominal()), ctl.gains_preset(default_gains(chapter)), T)
    tel = None
    tmpdir = None
    if telemetry != "none":
        tel = Telemetry.for_controller(c, capacity=max(4096, int(rate)))
        if telemetry == "csv":
            path = log_path
            if path is None:
                tmpdir = tempfile.mkdtemp(prefix="nnctl-bench-")
                path = os.path.join(tmpdir, "loop.csv")
            tel.sinks = sinks_for(path, tel.columns)
    # the benchmark measures timing: no position/torque limits, but the watchdog thread on
    safety = SafetyConfig(watchdog_timeout=max(0.05, 20 * T))
    clock = RealtimeClock(pacing, spin_us * 1e-6)
    ex = Executive(c, hw, tb, clock, safety=safety, telemetry=tel, realtime=rt)
    n = int(round(duration * rate))
    load0, cpu0 = machine_load(), cpu_times()
    ex.run(n)
    cpu1, load1 = cpu_times(), machine_load()
    s = ex.summary()
    lat = s["latency_us"]
    busy = steal = None
    if cpu0 and cpu1 and cpu1[1] > cpu0[1]:
        busy = 100.0 * (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1])
        steal = 100.0 * (cpu1[2] - cpu0[2]) / (cpu1[1] - cpu0[1])
    out = {
        "rate_hz": rate, "cycles": s["cycles"], "missed": s["missed"],
        "missed_pct": 100.0 * s["missed"] / max(1, s["cycles"] + s["missed"]),
        "overruns": s["overruns"],
        "latency_us": {k: lat.get(k) for k in ("median", "p99", "p999", "max")},
        "phase_us": {k: {"median": v.get("median"), "p99": v.get("p99"), "max": v.get("max")}
                     for k, v in s["phase_us"].items()},
        "cpu_pct": {"loop_thread": s["loop_cpu_pct"], "process": s["process_cpu_pct"],
                    "machine_busy": busy, "steal": steal}, "pacing": pacing, "controller": controller,
        "telemetry": s.get("telemetry"), "stopped_reason": s["stopped_reason"],
        "safety": s["safety"]["counts"], "realtime": s.get("realtime"),
        "load": {"before": load0, "after": load1},
    }
    if tel is not None and tel.sinks:
        out["log_rows"] = sum(getattr(sk, "rows", 0) for sk in tel.sinks)
    if tel is not None:                 # a log that lost records says so (exit 6 with --log)
        ts = tel.status()
        out["telemetry_complete"], out["telemetry_error"] = (ts["telemetry_complete"],
                                                             ts["telemetry_error"])
    if tmpdir is not None:
        for f in os.listdir(tmpdir):
            os.unlink(os.path.join(tmpdir, f))
        os.rmdir(tmpdir)
    return out


# -- command ---------------------------------------------------------------------------------------

def _parse_rates(text: str):
    try:
        rates = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError("rates", text, "comma-separated rates in Hz, e.g. 1000,200") from None
    if not rates or any(not (1.0 <= r <= 20000.0) for r in rates):
        raise ConfigError("rates", text, "rates in [1, 20000] Hz")
    return rates


def _run_loops(args, rates, rt, say, result) -> None:
    """The loop part: one bench_loop per rate, printed as it goes, into result["loop"]."""
    result["loop"] = {}
    for rate in rates:
        key = f"{rate:g}"
        say(f"loop at {key} Hz for {args.duration:g} s ({args.loop_controller}, pacing "
            f"{args.pacing}, {'real-time setup' if rt else 'no real-time setup'}) ...")
        r = bench_loop(rate, args.duration, args.loop_controller, args.pacing, args.spin_us,
                       rt, args.telemetry, args.log)
        result["loop"][key] = r
        lat = r["latency_us"]       # empty when the loop stopped before its first cycle
        say(f"  cycles {r['cycles']}  missed {r['missed']} ({r['missed_pct']:.3f} %)  "
            f"latency us median {_f(lat['median'])} p99 {_f(lat['p99'])} p99.9 "
            f"{_f(lat['p999'])} max {_f(lat['max'])}")
        cpu = r["cpu_pct"]
        say(f"  cpu %: loop thread {_f(cpu['loop_thread'])}, process {_f(cpu['process'])}, "
            f"machine {cpu['machine_busy'] if cpu['machine_busy'] is not None else float('nan'):.1f}"
            f" (hypervisor steal {cpu['steal'] if cpu['steal'] is not None else float('nan'):.2f})"
            f"   load {r['load']['before'].get('loadavg')} -> {r['load']['after'].get('loadavg')}")
        if r.get("telemetry"):
            say(f"  telemetry pushed {r['telemetry']['pushed']} dropped "
                f"{r['telemetry']['dropped']}")
        if r["realtime"]:
            refused = [k for k, v in r["realtime"].items() if not v["applied"]]
            say(f"  real-time: {', '.join(k for k, v in r['realtime'].items() if v['applied'])}"
                f" applied" + (f"; refused: {', '.join(refused)}" if refused else ""))
        if r.get("telemetry_complete") is False:
            say(f"  telemetry: INCOMPLETE: {r['telemetry_error']}")
        if r["stopped_reason"]:
            say(f"  SAFE STOP: {r['stopped_reason']}")


def run_arm(args) -> int:
    """``nnctl bench --robot puma560|panda``: lab.bench_arm."""
    from lab.bench_arm import bench_arm

    from nnctl.common import check_int

    check_int("steps", args.steps, 100, 10_000_000)         # bounded, as for puma3
    check_int("alloc-steps", args.alloc_steps, 10, 1_000_000)
    r = bench_arm(args.robot, args.steps, args.alloc_steps)
    if args.json:
        from nnctl.common import emit_json

        emit_json(_jsonable(r))
        return 0
    print(f"{args.robot} ({r['joints']} joints), T = {r['T'] * 1000:g} ms")
    print(f"{'controller':<12}{'median us':>10}{'p99 us':>9}{'allocs/step':>13}")
    for name, c in r["controllers"].items():
        a = c["allocs_per_step"]
        print(f"{name:<12}{c['median_us']:>10.2f}{c['p99_us']:>9.2f}"
              f"{a if a is not None else float('nan'):>13.1f}")
    p = r["plant"]
    print(f"plant period (adaptive RK4, PD holding home): median {p['median_us']:.2f} us = "
          f"{p['realtime_factor']:.0f}x real time; allocs/period with PD "
          f"{p['allocs_per_period_with_pd']}")
    return 0


def run(args) -> int:
    if args.robot != "puma3":
        return run_arm(args)
    from firmware_py import controllers as ctl
    from firmware_py.rt.realtime import RealtimeConfig, machine_load, parse_cpus

    parts = [p.strip() for p in args.only.split(",") if p.strip()]
    for p in parts:
        if p not in ("controllers", "plant", "cycle", "loop"):
            raise ConfigError("only", args.only,
                              "a comma-separated subset of controllers, plant, cycle, loop")
    from nnctl.common import check_int, check_seconds

    check_int("steps", args.steps, 100, 10_000_000)         # one int64 per step is kept
    check_int("alloc-steps", args.alloc_steps, 10, 1_000_000)
    check_int("priority", args.priority, 1, 99)
    check_seconds("duration", args.duration, 0.0, 86_400.0)
    if not (math.isfinite(args.spin_us) and 0.0 <= args.spin_us <= 100_000.0):
        raise ConfigError("spin-us", args.spin_us, "a number of microseconds in [0, 100000]")
    rates = _parse_rates(args.rates)
    if args.log is not None and "loop" in parts:    # checked before the benchmarks run
        from firmware_py import files

        files.check_output(args.log, "log", suffixes=(".csv", ".mcap"), what="telemetry log")
    names = sorted(ctl.CONTROLLERS)
    if args.controllers:
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
        for n in names:
            if n not in ctl.CONTROLLERS:
                raise ConfigError("controllers", n, "names from " + ", ".join(sorted(ctl.CONTROLLERS)))
    cycle_names = [n.strip() for n in args.cycle_controllers.split(",") if n.strip()]
    for n in cycle_names:
        if n not in ctl.CONTROLLERS:
            raise ConfigError("cycle_controllers", n, "names from " + ", ".join(sorted(ctl.CONTROLLERS)))
    if args.loop_controller not in ctl.CONTROLLERS:
        raise ConfigError("loop_controller", args.loop_controller,
                          "one of " + ", ".join(sorted(ctl.CONTROLLERS)))
    rt = None
    if not args.no_rt:
        cpus = parse_cpus(args.cpu)
        if cpus is None:
            cpus = (max(os.sched_getaffinity(0)),) if hasattr(os, "sched_getaffinity") else None
        rt = RealtimeConfig(priority=args.priority, cpus=cpus, require=args.require_rt)
    if not args.json:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    result = {"load": {"start": machine_load()}}
    say = (lambda *a, **k: None) if args.json else print
    session = None
    if ("controllers" in parts or "cycle" in parts) and rt is not None:
        # time the steps as the loop thread runs them: SCHED_FIFO, pinned (no mlockall here)
        from dataclasses import replace

        from firmware_py.rt.realtime import RealtimeSession

        session = RealtimeSession(replace(rt, mlock=False))
        result["controllers_realtime"] = session.apply()
    if "controllers" in parts:
        result["controllers"] = {}
        say(f"{'controller':<18}{'median us':>10}{'p99 us':>9}{'p99.9 us':>10}"
            f"{'allocs/step':>13}  (raw / mem / obj)")
        for name in names:
            r = bench_controller(name, args.steps, args.alloc_steps)
            result["controllers"][name] = r
            d = r.get("allocs_by_domain") or {}
            say(f"{name:<18}{r['median_us']:>10.2f}{r['p99_us']:>9.2f}{r['p999_us']:>10.2f}"
                f"{r['allocs_per_step'] if r['allocs_per_step'] is not None else float('nan'):>13.1f}"
                f"  ({d.get('raw', 0):.0f} / {d.get('mem', 0):.0f} / {d.get('obj', 0):.0f})"
                f"{'  fused' if r['fast_path'] else ''}")
    if "controllers" in parts and not args.controllers:
        from lab.force_simulation import BENCH_TASK_CONTROLLERS

        result["task_controllers"] = {}
        for name in BENCH_TASK_CONTROLLERS:       # force (Ch. 7, 8.2) and Cartesian (Ch. 6)
            r = bench_task_controller(name, max(1000, args.steps // 4), args.alloc_steps)
            result["task_controllers"][name] = r
            say(f"{name:<18}{r['median_us']:>10.2f}{r['p99_us']:>9.2f}{r['p999_us']:>10.2f}"
                f"{r['allocs_per_step'] if r['allocs_per_step'] is not None else float('nan'):>13.1f}"
                f"{'  fused' if r['fast_path'] else ''}")
    if "controllers" in parts and "rct1" in result["controllers"] and "pd" in result["controllers"]:
        r1, pd = result["controllers"]["rct1"], result["controllers"]["pd"]
        result["rct1_to_pd"] = r1["median_us"] / pd["median_us"]
        say(f"rct1 / pd median (same run): {result['rct1_to_pd']:.2f}   "
            f"(target rct1 median <= 1.0 us, p99 <= 2 us, 0 allocations)")
    if "cycle" in parts:
        result["cycle"] = {}
        for name in cycle_names:
            r = bench_cycle(name, args.steps, args.alloc_steps)
            result["cycle"][name] = r
            a = r["allocs_per_cycle"]
            say(f"executive cycle {name:<10}{r['median_us']:>8.2f} us median{r['p99_us']:>9.2f} p99"
                f"{r['p999_us']:>9.2f} p99.9   allocs/cycle {a if a is not None else float('nan'):.1f}"
                f"   ({r['path']} path; target median <= 10 us)")
    if session is not None:
        session.restore()
    if "plant" in parts:
        p = bench_plant()
        result["plant"] = p
        say(f"plant step (5 ms, adaptive RK4: {p['substeps_mean']:.1f} sub-steps closed loop, "
            f"{p['substeps_mean_at_rest']:.1f} at rest): closed loop median "
            f"{p['step_us']['median_us']:.2f} us = {p['realtime_factor']:.0f}x real time; "
            f"at rest {p['step_at_rest_us']['median_us']:.2f} us = "
            f"{p['realtime_factor_at_rest']:.0f}x   (target >= 1000x)")
    if "loop" in parts:
        _run_loops(args, rates, rt, say, result)
    result["load"]["end"] = machine_load()
    loops = result.get("loop", {}).values()
    stops = [r["stopped_reason"] for r in loops if r["stopped_reason"]]
    result["safe_stop"] = stops[0] if stops else None
    lost = [r["telemetry_error"] for r in loops if r.get("telemetry_complete") is False]
    result["telemetry_complete"] = None if not loops else not lost
    result["telemetry_error"] = lost[0] if lost else None
    if args.json:
        from nnctl.common import emit_json

        emit_json(_jsonable(result))
    # a safe stop is exit 4, a log that lost records 6, as in nnctl run and nnctl hil
    return 4 if stops else 6 if lost else 0


def _f(v, fmt="{:.1f}") -> str:
    """A figure that may be missing (a loop stopped at cycle 0 has no latency)."""
    return "-" if v is None else fmt.format(v)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if np.isfinite(v) else None
    if isinstance(o, np.integer):
        return int(o)
    return o
