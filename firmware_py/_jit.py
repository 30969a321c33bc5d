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
  the packages (``NUMBA_CACHE_DIR`` set by the user wins).
"""
from __future__ import annotations

import hashlib
import os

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


if NOJIT:
    jit = _identity
else:
    try:
        import numba

        if "NUMBA_CACHE_DIR" not in os.environ:
            _dir = _cache_dir()
            if _dir is not None:
                numba.config.CACHE_DIR = _dir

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
