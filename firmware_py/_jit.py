"""One switch for compiling kernels.

Kernels are plain scalar Python functions over float64 arrays, written so numba can compile
them. ``jit`` compiles with ``numba.njit(cache=True)`` unless ``FIRMWARE_PY_NOJIT=1`` is set;
the uncompiled function is always reachable as ``kernel.py_func`` and is the reference the
tests compare against.

Numba cache trap: module-level constants are frozen into the compiled code and are not part of
the cache key. Kernels therefore take every parameter as an argument, never a global.
"""
from __future__ import annotations

import os

NOJIT = os.environ.get("FIRMWARE_PY_NOJIT", "") not in ("", "0")


def _identity(fn):
    fn.py_func = fn
    return fn


if NOJIT:
    jit = _identity
else:
    try:
        import numba

        def jit(fn):
            return numba.njit(cache=True, fastmath=False, nogil=True)(fn)
    except ImportError:  # numba missing: run the reference code
        jit = _identity
