"""Count calls into CPython's memory allocator: the proof that a cycle allocates nothing.

``tracemalloc`` snapshots and ``sys.getallocatedblocks()`` compare the heap *between* two
points, so an object created and freed inside one cycle (a temporary numpy array, a bound
method, an int) is invisible to them. This module hooks the allocator itself: it wraps the
``malloc``/``calloc``/``realloc``/``free`` of the three CPython allocator domains (RAW, MEM, OBJ;
``PyMem_SetAllocator``) with counting functions compiled by numba as C callbacks (``cfunc``),
so the counters are bumped in machine code without re-entering the interpreter. Every Python
object (int, float beyond its free list, tuple, bound method, numpy array header, numpy
scalar) is one such call.

What it does not see: memory obtained from libc ``malloc`` directly, i.e. numpy's data buffers
(numpy allocates array *data* with its own allocator, but every new array also allocates its
object header through the OBJ domain, which is counted) and numba's runtime, which allocates a
small ``MemInfo`` (one libc ``malloc``/``free`` pair) for every array argument of every compiled
call made from Python. The latter is counted by numba itself when ``NUMBA_NRT_STATS=1`` is set
before numba is imported (``numba.core.runtime.rtsys.get_allocation_stats()``).

Usage::

    with AllocCounter() as ac:
        before = ac.calls()
        ...
        n = ac.calls() - before

The hooks are compiled once per process (not cached: the wrapped allocator's address is frozen
into the machine code, and it differs between processes). They count only the calls of the
thread that installed them (``pthread_self`` compared with the owner stored beside the
counters): a daemon thread a library started (a heartbeat sender, a progress-bar monitor)
allocates at its own pace and must not make a cycle look as if it allocated. The block growth
of ``measure`` (``sys.getallocatedblocks``) is process-wide.
"""
from __future__ import annotations

import ctypes
import gc
import itertools
import sys

import numpy as np

DOMAINS = ("raw", "mem", "obj")
_N = 4 * len(DOMAINS)     # per domain: malloc, calloc, realloc, free
_OWNER = _N               # counters[_OWNER]: pthread_self() of the counting thread


class _PyMemAllocatorEx(ctypes.Structure):
    _fields_ = [("ctx", ctypes.c_void_p), ("malloc", ctypes.c_void_p),
                ("calloc", ctypes.c_void_p), ("realloc", ctypes.c_void_p),
                ("free", ctypes.c_void_p)]


_api = ctypes.pythonapi
_api.PyMem_GetAllocator.argtypes = [ctypes.c_int, ctypes.POINTER(_PyMemAllocatorEx)]
_api.PyMem_GetAllocator.restype = None
_api.PyMem_SetAllocator.argtypes = [ctypes.c_int, ctypes.POINTER(_PyMemAllocatorEx)]
_api.PyMem_SetAllocator.restype = None

_HOOKS = None   # (originals, replacements, keep-alive refs, counters): built once per process
_libc = ctypes.CDLL(None)
_libc.pthread_self.restype = ctypes.c_uint64
_libc.pthread_self.argtypes = []


def _thread_id() -> int:
    """This thread's pthread_self() as the int64 the hooks compare with."""
    return int(np.array(_libc.pthread_self(), np.uint64).view(np.int64))


def _build_domain(domain: int, counters: np.ndarray):
    from numba import carray, cfunc, types

    orig = _PyMemAllocatorEx()
    _api.PyMem_GetAllocator(domain, ctypes.byref(orig))
    octx = int(orig.ctx or 0)
    # the wrapped functions, called from machine code; ctx passed as an integer (same register)
    o_malloc = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_int64, ctypes.c_size_t)(orig.malloc)
    o_calloc = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_int64, ctypes.c_size_t,
                                ctypes.c_size_t)(orig.calloc)
    o_realloc = ctypes.CFUNCTYPE(ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p,
                                 ctypes.c_size_t)(orig.realloc)
    o_free = ctypes.CFUNCTYPE(None, ctypes.c_int64, ctypes.c_void_p)(orig.free)
    self_id = ctypes.CFUNCTYPE(ctypes.c_int64)(ctypes.cast(_libc.pthread_self, ctypes.c_void_p).value)
    base = 4 * domain

    @cfunc(types.voidptr(types.voidptr, types.uintp))
    def h_malloc(ctx, n):
        c = carray(ctx, _N + 1, np.int64)
        if self_id() == c[_OWNER]:
            c[base] += 1
        return o_malloc(octx, n)

    @cfunc(types.voidptr(types.voidptr, types.uintp, types.uintp))
    def h_calloc(ctx, n, s):
        c = carray(ctx, _N + 1, np.int64)
        if self_id() == c[_OWNER]:
            c[base + 1] += 1
        return o_calloc(octx, n, s)

    @cfunc(types.voidptr(types.voidptr, types.voidptr, types.uintp))
    def h_realloc(ctx, p, n):
        c = carray(ctx, _N + 1, np.int64)
        if self_id() == c[_OWNER]:
            c[base + 2] += 1
        return o_realloc(octx, p, n)

    @cfunc(types.void(types.voidptr, types.voidptr))
    def h_free(ctx, p):
        c = carray(ctx, _N + 1, np.int64)
        if self_id() == c[_OWNER]:
            c[base + 3] += 1
        o_free(octx, p)

    new = _PyMemAllocatorEx(counters.ctypes.data, h_malloc.address, h_calloc.address,
                            h_realloc.address, h_free.address)
    keep = (h_malloc, h_calloc, h_realloc, h_free, o_malloc, o_calloc, o_realloc, o_free,
            self_id)
    return orig, new, keep


def available() -> bool:
    """True if the counting hooks can be built (numba importable, CPython allocator API)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return hasattr(_api, "PyMem_SetAllocator") and sys.implementation.name == "cpython"


def _hooks():
    global _HOOKS
    if _HOOKS is None:
        counters = np.zeros(_N + 1, np.int64)
        built = [_build_domain(d, counters) for d in range(len(DOMAINS))]
        _HOOKS = (built, counters)
    return _HOOKS


class AllocCounter:
    """Context manager: while active, every CPython allocator call bumps a counter.

    ``calls()`` = malloc + calloc + realloc calls over all three domains since construction
    (frees are counted separately). Reading the counters allocates nothing.
    """

    def __init__(self):
        self._built, self.counters = _hooks()
        self._active = False

    def install(self) -> None:
        """Hook the allocator; count the calls of the calling thread from now on."""
        if self._active:
            return
        self.counters[_OWNER] = _thread_id()
        for d, (_orig, new, _keep) in enumerate(self._built):
            _api.PyMem_SetAllocator(d, ctypes.byref(new))
        self._active = True

    def uninstall(self) -> None:
        if not self._active:
            return
        for d, (orig, _new, _keep) in enumerate(self._built):
            _api.PyMem_SetAllocator(d, ctypes.byref(orig))
        self._active = False

    __enter__ = lambda self: (self.install(), self)[1]

    def __exit__(self, *exc):
        self.uninstall()
        return False

    def calls(self) -> int:
        c = self.counters
        return int(c[0] + c[1] + c[2] + c[4] + c[5] + c[6] + c[8] + c[9] + c[10])

    def by_domain(self) -> dict:
        c = self.counters[:_N].reshape(len(DOMAINS), 4)
        return {name: {"malloc": int(r[0]), "calloc": int(r[1]), "realloc": int(r[2]),
                       "free": int(r[3])} for name, r in zip(DOMAINS, c)}


def measure(fn, n: int = 10_000, warmup: int = 200) -> dict:
    """Allocator calls and live-block growth of ``n`` calls of ``fn`` after ``warmup`` calls.

    Returns {"calls": allocator calls in the window minus those of an empty window (all
    domains), "per_call": calls / n, "domains": {"raw", "mem", "obj"} calls, "objects": mem + obj
    calls (Python objects, including ones freed within the call), "blocks": growth of
    sys.getallocatedblocks() minus the empty window's, "n": n}. The collector is disabled for the measurement (a collection would free and
    reallocate free-list memory); ``itertools.repeat`` drives the loop (a ``range`` loop
    allocates an int per iteration beyond 256). The empty-window baseline removes the few calls
    the measurement itself makes (the counter reads are Python ints).
    """
    counter = AllocCounter()
    snaps = np.zeros((8, _N + 1), np.int64)     # preallocated: reading the counters allocates nothing
    blocks = [0] * 8
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        for _ in itertools.repeat(None, warmup):
            fn()
        with counter:
            for w, m in enumerate((0, n, 0, n)):
                np.copyto(snaps[2 * w], counter.counters)
                blocks[2 * w] = sys.getallocatedblocks()
                for _ in itertools.repeat(None, m):
                    fn()
                blocks[2 * w + 1] = sys.getallocatedblocks()
                np.copyto(snaps[2 * w + 1], counter.counters)
    finally:
        if was_enabled:
            gc.enable()
    d = (snaps[1::2, :_N] - snaps[0::2, :_N]).reshape(4, len(DOMAINS), 4)
    allocs = d[:, :, 0:3].sum(axis=2)          # (window, domain)
    grow = [blocks[2 * w + 1] - blocks[2 * w] for w in range(4)]
    # two empty and two full windows; per domain the smaller of each pair (a one-time event,
    # e.g. a lazily created cache, lands in one window only)
    base = np.minimum(allocs[0], allocs[2])
    full = np.minimum(allocs[1], allocs[3])
    per_domain = {name: int(full[i] - base[i]) for i, name in enumerate(DOMAINS)}
    calls = sum(per_domain.values())
    return {"calls": int(calls), "per_call": calls / n if n else 0.0,
            "domains": per_domain,
            "objects": per_domain["mem"] + per_domain["obj"],
            "blocks": int(min(grow[1], grow[3]) - min(grow[0], grow[2])), "n": int(n)}


