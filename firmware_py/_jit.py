"""One switch for compiling kernels.

Kernels are plain scalar Python functions over float64 arrays, written so numba can compile
them. ``jit`` compiles with ``numba.njit(cache=True)`` unless ``FIRMWARE_PY_NOJIT=1`` is set;
the uncompiled function is always reachable as ``kernel.py_func`` and is the reference the
tests compare against.

Numba cache traps, and what we do about them:
- module-level constants are frozen into the compiled code and are not part of the cache key:
  kernels take every parameter as an argument, never a global;
- a cached kernel is keyed on its own file only, so editing a kernel it calls in another module
  leaves a stale compiled copy: the cache directory is keyed on a hash of every source file of
  the packages (``NUMBA_CACHE_DIR`` set by the user wins);
- numba's cache is not safe for two processes saving *different* signatures of one function at
  once (each picks data file ``name.1.nbc`` from the index it read, the last index written wins,
  and an index entry can then point at the other signature's machine code): a save takes an
  ``fcntl`` lock on the function's index (:func:`_lock_cache_writes`). The HIL emulator, the
  compile helper below and the host all write into one cache directory.

First run (a cold cache): :func:`start_helper` starts a second process that compiles a module's
``HELPER_KERNELS`` (fixed signatures, e.g. the executive's per-cycle kernels) into the cache
while this process compiles the rest; a kernel marked with :func:`from_helper` waits for that
process before it looks in the cache, so it is loaded, not compiled twice.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time

NOJIT = os.environ.get("FIRMWARE_PY_NOJIT", "") not in ("", "0")
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("firmware_py", "hil", "drivers", "calibration")


def _identity(fn):
    fn.py_func = fn
    return fn


def source_hash() -> str:
    """Hash of every .py file of the packages (names and contents)."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        base = os.path.join(_ROOT, pkg)
        for d, dirs, files in sorted(os.walk(base)):
            dirs.sort()
            for f in sorted(files):
                if f.endswith(".py"):
                    p = os.path.join(d, f)
                    h.update(os.path.relpath(p, _ROOT).encode())
                    with open(p, "rb") as fh:
                        h.update(fh.read())
    return h.hexdigest()[:16]


def _cache_dir() -> str | None:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "firmware_py", "numba-" + source_hash())
    try:
        os.makedirs(path, mode=0o755, exist_ok=True)
    except OSError:
        return None
    return path if os.access(path, os.W_OK) else None


def _lock_cache_writes() -> None:
    """Serialise numba's cache saves of one function across processes (see the module
    docstring): ``IndexDataCacheFile.save`` (read index, pick a data file, write both) under an
    exclusive ``flock`` on ``INDEX.lock``. Loads need no lock (files are replaced atomically)."""
    try:
        import fcntl

        from numba.core import caching
    except ImportError:   # pragma: no cover - no fcntl (Windows) or numba internals moved
        return
    cls = getattr(caching, "IndexDataCacheFile", None)
    save = getattr(cls, "save", None)
    if save is None or getattr(save, "_locked", False):
        return

    def locked_save(self, key, data):
        try:
            fd = os.open(self._index_path + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        except OSError:
            return save(self, key, data)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            return save(self, key, data)
        finally:
            os.close(fd)      # releases the lock

    locked_save._locked = True
    cls.save = locked_save


if NOJIT:
    jit = _identity
else:
    try:
        import numba

        if "NUMBA_CACHE_DIR" not in os.environ:
            _dir = _cache_dir()
            if _dir is not None:
                numba.config.CACHE_DIR = _dir
        _lock_cache_writes()

        def jit(fn):
            return numba.njit(cache=True, fastmath=False, nogil=True)(fn)
    except ImportError:  # numba missing: run the reference code
        jit = _identity



COMPILING_LINE = "compiling kernels, first run only (later runs load them from the cache)"
#: set in a child process (the emulator) so it reports its first compile to the parent
ANNOUNCE_ENV = "FIRMWARE_PY_ANNOUNCE_COMPILE"
_announce = {"out": None, "done": False, "installed": False}


def compiling() -> None:
    """Say :data:`COMPILING_LINE` once per process through the ``out`` given to
    :func:`announce_compile` (nothing if none was given)."""
    out = _announce["out"]
    if out is not None and not _announce["done"]:
        _announce["done"] = True
        out(COMPILING_LINE)


def announce_compile(out) -> None:
    """From now on the first kernel numba has to compile (a cache miss: the first run after an
    install or an edit; a cache hit never triggers it) makes ``out`` print one line. Children
    that see :data:`ANNOUNCE_ENV` report theirs to the parent (hil.emulator_process)."""
    _announce["out"] = out
    if NOJIT or _announce["installed"]:
        return
    try:
        from numba.core import event
    except ImportError:
        return

    class _FirstCompile(event.Listener):
        def on_start(self, ev):
            compiling()

        def on_end(self, ev):
            pass

    event.register("numba:compile", _FirstCompile())
    _announce["installed"] = True


# -- the first-run compile helper ------------------------------------------------------------------
_helper = {"proc": None, "marker": None}


def _helper_marker(module: str) -> str | None:
    """The file the helper writes once ``module``'s kernels are in the cache (None: no cache)."""
    if NOJIT or "numba" not in sys.modules:
        return None
    import numba

    d = numba.config.CACHE_DIR
    if not d or not os.path.isdir(d):
        return None
    return os.path.join(d, f"helper-{module}-numba{numba.__version__}.done")


def start_helper(module: str) -> bool:
    """On a cold cache (no marker from an earlier helper), start a process that imports
    ``module`` and compiles its ``HELPER_KERNELS`` into the cache, and return True; else (warm
    cache, no numba, NOJIT) do nothing. Kernels marked :func:`from_helper` wait for it."""
    if _helper["proc"] is not None:
        return True
    marker = _helper_marker(module)
    if marker is None or os.path.exists(marker):
        return False
    env = dict(os.environ, NUMBA_CACHE_DIR=sys.modules["numba"].config.CACHE_DIR)
    env.pop(ANNOUNCE_ENV, None)
    _helper["marker"] = marker
    try:
        _helper["proc"] = subprocess.Popen(
            [sys.executable, "-c", "from firmware_py._jit import _helper_main; _helper_main()",
             module, marker], env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
    except OSError:
        return False
    import atexit

    atexit.register(_stop_helper)
    return True


def _stop_helper() -> None:
    """At exit: a helper still compiling (the run ended before it needed the kernels) stops;
    what it saved stays valid (each cache file is replaced atomically)."""
    proc = _helper["proc"]
    _helper["proc"] = None
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def wait_helper(timeout: float = 600.0) -> None:
    """Wait for the helper (if one runs); a helper that fails or hangs only costs a compile
    here: what it did not cache is compiled by the caller."""
    proc = _helper["proc"]
    if proc is None:
        return
    _helper["proc"] = None
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def from_helper(disp):
    """Mark a dispatcher the helper compiles: while a helper runs, its cache lookup first waits
    until the helper has saved it (the helper's per-kernel marker, or the helper's end), then
    finds the helper's machine code instead of compiling it a second time."""
    cache = getattr(disp, "_cache", None)
    load = getattr(cache, "load_overload", None)
    if load is None:
        return disp
    name = _kernel_name(disp)

    def load_overload(sig, target_context):
        proc = _helper["proc"]
        if proc is not None:
            done = _helper["marker"] + "." + name
            while proc.poll() is None and not os.path.exists(done):
                time.sleep(0.02)
        return load(sig, target_context)

    cache.load_overload = load_overload
    return disp


def _kernel_name(disp) -> str:
    f = getattr(disp, "py_func", disp)
    return f"{f.__module__}.{f.__qualname__}"


def _helper_main() -> None:
    """The helper process: ``python -c ... MODULE MARKER`` (see :func:`start_helper`)."""
    import importlib

    module, marker = sys.argv[1], sys.argv[2]
    mod = importlib.import_module(module)
    for disp, sig in getattr(mod, "HELPER_KERNELS", ()):
        disp.compile(sig)
        _touch(marker + "." + _kernel_name(disp))    # this one is in the cache: go on
    _touch(marker)


def _touch(path: str) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        f.write("done\n")
    os.replace(tmp, path)
