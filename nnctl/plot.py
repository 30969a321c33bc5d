"""``nnctl plot LOG``: the standard figures from a telemetry log (CSV or MCAP).

    nnctl plot run.csv [-o PREFIX] [--json]

Writes PREFIX_tracking.png (q and q_d per joint, and the error), PREFIX_torque.png (command
sent vs controller output), PREFIX_timing.png (per-phase times, wake-up latency over time and
its distribution, missed deadlines), and when the log has them PREFIX_nn.png (network
outputs), PREFIX_force.png (measured vs desired force) and PREFIX_safety.png (reactions over
time by reason). PREFIX defaults to the log path without its extension.
"""
from __future__ import annotations

import os
import sys

from firmware_py.errors import ConfigError


def register(sub):
    p = sub.add_parser("plot", help="standard figures from a telemetry log (CSV or MCAP)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("log", help="telemetry log: .csv or .mcap")
    p.add_argument("-o", "--out", default=None, help="output prefix (default: the log's stem)")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.set_defaults(func=run)


def _cols(d, names):
    import numpy as np

    return np.column_stack([d[n] for n in names])


def figures(log: dict, prefix: str) -> list:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lab.plots import _atomic_savefig
    from firmware_py.safety import Reason

    need = ["t", "q_1", "q_d_1", "tau_1", "latency_us"]
    missing = [c for c in need if c not in log]
    if missing:
        raise ConfigError("log", prefix, f"a telemetry log with columns {need} "
                          f"(missing {missing})")
    t = log["t"]
    written = []

    def save(fig, name):
        path = f"{prefix}_{name}.png"
        fig.tight_layout()
        _atomic_savefig(fig, path)
        plt.close(fig)
        written.append(path)

    q, qd = _cols(log, ["q_1", "q_2", "q_3"]), _cols(log, ["q_d_1", "q_d_2", "q_d_3"])
    fig, ax = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for j in range(3):
        ax[j, 0].plot(t, qd[:, j], "k--", lw=1, label="q_d")
        ax[j, 0].plot(t, q[:, j], lw=1, label="q")
        ax[j, 0].set_ylabel(f"joint {j + 1} (rad)")
        ax[j, 1].plot(t, qd[:, j] - q[:, j], lw=1)
        ax[j, 1].set_ylabel("q_d - q (rad)")
        for a in ax[j]:
            a.grid(True, alpha=0.3)
    ax[0, 0].legend(loc="upper right")
    ax[0, 0].set_title("position")
    ax[0, 1].set_title("tracking error")
    ax[2, 0].set_xlabel("t (s)")
    ax[2, 1].set_xlabel("t (s)")
    save(fig, "tracking")

    tau = _cols(log, ["tau_1", "tau_2", "tau_3"])
    raw = _cols(log, ["tau_raw_1", "tau_raw_2", "tau_raw_3"]) if "tau_raw_1" in log else None
    fig, ax = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for j in range(3):
        if raw is not None:
            ax[j].plot(t, raw[:, j], color="0.6", lw=1, label="controller")
        ax[j].plot(t, tau[:, j], lw=1, label="sent")
        ax[j].set_ylabel(f"tau {j + 1} (N m)")
        ax[j].grid(True, alpha=0.3)
    ax[0].legend(loc="upper right")
    ax[2].set_xlabel("t (s)")
    save(fig, "torque")

    fig, ax = plt.subplots(2, 2, figsize=(11, 6))
    for name in ("t_read_us", "t_update_us", "t_write_us", "t_cycle_us"):
        if name in log:
            ax[0, 0].plot(t, log[name], lw=0.6, label=name[2:-3])
    ax[0, 0].set_ylabel("us")
    ax[0, 0].set_title("phase times")
    ax[0, 0].legend(loc="upper right")
    lat = log["latency_us"]
    ax[0, 1].plot(t, lat, lw=0.6)
    if "missed" in log:
        m = log["missed"] > 0
        ax[0, 1].plot(t[m], lat[m], "rx", label=f"missed: {int(log['missed'].sum())}")
        ax[0, 1].legend(loc="upper right")
    ax[0, 1].set_title("wake-up latency (us)")
    pos = lat[lat > 0] if np.any(lat > 0) else np.abs(lat) + 1e-3
    ax[1, 0].hist(pos, bins=np.logspace(np.log10(max(pos.min(), 1e-2)),
                                        np.log10(max(pos.max(), 1e-1)) + 1e-9, 60))
    ax[1, 0].set_xscale("log")
    ax[1, 0].set_yscale("log")
    ax[1, 0].set_xlabel("latency (us)")
    ax[1, 0].set_title("latency distribution")
    if lat.size:
        pct = np.percentile(lat, [50, 99, 99.9])
        ax[1, 1].axis("off")
        ax[1, 1].text(0.05, 0.5, "latency us\n" + "\n".join(
            f"{k}: {v:.1f}" for k, v in zip(("median", "p99", "p99.9"), pct))
            + f"\nmax: {lat.max():.1f}\ncycles: {lat.size}"
            + (f"\nmissed: {int(log['missed'].sum())}" if "missed" in log else ""),
            family="monospace", va="center")
    for a in ax.flat[:2]:
        a.grid(True, alpha=0.3)
        a.set_xlabel("t (s)")
    save(fig, "timing")

    nn = sorted((c for c in log if c.startswith("nn_")), key=lambda c: int(c[3:]))
    if nn:
        fig, ax = plt.subplots(figsize=(9, 4))
        for c in nn:
            ax.plot(t, log[c], lw=1, label=c)
        ax.set_xlabel("t (s)")
        ax.set_title("network output")
        ax.legend(loc="upper right", ncol=3)
        ax.grid(True, alpha=0.3)
        save(fig, "nn")

    if "f_e_x" in log:
        fe = _cols(log, ["f_e_x", "f_e_y", "f_e_z"])
        fdes = _cols(log, ["f_d_x", "f_d_y", "f_d_z"])
        if np.any(fe) or np.any(fdes):
            fig, ax = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
            for j, n in enumerate("xyz"):
                ax[j].plot(t, fdes[:, j], "k--", lw=1, label="f_d")
                ax[j].plot(t, fe[:, j], lw=1, label="f_e")
                ax[j].set_ylabel(f"F{n} (N)")
                ax[j].grid(True, alpha=0.3)
            ax[0].legend(loc="upper right")
            ax[2].set_xlabel("t (s)")
            save(fig, "force")

    if "safety_flags" in log and np.any(log["safety_flags"]):
        flags = log["safety_flags"].astype(np.int64)
        fig, ax = plt.subplots(figsize=(9, 4))
        rows = [r for r in Reason if r and np.any((flags >> int(r)) & 1)]
        for i, r in enumerate(rows):
            on = ((flags >> int(r)) & 1).astype(bool)
            ax.plot(t[on], np.full(on.sum(), i), "|", ms=10, label=r.name)
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([r.name for r in rows])
        ax.set_xlabel("t (s)")
        ax.set_title("safety reactions")
        ax.grid(True, alpha=0.3)
        save(fig, "safety")
    return written


def run(args) -> int:
    from firmware_py.telemetry import read_log

    from firmware_py import files as fs

    prefix = args.out or os.path.splitext(args.log)[0]
    fs.check_output(f"{prefix}_tracking.png", "out", what="figure")   # before reading the log
    info = {}
    log = read_log(args.log, info)
    if log["t"].size == 0:
        raise ConfigError("log", args.log, "a telemetry log with at least one record")
    if info.get("complete") is False:   # a killed run: what was written before it is plotted
        print(f"note: {args.log} is incomplete (no footer or a cut last line): read "
              f"{log['t'].size} records with the {info.get('reader')} reader", file=sys.stderr)
    files = figures(log, prefix)
    if args.json:
        from nnctl.common import emit_json

        emit_json({"log": args.log, "records": int(log["t"].size), "figures": files})
    else:
        print(f"{args.log}: {log['t'].size} records")
        for f in files:
            print("  " + f)
    return 0
