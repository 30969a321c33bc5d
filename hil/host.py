"""What the HIL run reports about the host it ran on: CPU steal, load, and other real-time
processes that could preempt the loop (scheduling itself is set in firmware_py/rt/realtime.py)."""
from __future__ import annotations

import os


def _cpu_times():
    """(steal, total) jiffies from /proc/stat (None where unavailable)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[7] if len(v) > 7 else 0, sum(v[:8])
    except (OSError, ValueError, IndexError):
        return None


def _rt_competitors(own_priority: int) -> list:
    """Other user processes under SCHED_FIFO / SCHED_RR at >= our priority (they preempt us)."""
    out = []
    me = {os.getpid()}
    try:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit()]
    except OSError:
        return out
    for pid in pids:
        if pid in me:
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode("utf-8", "replace").strip()
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        if not cmd or "hil.emulator" in cmd:
            continue                     # kernel threads have no command line
        best = 0
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    rest = f.read().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if int(rest[38]) in (1, 2):
                best = max(best, int(rest[37]))
        if best >= max(1, own_priority):
            out.append({"pid": pid, "rtprio": best, "cmd": cmd[:120]})
    return out


def _loadavg():
    try:
        return list(os.getloadavg())
    except OSError:
        return None
