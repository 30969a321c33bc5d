"""Checkpoints of the learned NN state: atomic, non-executable, checked on load.

Format: one ``.npz`` (``np.savez``; loaded with ``allow_pickle=False``) holding the network's
``get_state()`` arrays (weights, momentum, recurrent memory, ...) plus metadata arrays
``__robot_id`` (uint8 UTF-8), ``__format`` (int64 [version]), ``__cycle`` (int64), ``__time``
(float64 epoch seconds).

Writing (:func:`save_checkpoint`, :func:`firmware_py.files.atomic_write`): the bytes go to a
temp file in the same directory (mode 0600, ``O_EXCL | O_NOFOLLOW``, unpredictable name), are
fsync'ed, the temp file is renamed over the target (``os.replace``: atomic on
POSIX) and the directory is fsync'ed. A crash (kill -9, power loss) at any point leaves either
the previous file or the new one, never a half-written one. :class:`Checkpointer` keeps the
``keep`` most recent files ``STEM.NNNNNN.npz`` and writes periodically (non-real-time side:
call :meth:`Checkpointer.maybe_save` outside the loop's cycle, e.g. from the telemetry thread's
``on_drain``) and at shutdown (:meth:`Checkpointer.close`).

Loading (:func:`load_checkpoint`, :func:`warm_start`): a file that is not a regular file of
at most FILE_CAP, not a valid npz, whose arrays would exceed DATA_CAP or whose headers disagree
with their sizes (checked before anything is decompressed or allocated), has pickled objects, the wrong robot id, or arrays of the wrong shape is refused with a
:class:`~firmware_py.errors.ConfigError`; :func:`load_latest` falls back to the previous file.
"""
from __future__ import annotations

import glob
import io
import os
import re
import time
import zipfile

import numpy as np

from firmware_py import files
from firmware_py.errors import ConfigError

FORMAT_VERSION = 1
_META = ("__robot_id", "__format", "__cycle", "__time")
FILE_MODE = 0o600
FILE_CAP = 64 * files.MiB       # a checkpoint file on disk (a network of 256 hidden units: < 1 MiB)
DATA_CAP = 256 * files.MiB      # all its arrays together, uncompressed (checked before reading)
MAX_MEMBERS = 64


def atomic_write(path: str, data: bytes, mode: int = FILE_MODE, field: str = "checkpoint") -> None:
    """Write ``data`` to ``path`` atomically (:func:`firmware_py.files.atomic_write`: O_EXCL temp
    under an unpredictable name, fsync, rename, fsync of the dir); ConfigError(field) on failure."""
    files.atomic_write(path, data, field, mode=mode, what="checkpoint file")


def _check_robot_id(robot_id) -> str:
    if not isinstance(robot_id, str) or not re.match(r"^[A-Za-z0-9_.\-]{1,64}$", robot_id):
        raise ConfigError("robot_id", robot_id, "1-64 characters of A-Z a-z 0-9 _ . -")
    return robot_id


def state_bytes(net, robot_id: str, cycle: int = 0) -> bytes:
    arrays = net.get_state()
    for k in arrays:
        if k.startswith("__"):
            raise ValueError(f"network state key {k} collides with the metadata")
    arrays["__robot_id"] = np.frombuffer(_check_robot_id(robot_id).encode(), np.uint8)
    arrays["__format"] = np.array([FORMAT_VERSION], np.int64)
    arrays["__cycle"] = np.array([int(cycle)], np.int64)
    arrays["__time"] = np.array([time.time()], np.float64)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def save_checkpoint(path, net, robot_id: str, cycle: int = 0, field: str = "checkpoint") -> str:
    """Atomically write ``net``'s learned state (weights, momentum, memory) to ``path``
    (ConfigError(field) if it cannot be written: a directory, read-only, a full disk)."""
    data = state_bytes(net, robot_id, cycle)
    atomic_write(os.fspath(path), data, field=field)
    return os.fspath(path)


def read_checkpoint(path) -> tuple[dict, dict]:
    """(state arrays, metadata) of a checkpoint file; ConfigError if it is not a valid one.

    Bounded before anything is decompressed or allocated: a regular file of at most FILE_CAP,
    at most MAX_MEMBERS arrays, the members' declared sizes summing to at most DATA_CAP, and
    each array's header (dtype, shape) agreeing with its member's size (a header that claims
    2^40 floats in a small member is refused without allocating them). No object arrays."""
    path = os.fspath(path)
    try:
        with files.open_input(path, "checkpoint", cap=FILE_CAP, what="checkpoint file") as f:
            arrays = _read_npz(f)
    except ConfigError as exc:
        got = "" if exc.value in (path, None) else f" (got {exc.value})"
        raise ConfigError("checkpoint", path, exc.allowed + got) from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError,
            NotImplementedError, RuntimeError) as exc:
        raise ConfigError("checkpoint", path, f"a complete npz checkpoint without pickled "
                          f"objects ({exc.__class__.__name__}: {exc})") from None
    missing = [k for k in _META if k not in arrays]
    if missing:
        raise ConfigError("checkpoint", path, f"a checkpoint with metadata {', '.join(missing)}")
    try:
        rid = arrays.pop("__robot_id").astype(np.uint8).tobytes().decode("utf-8")
        meta = {"robot_id": rid, "format": int(arrays.pop("__format")[0]),
                "cycle": int(arrays.pop("__cycle")[0]), "time": float(arrays.pop("__time")[0])}
    except (UnicodeDecodeError, IndexError, ValueError, TypeError) as exc:
        raise ConfigError("checkpoint", path, f"valid metadata ({exc})") from None
    if meta["format"] != FORMAT_VERSION:
        raise ConfigError("checkpoint format", meta["format"], f"{FORMAT_VERSION}")
    return arrays, meta


def _read_npz(f) -> dict:
    """The arrays of an npz (a zip of .npy members) under the caps of :func:`read_checkpoint`."""
    from numpy.lib import format as npf

    with zipfile.ZipFile(f) as z:
        infos = z.infolist()
        if len(infos) > MAX_MEMBERS:
            raise ConfigError("checkpoint", len(infos), f"at most {MAX_MEMBERS} arrays")
        if sum(i.file_size for i in infos) > DATA_CAP:
            raise ConfigError("checkpoint", sum(i.file_size for i in infos),
                              f"arrays of at most {DATA_CAP >> 20} MiB together (uncompressed)")
        out = {}
        for info in infos:
            name = info.filename
            if not name.endswith(".npy") or name[:-4] in out or "/" in name:
                raise ConfigError("checkpoint", name, "npy members with distinct plain names")
            with z.open(info) as m:
                version = npf.read_magic(m)
                if version == (1, 0):
                    shape, fortran, dtype = npf.read_array_header_1_0(m)
                elif version == (2, 0):
                    shape, fortran, dtype = npf.read_array_header_2_0(m)
                else:
                    raise ConfigError("checkpoint", f"{name}: npy version {version}", "1.0 or 2.0")
                if dtype.hasobject:
                    raise ConfigError("checkpoint", name, "arrays without pickled objects")
                count = 1
                for d in shape:
                    count *= int(d)
                nbytes = count * dtype.itemsize
                if nbytes != info.file_size - m.tell():
                    raise ConfigError("checkpoint", f"{name}: header {dtype}{tuple(shape)}",
                                      f"a header matching the member's {info.file_size} bytes")
                data = m.read(nbytes + 1)
                if len(data) != nbytes:
                    raise ConfigError("checkpoint", name, "a complete array")
            a = np.frombuffer(data, dtype=dtype, count=count)
            a = a.reshape(shape[::-1]).T if fortran else a.reshape(shape)
            out[name[:-4]] = a.copy()
    return out


def load_checkpoint(path, net, robot_id: str) -> dict:
    """Warm start: restore ``net`` from ``path`` after checking the robot id and the network
    shape (all-or-nothing: ``Network.set_state`` checks every array before writing). Returns
    the metadata."""
    arrays, meta = read_checkpoint(path)
    if meta["robot_id"] != _check_robot_id(robot_id):
        raise ConfigError("checkpoint robot_id", meta["robot_id"], f"{robot_id!r} (this robot)")
    net.set_state(arrays)
    return meta


def checkpoint_files(stem) -> list:
    """Numbered checkpoints STEM.NNNNNN.npz, newest first."""
    stem = os.fspath(stem)
    base = stem[:-4] if stem.endswith(".npz") else stem
    files = glob.glob(glob.escape(base) + ".[0-9][0-9][0-9][0-9][0-9][0-9].npz")
    return sorted(files, reverse=True)


def load_latest(stem, net, robot_id: str) -> tuple[str, dict]:
    """Warm start from the newest valid numbered checkpoint (older ones as fallback). A robot
    id or shape mismatch is not skipped: it is an error (wrong file set, not a torn write)."""
    errors = []
    for f in checkpoint_files(stem):
        try:
            arrays, meta = read_checkpoint(f)
        except ConfigError as exc:
            errors.append(f"{f}: {exc}")
            continue
        if meta["robot_id"] != robot_id:
            raise ConfigError("checkpoint robot_id", meta["robot_id"], f"{robot_id!r} (this robot)")
        net.set_state(arrays)
        return f, meta
    raise ConfigError("checkpoint", os.fspath(stem), "at least one valid checkpoint"
                      + (f" ({'; '.join(errors)})" if errors else " (none found)"))


class Checkpointer:
    """Periodic + shutdown checkpoints of one network, keeping the ``keep`` newest files."""

    def __init__(self, stem, net, robot_id: str, period_s: float = 10.0, keep: int = 2,
                 clock=time.monotonic):
        self.stem = os.fspath(stem)
        self.base = self.stem[:-4] if self.stem.endswith(".npz") else self.stem
        files.check_output(self.stem, "checkpoint.path", what="checkpoint file")
        self.net = net
        self.robot_id = _check_robot_id(robot_id)
        if not (period_s > 0):
            raise ConfigError("checkpoint.period_s", period_s, "> 0 s")
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ConfigError("checkpoint.keep", keep, "an integer >= 1")
        self.period_s = float(period_s)
        self.keep = keep
        self.clock = clock
        existing = checkpoint_files(self.base)
        self.serial = int(existing[0].rsplit(".", 2)[-2]) + 1 if existing else 0
        self._last = clock()
        self.saved = 0
        self.last_path: str | None = None

    def save(self, cycle: int = 0) -> str:
        path = f"{self.base}.{self.serial % 1_000_000:06d}.npz"
        save_checkpoint(path, self.net, self.robot_id, cycle)
        self.serial += 1
        self.saved += 1
        self.last_path = path
        self._last = self.clock()
        for old in checkpoint_files(self.base)[self.keep:]:
            try:
                os.remove(old)
            except OSError:
                pass
        return path

    def maybe_save(self, cycle: int = 0) -> str | None:
        if self.clock() - self._last >= self.period_s:
            return self.save(cycle)
        return None

    def close(self, cycle: int = 0) -> str:
        """The shutdown checkpoint."""
        return self.save(cycle)
