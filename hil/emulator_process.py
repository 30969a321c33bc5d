"""The emulator as a child process: ``python -m hil.emulator`` in its own process group.

It watches its stdin (EOF: exit) and gets PR_SET_PDEATHSIG; :meth:`EmulatorProcess.stop` closes
its stdin, waits with a timeout, then SIGTERM / SIGKILL to its group. Every live one is killed
at interpreter exit. It prints one JSON line with its endpoints when it is ready.
"""
from __future__ import annotations

import atexit
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

from firmware_py._jit import ANNOUNCE_ENV, compiling
from firmware_py.errors import ConfigError


class HilError(RuntimeError):
    """The HIL run could not complete (emulator crashed, stopped answering, ...)."""


_LIVE: set = set()
COMPILE_GRACE_S = 240.0     # a first run compiles the emulator's kernels before it is ready


def _kill_all_at_exit():
    for p in list(_LIVE):
        p.kill()


atexit.register(_kill_all_at_exit)


class EmulatorProcess:
    """``python -m hil.emulator`` as a child in its own process group, never left behind."""

    def __init__(self, argv: list[str], ready_timeout: float = 60.0):
        self.stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env[ANNOUNCE_ENV] = "1"      # it reports its first compile: {"event": "compiling"}
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.emulator", *argv],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.stderr, start_new_session=True, env=env,
                                     close_fds=True)
        _LIVE.add(self)
        self.info = None
        try:
            self.info = self._ready(ready_timeout)
        except BaseException:
            self.kill()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _ready(self, timeout: float) -> dict:
        t_end = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        buf = b""
        while b"\n" not in buf:
            left = t_end - time.monotonic()
            if left <= 0:
                raise HilError(f"emulator not ready after {timeout:g} s{self._tail()}")
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 4096)
                if not chunk:
                    code = self.proc.wait(timeout=5)
                    err = self._tail()
                    if code == 2:
                        raise ConfigError("emulator", " ".join(self.proc.args[3:]), err.strip() or
                                          "valid emulator options")
                    raise HilError(f"emulator exited with code {code} before it was ready{err}")
                buf += chunk
                while buf.startswith(b'{"event": "compiling"}\n'):
                    compiling()         # the emulator compiles its kernels: say so, once,
                    t_end = max(t_end, time.monotonic() + COMPILE_GRACE_S)   # and wait for it
                    buf = buf.split(b"\n", 1)[1]
        return json.loads(buf.split(b"\n", 1)[0])

    def _tail(self, n: int = 2000) -> str:
        try:
            self.stderr.seek(0)
            text = self.stderr.read().decode("utf-8", "replace")[-n:]
        except (OSError, ValueError):
            return ""
        return (": " + text.strip()) if text.strip() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int:
        """Ask it to exit (stdin EOF), wait, then SIGTERM and SIGKILL its group. Returns its code."""
        p = self.proc
        try:
            if p.stdin and not p.stdin.closed:
                p.stdin.close()
        except OSError:
            pass
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pass
        for sig, wait in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(p.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                return p.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        return p.wait()

    def kill(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        self.close()

    def close(self) -> None:
        _LIVE.discard(self)
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                if f:
                    f.close()
            except OSError:
                pass
        try:
            self.stderr.close()
        except OSError:
            pass


def _exited(popen, wait_s: float) -> bool:
    """True if the process has exited (waiting up to ``wait_s`` for a kill to land)."""
    try:
        popen.wait(timeout=wait_s)
        return True
    except subprocess.TimeoutExpired:
        return False
