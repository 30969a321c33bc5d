"""Files in and out, the one place that touches them: bounded reads, atomic writes, early checks.

Every file the project reads or writes goes through here, so the rules hold everywhere:

* **Only regular files are read, with a size cap.** :func:`open_input` opens with
  ``O_NONBLOCK`` (a FIFO or a tty never blocks the open), checks ``fstat`` says a regular file
  (a FIFO, a device such as ``/dev/zero``, a directory or a socket is refused), and that its
  size is within the caller's cap; :func:`read_bytes` / :func:`read_text` then read at most
  ``cap + 1`` bytes (a file that grows meanwhile is refused, never read without a limit).
* **Output paths are checked before the work starts** (:func:`check_output`): not a directory,
  FIFO or device, in an existing directory we may write to, a writable file if it exists. A run
  that would fail at the end to save its result fails at the start instead.
* **Writes are atomic and never follow a planted link** (:func:`atomic_write`,
  :func:`atomic_writer`): the bytes go to a temp file in the target's directory created with
  ``O_CREAT | O_EXCL | O_NOFOLLOW`` under an unpredictable name (so a symlink planted at a guessed
  name is never followed and never overwritten), are fsync'ed, renamed over the target
  (``os.replace``: atomic on POSIX) and the directory is fsync'ed. A crash leaves the old file
  or the new one, never a mixture.
* **Streams** (telemetry, CAN logs, journals: written while the run goes on) are opened with
  :func:`open_output`: the same checks, ``O_NONBLOCK`` on open (a FIFO without a reader is an
  error, not a hang).

Every failure is a :class:`~firmware_py.errors.ConfigError` naming the field (the CLI's one line
and exit 2); an OS error on a write (disk full, read-only file system) is one too, with the
errno's text.
"""
from __future__ import annotations

import contextlib
import os
import secrets
import stat

from firmware_py.errors import ConfigError

KiB, MiB, GiB = 1 << 10, 1 << 20, 1 << 30
TEXT_CAP = 1 * MiB          # configs, calibration files, scenarios, JSON side files
LOG_CAP = 2 * GiB           # telemetry logs and sweep results read back
_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR,
          "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _kind(mode) -> str:
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _fspath(field: str, path) -> str:
    try:
        p = os.fspath(path)
    except TypeError:
        raise ConfigError(field, path, "a file path") from None
    if isinstance(p, bytes):
        p = os.fsdecode(p)
    if not p or "\x00" in p:
        raise ConfigError(field, path, "a file path")
    return p


def _why(exc: OSError) -> str:
    return exc.strerror or exc.__class__.__name__


# ------------------------------------------------------------------------------------ reading
def open_input(path, field: str, *, cap: int, what: str = "file"):
    """A binary file object of the regular file ``path`` (at most ``cap`` bytes), or
    ConfigError(field) naming why not: missing, unreadable, not a regular file, too large."""
    p = _fspath(field, path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise ConfigError(field, p, f"an existing {what}") from None
    except OSError as exc:
        raise ConfigError(field, p, f"a readable {what} ({_why(exc)})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(field, p, f"a regular {what} (this is {_kind(st.st_mode)})")
        if st.st_size > cap:
            raise ConfigError(field, p, f"a {what} of at most {_size(cap)} "
                              f"(this one has {_size(st.st_size)})")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bytes(path, field: str, *, cap: int = TEXT_CAP, what: str = "file") -> bytes:
    """The bytes of the regular file ``path``; ConfigError if it is not one or exceeds ``cap``."""
    with open_input(path, field, cap=cap, what=what) as f:
        try:
            data = f.read(cap + 1)
        except OSError as exc:
            raise ConfigError(field, os.fspath(path), f"a readable {what} ({_why(exc)})") from None
    if len(data) > cap:
        raise ConfigError(field, os.fspath(path), f"a {what} of at most {_size(cap)}")
    return data


def read_text(path, field: str, *, cap: int = TEXT_CAP, what: str = "file") -> str:
    """UTF-8 text of the regular file ``path`` (see :func:`read_bytes`)."""
    data = read_bytes(path, field, cap=cap, what=what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(field, f"{os.fspath(path)}: byte {exc.start}", "UTF-8 text") from None


def check_input(path, field: str, *, cap: int = TEXT_CAP, what: str = "file") -> str:
    """``path`` if it is a readable regular file within ``cap`` (opened and closed: a FIFO is
    refused without blocking)."""
    with open_input(path, field, cap=cap, what=what):
        pass
    return _fspath(field, path)


def _size(n: int) -> str:
    for unit, div in (("GiB", GiB), ("MiB", MiB), ("KiB", KiB)):
        if n >= div:
            return f"{n / div:g} {unit}"
    return f"{n} bytes"


# ------------------------------------------------------------------------------------ writing
def check_output(path, field: str, *, suffixes=None, what: str = "file") -> str:
    """Check, before any work, that ``path`` can be written: not a directory, FIFO or device; in
    an existing directory we may create files in; a writable regular file if it exists. Returns
    the path. (A full disk is only seen when writing: the writers turn that into the same
    ConfigError.)"""
    p = _fspath(field, path)
    if suffixes and not p.lower().endswith(tuple(suffixes)):
        raise ConfigError(field, p, f"a {what} path ending in " + " or ".join(suffixes))
    try:
        st = os.stat(p)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise ConfigError(field, p, f"a writable {what} path ({_why(exc)})") from None
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(field, p, f"a regular {what} path (this is {_kind(st.st_mode)})")
        if not os.access(p, os.W_OK):
            raise ConfigError(field, p, f"a writable {what} (permission denied)")
    d = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(d):
        raise ConfigError(field, p, f"a {what} in an existing directory")
    if not os.access(d, os.W_OK | os.X_OK):
        raise ConfigError(field, p, f"a {what} in a directory we may write to ({d}: "
                          "permission denied)")
    return p


def _tmp_name(path: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    return os.path.join(d, f".{os.path.basename(path)}.{secrets.token_hex(8)}.tmp")


def _create_excl(tmp: str, mode: int) -> int:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0)
    return os.open(tmp, flags, mode)


def fsync_dir(d: str) -> None:
    try:
        fd = os.open(d, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_writer(path, field: str, *, mode: int = 0o644, text: bool = False,
                  what: str = "file", before_replace=None):
    """``with atomic_writer(p, "out") as f: f.write(...)``: ``p`` appears complete or not at all
    (see the module docstring). An OS error (disk full, read-only) is ConfigError(field)."""
    p = check_output(path, field, what=what)
    tmp = _tmp_name(p)
    try:
        fd = _create_excl(tmp, mode)
    except OSError as exc:
        raise ConfigError(field, p, f"a writable {what} ({_why(exc)})") from None
    try:
        with os.fdopen(fd, "w" if text else "wb", **({"encoding": "utf-8"} if text else {})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        if before_replace is not None:         # tests: interrupt between write and replace
            before_replace(tmp)
        os.replace(tmp, p)
    except OSError as exc:
        _remove(tmp)
        raise ConfigError(field, p, f"a writable {what} ({_why(exc)})") from None
    except BaseException:
        _remove(tmp)
        raise
    fsync_dir(os.path.dirname(os.path.abspath(p)))


def atomic_write(path, data, field: str, *, mode: int = 0o644, what: str = "file",
                 before_replace=None) -> str:
    """Write ``data`` (bytes or str) to ``path`` atomically; returns the path."""
    text = isinstance(data, str)
    with atomic_writer(path, field, mode=mode, text=text, what=what,
                       before_replace=before_replace) as f:
        f.write(data)
    return os.fspath(path)


def _remove(p: str) -> None:
    try:
        os.remove(p)
    except OSError:
        pass


def open_output(path, field: str, *, binary: bool = False, mode: int = 0o644,
                buffering: int = -1, append: bool = False, what: str = "file"):
    """A file object for a stream written while the run goes on (telemetry, CAN log): the
    checks of :func:`check_output`, then an open that cannot block (``O_NONBLOCK``: a FIFO that
    appeared meanwhile is an error) and must yield a regular file."""
    p = check_output(path, field, what=what)
    flags = os.O_WRONLY | os.O_CREAT | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY
    flags |= os.O_APPEND if append else os.O_TRUNC
    try:
        fd = os.open(p, flags, mode)
    except OSError as exc:
        raise ConfigError(field, p, f"a writable {what} ({_why(exc)})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(field, p, f"a regular {what} path (this is {_kind(st.st_mode)})")
        os.set_blocking(fd, True)
        kw = {} if binary else {"encoding": "utf-8"}
        return os.fdopen(fd, ("a" if append else "w") + ("b" if binary else ""),
                         buffering=buffering, **kw)
    except BaseException:
        os.close(fd)
        raise
