"""Fixed-capacity typed ring buffer: the one delay line / history / telemetry queue of the firmware.

Storage is one preallocated ``(capacity, width)`` array. Two modes:

* ``mode="delay"`` (default): a delay line for tau(t-lambda), qddot(t-lambda), Omega(t-lambda)
  (8.8, 8.18) and the network input histories [x(t), x(t-1), x(t-2)] (4.5.2). ``push`` overwrites
  the oldest row; ``delayed(k, out)`` reads the row pushed k samples ago (k = 0: newest);
  ``history(out)`` writes the newest n rows newest-first, flattened. Rows never written read as
  the fill value (the delay line starts at rest: zero initial conditions unless ``fill`` says
  otherwise). Single thread.
* ``mode="spsc"``: telemetry queue between one producer (control loop) and one consumer thread.
  A full ring *drops the new record* and counts it; ``push`` never blocks and never overwrites
  unread data. ``drain(out)`` moves the oldest pending records to the consumer.

push / delayed / history / drain allocate nothing: the copies are compiled scalar kernels over the
preallocated storage, and the indices live in a small int64 array, not in Python ints.

SPSC memory ordering: the record is copied first (compiled kernel, which releases the GIL), and
only after it returns is the write counter published from Python, under the GIL; the consumer
reads that counter under the GIL, copies, and only then publishes its read counter. The GIL
hand-over orders these (a lock release/acquire pair), so the consumer never sees a counter ahead
of its data and the producer never overwrites a row still being copied out. This relies on the
GIL (CPython 3.11); a free-threaded build would need atomics here.
"""
from __future__ import annotations

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_choice

# idx[] slots (delay mode): write position of the next push, rows valid, pushes ever
_HEAD, _COUNT, _PUSHED = 0, 1, 2
# ctr[] slots (spsc mode): records written (producer-owned), read (consumer-owned), dropped
_WRITTEN, _READ, _DROPPED = 0, 1, 2


@jit
def ring_push(buf, idx, row):
    """Copy ``row`` into the slot after the newest, overwriting the oldest when full."""
    cap = buf.shape[0]
    w = buf.shape[1]
    if row.shape[0] != w:
        raise ValueError("ring push: len(row) != width")
    h = idx[0]
    for c in range(w):
        buf[h, c] = row[c]
    h += 1
    if h == cap:
        h = 0
    idx[0] = h
    if idx[1] < cap:
        idx[1] += 1
    idx[2] += 1


@jit
def ring_delayed(buf, idx, k, out):
    """out <- the row pushed k samples ago (0 <= k < capacity)."""
    cap = buf.shape[0]
    w = buf.shape[1]
    if k < 0 or k >= cap:
        raise IndexError("ring delayed: k outside [0, capacity)")
    if out.shape[0] != w:
        raise ValueError("ring delayed: len(out) != width")
    r = idx[0] - 1 - k
    if r < 0:
        r += cap
    for c in range(w):
        out[c] = buf[r, c]


@jit
def ring_history(buf, idx, out):
    """out <- [row(t), row(t-1), ..., row(t-n+1)] flattened, n = len(out) / width <= capacity."""
    cap = buf.shape[0]
    w = buf.shape[1]
    n = out.shape[0] // w
    if n * w != out.shape[0] or n < 1 or n > cap:
        raise ValueError("ring history: len(out) must be n * width with 1 <= n <= capacity")
    r = idx[0] - 1
    if r < 0:
        r += cap
    o = 0
    for m in range(n):
        for c in range(w):
            out[o] = buf[r, c]
            o += 1
        r -= 1
        if r < 0:
            r += cap


@jit
def ring_write_slot(buf, slot, row):
    """buf[slot, :] <- row (spsc producer; the caller publishes the counter afterwards)."""
    w = buf.shape[1]
    if row.shape[0] != w:
        raise ValueError("ring push: len(row) != width")
    for c in range(w):
        buf[slot, c] = row[c]


@jit
def ring_read_rows(buf, start, n, out):
    """out[m, :] <- buf[(start + m) % capacity, :] for m < n (spsc consumer)."""
    cap = buf.shape[0]
    w = buf.shape[1]
    r = start % cap
    for m in range(n):
        for c in range(w):
            out[m, c] = buf[r, c]
        r += 1
        if r == cap:
            r = 0


class RingBuffer:
    """``RingBuffer(capacity, width, dtype=np.float64, mode="delay"|"spsc", fill_value=0)``.

    Rows are 1-D arrays of length ``width``; any numeric dtype (a row of another dtype is cast on
    the copy).
    """

    def __init__(self, capacity: int, width: int, dtype=np.float64, *, mode: str = "delay",
                 fill_value=0):
        for name, val in (("capacity", capacity), ("width", width)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise ConfigError(name, val, "an integer >= 1")
        dt = np.dtype(dtype)
        if dt.kind not in "fiub":
            raise ConfigError("dtype", str(dt), "a numeric dtype (float, int, uint, bool)")
        self._mode = check_choice("mode", mode, {"delay", "spsc"})
        self._spsc = mode == "spsc"
        self._cap = int(capacity)
        self._fill_value = fill_value
        self._buf = np.full((self._cap, int(width)), fill_value, dt)
        self._idx = np.zeros(3, np.int64)  # delay: head, count, pushed; spsc: written, read, dropped

    # -- shape ------------------------------------------------------------------------------------
    capacity = property(lambda self: self._cap)
    width = property(lambda self: self._buf.shape[1])
    dtype = property(lambda self: self._buf.dtype)
    mode = property(lambda self: self._mode)

    def __len__(self) -> int:
        """delay: rows holding pushed or filled data (<= capacity); spsc: records not yet drained."""
        i = self._idx
        return int(i[_WRITTEN] - i[_READ]) if self._spsc else int(i[_COUNT])

    count = property(__len__)

    @property
    def pushed(self) -> int:
        """Records accepted by push since construction/clear (spsc: excluding dropped ones)."""
        return int(self._idx[_WRITTEN] if self._spsc else self._idx[_PUSHED])

    @property
    def dropped(self) -> int:
        """spsc: records rejected because the ring was full. Always 0 in delay mode."""
        return int(self._idx[_DROPPED]) if self._spsc else 0

    # -- producer side ----------------------------------------------------------------------------
    def push(self, row) -> bool:
        """Copy ``row`` in. delay: overwrites the oldest, returns True. spsc: returns False and
        counts a drop if the ring is full (never blocks, never overwrites unread records)."""
        if not self._spsc:
            ring_push(self._buf, self._idx, row)
            return True
        c = self._idx
        w = c[_WRITTEN]
        if w - c[_READ] >= self._cap:
            c[_DROPPED] += 1
            return False
        ring_write_slot(self._buf, w % self._cap, row)
        c[_WRITTEN] = w + 1  # publish only after the copy returned (see module docstring)
        return True

    # -- delay-line reads -------------------------------------------------------------------------
    def delayed(self, k: int, out: np.ndarray) -> np.ndarray:
        """out <- row pushed k samples ago (k = 0 newest), 0 <= k < capacity, else IndexError.
        Before k+1 pushes this is the fill value."""
        self._need_delay("delayed")
        ring_delayed(self._buf, self._idx, k, out)
        return out

    def newest(self, out: np.ndarray) -> np.ndarray:
        """out <- the last pushed row (``delayed(0, out)``)."""
        return self.delayed(0, out)

    def history(self, out: np.ndarray) -> np.ndarray:
        """1-D ``out`` of length n*width <- [row(t), row(t-1), ..., row(t-n+1)] (newest first),
        e.g. the NN input X = [x(t)^T x(t-1)^T x(t-2)^T]^T of 4.5.2 with n = 3."""
        self._need_delay("history")
        if out.ndim != 1:  # else numba would try to compile a 2-D variant and fail obscurely
            raise ValueError("RingBuffer.history: out must be 1-D (n * width values)")
        ring_history(self._buf, self._idx, out)
        return out

    def fill(self, value) -> None:
        """Prefill every row with ``value`` (scalar or a row of length width) and mark the ring
        full, e.g. x(t-1) = x(t-2) = x(0) before the first sample, or tau(t-lambda) = tau_0."""
        self._need_delay("fill")
        self._buf[...] = value
        self._idx[_COUNT] = self._cap

    def clear(self) -> None:
        """Back to the construction state (storage = fill_value, counters 0). In spsc mode only
        while neither thread is using the ring."""
        self._buf[...] = self._fill_value
        self._idx[:] = 0

    # -- consumer side (spsc) ---------------------------------------------------------------------
    def drain(self, out: np.ndarray) -> int:
        """Move up to ``out.shape[0]`` oldest pending records into ``out[:n]`` (2-D, width
        columns), oldest first; return n. Consumer thread only."""
        if not self._spsc:
            raise RuntimeError("RingBuffer.drain: only in mode='spsc'")
        if out.ndim != 2 or out.shape[1] != self._buf.shape[1]:
            raise ValueError("RingBuffer.drain: out must be 2-D with width columns")
        c = self._idx
        r = c[_READ]
        n = min(int(c[_WRITTEN] - r), out.shape[0])
        if n > 0:
            ring_read_rows(self._buf, r, n, out)
            c[_READ] = r + n  # release the slots only after the copy returned
        return n

    # -- checkpoint (delay mode) ------------------------------------------------------------------
    def get_state(self) -> dict:
        """Copies of storage and counters (plain arrays for np.savez)."""
        return {"buf": self._buf.copy(), "idx": self._idx.copy()}

    def set_state(self, state) -> None:
        """Restore from ``get_state()``; shapes, dtype kind and index ranges checked first."""
        buf, idx = np.asarray(state["buf"]), np.asarray(state["idx"])
        if buf.shape != self._buf.shape or idx.shape != (3,) or idx.dtype.kind not in "iu":
            raise ConfigError("ring state", f"buf{list(buf.shape)} idx{list(idx.shape)}",
                              f"buf{list(self._buf.shape)} and 3 integer counters")
        if not self._spsc and not (0 <= idx[_HEAD] < self._cap and 0 <= idx[_COUNT] <= self._cap):
            raise ConfigError("ring state idx", idx.tolist(), f"head in [0, {self._cap}), count <= capacity")
        np.copyto(self._buf, buf, casting="same_kind")
        self._idx[:] = idx

    def _need_delay(self, what: str) -> None:
        if self._spsc:
            raise RuntimeError(f"RingBuffer.{what}: not available in mode='spsc' (use drain)")

    def __repr__(self) -> str:
        return (f"RingBuffer(capacity={self._cap}, width={self.width}, dtype={self.dtype}, "
                f"mode={self._mode!r}, len={len(self)})")
