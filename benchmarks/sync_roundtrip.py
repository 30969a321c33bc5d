"""SYNC -> TPDO round trip of the master's drive set against the emulator process, real time.

    python benchmarks/sync_roundtrip.py [--rate 1000] [--cycles 3000] [--timing on|off]
                                        [--sync-at read|write] [--every-sync] [--busy]
                                        [--master-busy]

The master's loop alone (CanDriveSet over socketcand, zero torque), no controller: how many
samples are fresh and how long a read waits. ``--sync-at read``: read sends the SYNC and waits
up to 0.9 T for its TPDOs (the wait is the SYNC -> all TPDOs round trip); ``write``: the write
sends the SYNC then the RPDOs, the next read (one period later) waits up to 0.5 T for what has
not come yet.
``--timing off``: the emulator's bus is instant (what the loopback IPC costs by itself);
``--every-sync``: every TPDO on every SYNC (default: the mapping planned for the rate,
drivers.canopen_config.default_nodes). docs/protocols.md quotes its figures.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from drivers.can_drives import CanDriveSet  # noqa: E402
from drivers.canopen_config import default_nodes  # noqa: E402
from hil.emulator_process import EmulatorProcess  # noqa: E402
from hil.host import _cpu_times  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--cycles", type=int, default=3000)
    p.add_argument("--timing", choices=("on", "off"), default="on")
    p.add_argument("--every-sync", action="store_true")
    p.add_argument("--busy", action="store_true", help="busy-poll on both sides")
    p.add_argument("--master-busy", action="store_true",
                   help="the master busy-polls its read window (the emulator does not)")
    p.add_argument("--sync-at", choices=("read", "write"), default="read",
                   help="read: SYNC at read, wait up to 0.9 T; write: the SYNC, then the "
                        "RPDOs in one write, read waits up to 0.5 T (drivers.can_drives.SYNC_AT)")
    a = p.parse_args(argv)
    T = 1.0 / a.rate
    argv = ["--transport", "socketcand", "--port", "0", "--clock", "realtime", "--period",
            repr(T), "--enforce-timing", a.timing, "--exit-on-stdin-eof", "--rt-priority", "20",
            "--no-ft"] + (["--busy-poll"] if a.busy else [])
    emu = EmulatorProcess(argv)
    ep = emu.info["endpoints"]["socketcand"]
    nodes = default_nodes((1, 2, 3), None if a.every_sync else a.rate)
    ds = CanDriveSet(interface="socketcand", channel=ep["channel"],
                     bus_kwargs={"host": ep["host"], "port": ep["port"]}, nodes=nodes,
                     read_timeout=(0.9 if a.sync_at == "read" else 0.5) * T,
                     busy_wait=a.busy or a.master_busy, sync_at=a.sync_at)
    try:
        ds.enable()
        q, qd, tau = np.zeros(3), np.zeros(3), np.zeros(3)
        t_read = np.zeros(a.cycles)
        fresh = 0
        cpu0 = _cpu_times()
        t_next = time.perf_counter()
        for k in range(a.cycles):
            t_next += T
            t0 = time.perf_counter()
            s0 = ds.seq
            fresh += ds.read(q, qd) != s0
            t_read[k] = (time.perf_counter() - t0) * 1e6
            ds.write(tau)
            while time.perf_counter() < t_next:
                pass
        cpu1 = _cpu_times()
    finally:
        ds.close()
        emu.close()
    pct = np.percentile(t_read, [50, 90, 99, 100])
    out = {"rate_hz": a.rate, "timing": a.timing, "sync_at": a.sync_at, "every_sync": a.every_sync, "busy": a.busy,
           "master_busy": a.master_busy,
           "tpdo_transmission": [list(n.tpdo_transmission) or [1, 1] for n in nodes][0],
           "cycles": a.cycles, "fresh": int(fresh),
           "read_us": dict(zip(("p50", "p90", "p99", "max"), np.round(pct, 1).tolist())),
           "tpdo_late": ds.stats.tpdo_late, "tpdo_missing": ds.stats.tpdo_missing,
           "load_average": list(os.getloadavg()),
           "cpu_steal_pct": round(100.0 * (cpu1[0] - cpu0[0]) / max(1, cpu1[1] - cpu0[1]), 1)
           if cpu0 and cpu1 else None}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
