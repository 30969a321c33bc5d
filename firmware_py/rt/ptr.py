"""Pointer-passing for the hot path: compiled kernels that take array *addresses*.

Why: numba turns every ndarray argument of a call from Python into a runtime ``MemInfo``,
allocated with ``PyMem_RawMalloc`` and freed on return - one allocator call per array argument
per call (see :mod:`firmware_py.rt.alloccount`), plus ~0.1-0.2 us of unboxing each. A kernel that
receives the address of a preallocated int64 *address table* instead (a Python int, created
once) and rebuilds its arrays with ``numba.carray`` (no MemInfo) makes no allocator call at all,
and its call costs ~0.2 us through :func:`entry`.

Rules (the price of raw pointers):

* every array whose address is in a table must stay alive and must not be rebound while the
  table is in use: the owner keeps a reference to each (``AddressTable.keep``);
* arrays must be C-contiguous and of the dtype the kernel reads;
* kernels using these intrinsics only run compiled: with ``FIRMWARE_PY_NOJIT=1`` (or without
  numba) ``AVAILABLE`` is False and callers use their array-argument reference path.

Numba cache: addresses are call arguments, never globals, so ``cache=True`` is safe (a frozen
address would be stale in the next process).
"""
from __future__ import annotations

import numpy as np

from firmware_py._jit import NOJIT

AVAILABLE = False
f64p = f32p = i64p = None

if not NOJIT:
    try:
        import numba
        from numba import types
        from numba.extending import intrinsic

        def _make(nbtype):
            @intrinsic
            def cast(typingctx, addr):
                if not isinstance(addr, types.Integer):
                    return None
                sig = types.CPointer(nbtype)(addr)

                def codegen(context, builder, signature, args):
                    return builder.inttoptr(args[0],
                                            context.get_value_type(types.CPointer(nbtype)))
                return sig, codegen
            return cast

        f64p = _make(types.float64)
        f32p = _make(types.float32)
        i64p = _make(types.int64)
        AVAILABLE = True
    except ImportError:   # pragma: no cover
        AVAILABLE = False


def source_stamp(*modules) -> str:
    """Hash of the source files of ``modules`` (the kernels a cached kernel calls)."""
    import hashlib
    import inspect

    h = hashlib.sha1()
    for m in modules:
        try:
            with open(inspect.getsourcefile(m), "rb") as f:
                h.update(f.read())
        except (OSError, TypeError):
            h.update(repr(m).encode())
    return h.hexdigest()


def gil_jit(fn=None, *, deps=()):
    """njit(cache=True) holding the GIL (a 1 us kernel gains nothing from releasing it, and
    re-acquiring it on return can hand the loop thread's turn to another thread).

    ``deps``: modules whose kernels this one calls. Numba's cache key is the source stamp of
    the kernel's *own* file only, so an edit to a called kernel in another file would leave a
    stale cached machine code behind (a numba cache trap); the hash of the dependencies'
    sources is folded into this kernel's cache stamp so such an edit recompiles it.
    """
    def deco(f):
        if not AVAILABLE:
            f.py_func = f
            return f
        disp = numba.njit(cache=True, nogil=False)(f)
        if deps:
            bind_cache(disp, source_stamp(*deps))
        return disp
    return deco if fn is None else deco(fn)


def bind_cache(disp, stamp: str) -> None:
    """Make ``stamp`` part of a cached dispatcher's cache key (see :func:`gil_jit`)."""
    try:
        cf = disp._cache._cache_file
        cf._source_stamp = (cf._source_stamp, stamp)
    except AttributeError:   # numba internals moved: caching still works, without the guard
        pass


class AddressTable:
    """An int64 array of addresses (and sizes) of arrays a pointer kernel reads.

    ``put(slot, array, dtype)`` stores ``array``'s address at ``slot`` after checking dtype and
    contiguity, and keeps a reference; ``put_int(slot, value)`` stores a plain integer.
    ``address`` is the table's own address (the one argument kernels receive).
    """

    def __init__(self, size: int):
        self.table = np.zeros(int(size), np.int64)
        self.keep: dict = {}

    def put(self, slot: int, array: np.ndarray, dtype=np.float64, shape=None) -> None:
        if not isinstance(array, np.ndarray):
            raise TypeError(f"address table slot {slot}: not an ndarray")
        if shape is not None and array.shape != tuple(shape):
            raise TypeError(f"address table slot {slot}: shape {array.shape}, the kernel "
                            f"reads {tuple(shape)}")
        if array.dtype != np.dtype(dtype) or not array.flags.c_contiguous:
            raise TypeError(f"address table slot {slot}: need a C-contiguous {np.dtype(dtype)} "
                            f"array, got {array.dtype} contiguous={array.flags.c_contiguous}")
        if not array.flags.writeable:
            raise TypeError(f"address table slot {slot}: array is read-only")
        self.table[slot] = array.ctypes.data
        self.keep[slot] = array

    def put_int(self, slot: int, value: int) -> None:
        self.table[slot] = int(value)
        self.keep.pop(slot, None)

    def same(self, slot: int, array) -> bool:
        return self.keep.get(slot) is array

    @property
    def address(self) -> int:
        return int(self.table.ctypes.data)


def entry(kernel, *example_args):
    """The compiled entry point of ``kernel`` for the types of ``example_args`` (compiling or
    loading from cache now). Calling it skips the dispatcher's type resolution; the caller must
    then always pass arguments of exactly those types (Python ints and floats here)."""
    if not AVAILABLE:
        return kernel
    sig = tuple(numba.typeof(a) for a in example_args)
    kernel.compile(sig)
    return kernel.overloads[sig].entry_point


class FusedStep:
    """Base of a controller's fused cycle (controllers/fast_rct.py, controllers/fused_joint.py,
    cartesian/fused.py, force/fused.py): one compiled call on an :class:`AddressTable` of the
    controller's *own* arrays (so the fused and the reference ``update`` are interchangeable
    cycle by cycle).

    A subclass sets ``SIZE`` (table length) and ``IO`` (the slots of the arrays
    :meth:`io_arrays` returns, by default meas.q, meas.qd, ref.q, ref.qd, ref.qdd and tau_out, in
    that order; ``IO_SHAPES`` their shapes, (3,) each when None), implements ``_build(table)`` -
    fill every other slot from ``self.c`` and return the compiled entry (:func:`entry`) - and
    ``__call__``, which calls ``self.ready(meas, ref, tau_out)`` and then ``self._k(self._addr,
    ...)``. The table is built on first use (or by ``prepare``), rebuilt after a copy or
    unpickling (addresses are per process and per object) or when ``_stale()`` says its
    contents are out of date, and its I/O slots are rebound whenever the caller passes other
    arrays. A subclass with other I/O overrides ``io_arrays`` and ``ready`` (the per-cycle
    check stays one inline expression: no call, no tuple).
    """

    SIZE = 0
    IO = ()
    IO_SHAPES = None

    def __init__(self, controller):
        self.c = controller
        self._bound = False
        self._io = (None,) * len(self.IO)   # the arrays the I/O slots point at

    def __getstate__(self):
        return {"c": self.c}

    def __setstate__(self, state):
        self.__init__(state["c"])

    def _build(self, table: AddressTable):   # pragma: no cover - abstract
        raise NotImplementedError

    def _stale(self) -> bool:
        """True if the bound table no longer matches the controller (checked off the hot path,
        when ``ready`` found something to rebind)."""
        return False

    def io_arrays(self, meas, ref, tau_out) -> tuple:
        return (meas.q, meas.qd, ref.q, ref.qd, ref.qdd, tau_out)

    def bind(self) -> None:
        """Build the address table and compile (or load) the kernel."""
        self._t = AddressTable(self.SIZE)
        self._addr = self._t.address
        self._k = self._build(self._t)
        self._bound = True
        self._io = (None,) * len(self.IO)   # I/O slots are empty: bind them on the next call

    def bind_io(self, meas, ref, tau_out) -> None:
        arrays = self.io_arrays(meas, ref, tau_out)
        shapes = self.IO_SHAPES or ((3,),) * len(self.IO)
        for slot, a, shape in zip(self.IO, arrays, shapes):
            self._t.put(slot, a, np.float64, shape)
        self._io = arrays

    def prepare(self, meas, ref, tau_out) -> None:
        """Bind now (compile or load the kernel, build the tables), not in cycle 1."""
        if not self._bound or self._stale():
            self.bind()
        self.bind_io(meas, ref, tau_out)

    def ready(self, meas, ref, tau_out) -> None:
        """Per cycle: no work (and no allocation) unless the table or its I/O is not bound."""
        io = self._io
        if not (self._bound and meas.q is io[0] and meas.qd is io[1] and ref.q is io[2]
                and ref.qd is io[3] and ref.qdd is io[4] and tau_out is io[5]):
            self.prepare(meas, ref, tau_out)
