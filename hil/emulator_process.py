"""The emulator as a child process: ``python -m hil.emulator`` in its own process group.

It watches its stdin (EOF: exit) and gets PR_SET_PDEATHSIG; :meth:`EmulatorProcess.stop` closes
its stdin, waits with a timeout, then SIGTERM / SIGKILL to its group. Every live one is killed
at interpreter exit. It prints one JSON line with its endpoints when it is ready.

Started without arguments (``--argv-stdin``; :func:`prestart`, :func:`take_started`) it imports
and loads its kernels at once and takes its arguments later (:meth:`EmulatorProcess.send_argv`),
so its start-up overlaps with the host's imports and planning.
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

from firmware_py.errors import ConfigError

#: firmware_py._jit.ANNOUNCE_ENV, spelled out: importing _jit loads numba, and :func:`prestart`
#: runs before anything heavy is imported (tests/test_hil.py checks the two agree)
ANNOUNCE_ENV = "FIRMWARE_PY_ANNOUNCE_COMPILE"


class HilError(RuntimeError):
    """The HIL run could not complete (emulator crashed, stopped answering, ...)."""


_LIVE: set = set()
COMPILE_GRACE_S = 240.0     # a first run compiles the emulator's kernels before it is ready


def _kill_all_at_exit():
    for p in list(_LIVE):
        p.kill()


atexit.register(_kill_all_at_exit)


_SPARE: list = []


def prestart() -> None:
    """Start an emulator process now, its arguments to come: :func:`take_started` hands it to
    the run (hil.harness.run), whose imports and planning then overlap with its start-up.
    Unclaimed, it is killed at exit like every other."""
    if not _SPARE:
        _SPARE.append(EmulatorProcess(None))


def take_started() -> "EmulatorProcess":
    """The process :func:`prestart` started (if it is still alive), else a new one; either
    way still waiting for its arguments (:meth:`EmulatorProcess.send_argv`)."""
    while _SPARE:
        p = _SPARE.pop()
        if p.alive():
            return p
        p.kill()
    return EmulatorProcess(None)


def discard_started() -> None:
    """Stop the process :func:`prestart` started if no run took it (a run that failed first)."""
    while _SPARE:
        _SPARE.pop().kill()


class EmulatorProcess:
    """``python -m hil.emulator`` as a child in its own process group, never left behind."""

    def __init__(self, argv: list[str] | None, ready_timeout: float = 60.0):
        """Start ``python -m hil.emulator ARGV`` and wait until it is ready. ``argv`` None:
        start it now with its arguments to come (``--argv-stdin``: it imports and loads its
        kernels meanwhile); :meth:`send_argv` then hands them over and waits."""
        self.argv = argv
        self.ready_timeout = ready_timeout
        self.stderr = tempfile.TemporaryFile()
        env = dict(os.environ)
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env[ANNOUNCE_ENV] = "1"      # it reports its first compile: {"event": "compiling"}
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.emulator",
                                      *(["--argv-stdin"] if argv is None else argv)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.stderr, start_new_session=True, env=env,
                                     close_fds=True)
        _LIVE.add(self)
        self.info = None
        if argv is not None:
            self.wait_ready()

    def send_argv(self, argv: list[str], wait: bool = True) -> dict | None:
        """The arguments of a process started without them; waits until it is ready (unless
        ``wait`` is false: then :meth:`wait_ready` does)."""
        self.argv = list(argv)
        try:
            self.proc.stdin.write((json.dumps(self.argv) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            pass                     # it exited: _ready says how
        return self.wait_ready() if wait else None

    def wait_ready(self) -> dict:
        """Wait for its ready line (its endpoints); on any failure it is killed and raises."""
        try:
            self.info = self._ready(self.ready_timeout)
        except BaseException:
            self.kill()
            raise
        return self.info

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
                        raise ConfigError("emulator", " ".join(self.argv or ()), err.strip() or
                                          "valid emulator options")
                    raise HilError(f"emulator exited with code {code} before it was ready{err}")
                buf += chunk
                while buf.startswith(b'{"event": "compiling"}\n'):
                    from firmware_py._jit import compiling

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
