"""Process bookkeeping for the HIL tools and tests (Linux /proc): children, liveness, cleanup."""
from __future__ import annotations

import os
import time


def proc_state(pid: int) -> str | None:
    """Linux process state letter (R, S, Z, ...) or None if the process is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def alive(pid: int) -> bool:
    s = proc_state(pid)
    return s is not None and s not in ("Z", "X")


def children(pid: int | None = None) -> list[int]:
    """Live (non-zombie) direct children of ``pid`` (default: this process)."""
    pid = os.getpid() if pid is None else pid
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
        if int(rest[1]) == pid and rest[0] not in ("Z", "X"):
            out.append(int(name))
    return out


def wait_gone(pid: int, timeout: float = 10.0) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if not alive(pid):
            return True
        time.sleep(0.02)
    return not alive(pid)


def kill_tree(pid: int) -> None:
    import signal

    for c in children(pid):
        kill_tree(c)
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        os.kill(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
