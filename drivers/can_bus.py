"""Opening the joint-drive bus, a strict socketcand client, and the CAN log writer.

* :func:`open_bus` opens a python-can bus by interface name, the ``can.Bus(interface=...,
  channel=...)`` way, with named errors (ConfigError, exit 2) instead of tracebacks:
  ``socketcan`` (the robot PC: ``channel = "can0"``), ``socketcand`` (the emulator / a
  remote bus: our :class:`SocketcandBus`), ``slcan``, ``virtual`` and the other python-can
  back-ends. :func:`open_bus_from_config` takes the deployment TOML's ``[drivers.can]``.
* :class:`SocketcandBus` is a ``can.BusABC`` that speaks socketcand's raw mode and never
  re-delivers a frame: a message it cannot parse is a counted, named transport error
  (:attr:`~SocketcandBus.errors`, :attr:`~SocketcandBus.last_error`, the
  :attr:`~SocketcandBus.on_error` callback), the valid frames around it are kept, and a
  parser that sees nothing but garbage (``max_consecutive_errors``) or a closed connection
  wedges the bus: every later ``recv``/``send`` raises :class:`TransportError` until
  :meth:`~SocketcandBus.reconnect`.
* :class:`CanLogWriter` is a python-can listener that writes .asc/.blf/.log/.csv/.trc in
  timestamp order from a thread of its own and never raises into the caller: a failure (full
  disk, a NaN timestamp, a writer that falls behind) is caught and recorded in
  :attr:`~CanLogWriter.complete` / :attr:`~CanLogWriter.error`, and the loop goes on.
"""
from __future__ import annotations

import heapq
import logging
import math
import os
import re
import select
import socket
import threading
import time
from collections import deque

import can

from firmware_py.errors import ConfigError

#: python-can interfaces a bus may be opened by name (udp_multicast deliberately absent)
INTERFACES = ("socketcand", "slcan", "socketcan", "virtual", "pcan", "kvaser", "vector",
              "ixxat", "gs_usb", "serial", "cantact", "seeedstudio", "robotell", "nican",
              "neovi", "systec", "usb2can", "canalystii", "etas", "nixnet", "neousys", "iscan")
DEFAULT_SOCKETCAND_PORT = 29536
#: suffixes :class:`CanLogWriter` writes (python-can's writers; all of them replay with can.player)
CAN_LOG_SUFFIXES = (".asc", ".blf", ".log", ".csv", ".trc")

log = logging.getLogger(__name__)


class TransportError(can.CanOperationError):
    """The transport under the CAN bus failed: a message that does not parse, a wedged parser,
    a closed connection. Named (its text says which) and counted, never silent."""


# ================================================================== strict socketcand client
_FRAME_RE = re.compile(rb" *frame ([0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}) ([0-9]{1,12}(?:\.[0-9]{1,9})?)"
                       rb"(?: ([0-9A-Fa-f]*))? *")
_WORD_RE = re.compile(rb" *(ok|echo) *")
_HEX = [b"%X" % i for i in range(256)]      # a data byte as socketcand writes it
_MAX_MESSAGE = 256          # bytes between '<' and '>' (a 64-byte frame is ~170)


def _show(b: bytes, n: int = 60) -> str:
    s = b.decode("ascii", "replace")
    return repr(s if len(s) <= n else s[:n] + "...")


class SocketcandBus(can.BusABC):
    """A CAN bus served by socketcand (raw mode), parsed strictly.

    ``token``: presented in the open command, ``< open CHANNEL TOKEN >``, for a server that
    requires one (hil/socketcand_server.py, ``--token-file``). Every call is bounded in time:
    connect and handshake by ``connect_timeout``, ``send`` by ``send_timeout``.

    Transport errors (see the module doc): ``errors`` counts them, ``last_error`` is the
    latest reason, ``on_error(TransportError)`` (if set) is called for each, and ``wedged``
    holds the reason once the bus gave up.
    """

    def __init__(self, channel: str = "can0", host: str = "127.0.0.1",
                 port: int = DEFAULT_SOCKETCAND_PORT, *, token: str | None = None,
                 connect_timeout: float = 2.0, send_timeout: float = 0.1,
                 max_consecutive_errors: int = 8, tcp_tune: bool = True, can_filters=None,
                 **kwargs):
        self.channel = str(channel)
        self.host, self.port = host, int(port)
        self.channel_info = f"socketcand {self.channel}@{host}:{self.port}"
        self._token = token
        self.connect_timeout = float(connect_timeout)
        self.send_timeout = float(send_timeout)
        self.max_consecutive_errors = int(max_consecutive_errors)
        self.tcp_tune = bool(tcp_tune)
        self.on_error = None
        self.errors = 0
        self.consecutive_errors = 0
        self.last_error: str | None = None
        self.wedged: str | None = None
        #: the connection itself is gone (reset / closed by the server, a failed send): a lost
        #: link, not a garbled stream (the drive set reports it as the link lost, not a bus error)
        self.lost: str | None = None
        self.frames_rx = 0
        self.frames_tx = 0
        self.reconnects = 0
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._queue: deque = deque()
        self._connect()
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------------- connection
    def _connect(self) -> None:
        deadline = time.monotonic() + self.connect_timeout
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        except OSError as exc:
            raise can.CanInitializationError(
                f"socketcand {self.host}:{self.port}: cannot connect ({exc})") from None
        if self.tcp_tune:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = sock
        self._buf.clear()
        self._queue.clear()
        try:
            self._expect(b"hi", deadline)
            opening = f"< open {self.channel}{' ' + self._token if self._token else ''} >"
            sock.sendall(opening.encode("ascii"))
            self._expect(b"ok", deadline)
            sock.sendall(b"< rawmode >")
            self._expect(b"ok", deadline)
        except (OSError, can.CanError) as exc:
            sock.close()
            self._sock = None
            if isinstance(exc, can.CanInitializationError):
                raise
            raise can.CanInitializationError(f"socketcand {self.host}:{self.port}: handshake "
                                             f"failed ({exc})") from None
        sock.settimeout(self.send_timeout)
        self.wedged = None
        self.lost = None
        self.consecutive_errors = 0

    def _expect(self, word: bytes, deadline: float) -> None:
        """Read until one complete ``< ... >`` message; it must be ``< word >``."""
        sock = self._sock
        while True:
            start = self._buf.find(b"<")
            end = self._buf.find(b">", start + 1) if start >= 0 else -1
            if end >= 0:
                body = bytes(self._buf[start + 1:end]).strip()
                del self._buf[:end + 1]
                if body != word:
                    raise can.CanInitializationError(
                        f"socketcand {self.host}:{self.port}: expected '< {word.decode()} >', "
                        f"got {_show(b'< ' + body + b' >')}")
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise can.CanInitializationError(
                    f"socketcand {self.host}:{self.port}: no '< {word.decode()} >' within "
                    f"{self.connect_timeout:g} s")
            sock.settimeout(left)
            data = sock.recv(4096)
            if not data:
                raise can.CanInitializationError(
                    f"socketcand {self.host}:{self.port}: connection closed during the handshake"
                    + (f" after {_show(bytes(self._buf))}" if self._buf else ""))
            self._buf += data

    def reconnect(self) -> None:
        """Close and open the session again (bounded by ``connect_timeout``); raises
        can.CanInitializationError if the server does not take us back."""
        self._close_socket()
        self._connect()
        self.reconnects += 1

    def _close_socket(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None

    # ----------------------------------------------------------------------------- errors
    def _error(self, reason: str) -> None:
        self.errors += 1
        self.consecutive_errors += 1
        self.last_error = reason
        cb = self.on_error
        if cb is not None:
            try:
                cb(TransportError(reason))
            except Exception:  # noqa: BLE001, S110 - a callback must not break the parser
                pass
        if self.wedged is None and self.consecutive_errors >= self.max_consecutive_errors:
            self._wedge(f"{self.consecutive_errors} consecutive transport errors "
                        f"(last: {reason})")

    def _wedge(self, reason: str) -> None:
        self.wedged = reason
        self._close_socket()

    def _raise_wedged(self):
        raise TransportError(f"{self.channel_info}: transport stopped: {self.wedged}")

    # ---------------------------------------------------------------------------- parsing
    def _parse(self) -> None:
        """Turn the complete messages in the buffer into frames (each byte is consumed once)."""
        buf = self._buf
        n = len(buf)
        pos = 0
        while pos < n:
            start = buf.find(b"<", pos)
            if start < 0:
                junk = bytes(buf[pos:]).strip()
                if junk:
                    self._error(f"bytes outside a message: {_show(junk)}")
                pos = n
                break
            if start > pos and bytes(buf[pos:start]).strip():
                self._error(f"bytes outside a message: {_show(bytes(buf[pos:start]).strip())}")
            end = buf.find(b">", start + 1)
            if end < 0:
                if n - start > _MAX_MESSAGE:
                    nxt = buf.find(b"<", start + 1)
                    self._error(f"message without '>' after {_MAX_MESSAGE} bytes: "
                                f"{_show(bytes(buf[start:start + 40]))}")
                    pos = nxt if nxt >= 0 else n
                    continue
                pos = start            # incomplete: wait for the rest
                break
            inner = buf.rfind(b"<", start + 1, end)
            if inner >= 0:             # a message cut short by the next one: drop the stub only
                self._error(f"truncated message: {_show(bytes(buf[start:inner]))}")
                start = inner
            self._message(buf, start + 1, end)
            pos = end + 1
        del buf[:pos]

    def _message(self, buf, i: int, j: int) -> None:
        """The message between ``<`` at i - 1 and ``>`` at j (parsed in place, no copy)."""
        m = _FRAME_RE.fullmatch(buf, i, j)
        if m is not None:
            cid_s, data_s = m.group(1), m.group(3) or b""
            if len(data_s) % 2 or len(data_s) > 16:
                self._error(f"malformed frame data (hex digits: {len(data_s)}): "
                            f"{_show(b'<' + bytes(buf[i:j]) + b'>')}")
                return
            cid = int(cid_s, 16)
            ext = len(cid_s) == 8
            if cid > (0x1FFFFFFF if ext else 0x7FF):
                self._error(f"identifier out of range: {_show(b'<' + bytes(buf[i:j]) + b'>')}")
                return
            data = bytes.fromhex(data_s.decode("ascii"))
            self._queue.append(can.Message(timestamp=float(m.group(2)), arbitration_id=cid,
                                           is_extended_id=ext, dlc=len(data), data=data,
                                           is_rx=True, channel=self.channel))
            self.frames_rx += 1
            self.consecutive_errors = 0
            return
        if _WORD_RE.fullmatch(buf, i, j) is not None:
            return
        body = bytes(buf[i:j]).strip()
        if body.startswith(b"frame"):
            self._error(f"malformed frame: {_show(b'< ' + body + b' >')}")
        elif body.startswith(b"error"):
            self._error(f"server error: {_show(b'< ' + body + b' >')}")
        else:
            self._error(f"unknown message: {_show(b'< ' + body + b' >')}")

    # ------------------------------------------------------------------------------- BusABC
    def _recv_internal(self, timeout):
        if self._queue:
            return self._queue.popleft(), False
        if self.wedged is not None:
            self._raise_wedged()
        try:
            r, _, _ = select.select([self._sock], [], [], timeout)
        except (OSError, ValueError) as exc:
            self._wedge(f"select failed ({exc})")
            self._raise_wedged()
        if not r:
            return None, False
        try:
            data = self._sock.recv(65536)
        except (BlockingIOError, InterruptedError, TimeoutError):
            return None, False
        except OSError as exc:
            self.lost = f"receive failed ({exc})"
            self._error(f"receive failed ({exc})")
            self._wedge(f"receive failed ({exc})")
            self._raise_wedged()
        if not data:
            self.lost = "connection closed by the server"
            self._error("connection closed by the server")
            self._wedge("connection closed by the server")
            self._raise_wedged()
        if self.tcp_tune and hasattr(socket, "TCP_QUICKACK"):
            try:
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            except OSError:
                pass
        self._buf += data
        self._parse()
        if self._queue:
            return self._queue.popleft(), False
        if self.wedged is not None:
            self._raise_wedged()
        return None, False

    @staticmethod
    def _send_line(msg: can.Message) -> bytes:
        n = msg.dlc
        cid = msg.arbitration_id
        head = b"%08X" % (cid & 0x1FFFFFFF) if msg.is_extended_id else b"%03X" % (cid & 0x7FF)
        return b"< send %s %X %s >" % (head, n, b" ".join([_HEX[b] for b in msg.data[:n]]))

    def send(self, msg: can.Message, timeout=None) -> None:
        self._sendall(self._send_line(msg), 1)

    def send_batch(self, msgs) -> None:
        """Several frames in one write (one system call, one wake-up of the server): the RPDOs
        of a cycle. Same errors as :meth:`send`; the frames go out in order."""
        self._sendall(b"".join([self._send_line(m) for m in msgs]), len(msgs))

    def _sendall(self, line: bytes, n_frames: int) -> None:
        if self.wedged is not None:
            self._raise_wedged()
        try:
            self._sock.sendall(line)
        except OSError as exc:
            reason = f"send failed ({exc or type(exc).__name__})"
            if not isinstance(exc, TimeoutError):
                self.lost = reason
            self._error(reason)
            if not isinstance(exc, TimeoutError):
                self._wedge(reason)
            raise TransportError(f"{self.channel_info}: {reason}") from None
        self.frames_tx += n_frames

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else -1

    def shutdown(self) -> None:
        super().shutdown()
        self._close_socket()


# =========================================================================== opening a bus
def _probe_serial(channel) -> None:
    if not channel or not os.path.exists(str(channel).split("@")[0]):
        raise ConfigError("channel", channel, "an existing serial device of the slcan adapter "
                          "(e.g. /dev/ttyACM0 or the emulator's /dev/pts/N)")


def _check_netdev(channel) -> None:
    name = str(channel or "")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,15}", name):
        raise ConfigError("channel", channel, "a SocketCAN network interface name such as can0")
    if not os.path.exists(f"/sys/class/net/{name}"):
        raise ConfigError("channel", channel, "an existing SocketCAN interface (bring it up "
                          "first: ip link set can0 up type can bitrate 1000000; see docs/deploy.md)")


def open_bus(interface: str, channel=None, *, bitrate: int | None = None,
             host: str | None = None, port: int | None = None, token: str | None = None,
             **kwargs) -> can.BusABC:
    """A python-can bus by interface name, e.g. ``open_bus("socketcan", "can0")``,
    ``open_bus("socketcand", "can0", host="127.0.0.1", port=29536)``,
    ``open_bus("virtual", "test")``. Bad names and unreachable buses are ConfigError
    (``interface`` / ``channel``). ``bitrate`` goes to back-ends that set it (slcan, pcan, ...);
    a SocketCAN interface's bitrate is the kernel's (``ip link``) and is not passed.
    ``kwargs`` go to the back-end (e.g. ``receive_own_messages``)."""
    if interface not in INTERFACES:
        raise ConfigError("interface", interface, "a python-can interface: " + ", ".join(INTERFACES))
    if interface == "socketcand":
        host = host or "127.0.0.1"
        port = DEFAULT_SOCKETCAND_PORT if port is None else port
        token = socketcand_token() if token is None else token    # $NNCTL_SOCKETCAND_TOKEN
        try:
            return SocketcandBus(channel or "can0", host, port, token=token, **kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            raise ConfigError("channel", f"{host}:{port}",
                              f"a reachable socketcand server ({exc})") from None
    if interface == "slcan":
        _probe_serial(channel)
        kwargs.setdefault("sleep_after_open", 0)  # the stock driver sleeps 2 s otherwise
    if interface == "socketcan":
        _check_netdev(channel)
    elif bitrate is not None:
        kwargs["bitrate"] = bitrate
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (can.CanError, OSError, ValueError, TimeoutError, ImportError) as exc:
        raise ConfigError("channel", channel, f"a reachable {interface} bus ({exc})") from None


def channel_name(bus, default=None):
    """The channel a bus is on, as a plain value for Message.channel and logs (python-can's
    virtual bus keeps a list of queues in ``.channel`` and the name in ``.channel_id``)."""
    for attr in ("channel_id", "channel"):
        v = getattr(bus, attr, None)
        if isinstance(v, (str, int)):
            return v
    return default if isinstance(default, (str, int)) else None


def open_bus_from_config(section) -> can.BusABC:
    """:func:`open_bus` from a ``[drivers.can]`` table (a dict or an object with attributes
    ``interface``, ``channel``, ``bitrate``, ``host``, ``port``, optionally ``token_file``)."""
    get = section.get if isinstance(section, dict) else (lambda k, d=None: getattr(section, k, d))
    interface = get("interface")
    token = socketcand_token(get("token_file"))
    kw = {}
    if interface == "socketcand":
        kw = {"host": get("host"), "port": get("port"), "token": token}
    return open_bus(interface, get("channel"), bitrate=get("bitrate"), **kw)


TOKEN_ENV = "NNCTL_SOCKETCAND_TOKEN"
_TOKEN_RE = re.compile(r"[!-;=?-~]{8,128}")     # printable, no space, no '<' or '>'


def read_token(path) -> str:
    """The socketcand token from a file (first line, stripped): 8..128 printable characters
    without spaces, '<' or '>'. A file others can read is refused (the token is a credential)."""
    try:
        if not os.path.isfile(path):
            raise ConfigError("token-file", path, "a regular file")
        if os.stat(path).st_mode & 0o077:
            raise ConfigError("token-file", path, "a file only its owner can read (chmod 600)")
        with open(path, "rb") as f:
            raw = f.read(4096)
    except OSError as exc:
        raise ConfigError("token-file", path, f"a readable file ({exc.strerror})") from None
    tok = raw.decode("ascii", "replace").splitlines()[0].strip() if raw.strip() else ""
    if not _TOKEN_RE.fullmatch(tok):
        raise ConfigError("token-file", path, "one line of 8..128 printable characters "
                          "without spaces, '<' or '>'")
    return tok


def socketcand_token(token_file=None) -> str | None:
    """The token a socketcand server requires / a client presents: from ``token_file`` if
    given, else the environment variable NNCTL_SOCKETCAND_TOKEN, else None (no token)."""
    if token_file:
        return read_token(token_file)
    tok = os.environ.get(TOKEN_ENV)
    if tok is None or tok == "":
        return None
    if not _TOKEN_RE.fullmatch(tok):
        raise ConfigError(TOKEN_ENV, "(hidden)", "8..128 printable characters without spaces, "
                          "'<' or '>'")
    return tok


# ============================================================================== CAN logs
class GuardedListener(can.Listener):
    """Wraps a listener so that its exceptions never reach the control loop: the first one is
    recorded (``error``), the listener is switched off (``complete`` False) and the frames it
    missed are counted (``frames_dropped``)."""

    def __init__(self, inner):
        self.inner = inner
        self.complete = True
        self.error: str | None = None
        self.frames_dropped = 0      # frames the listener did not take (its error and after)

    def on_message_received(self, msg) -> None:
        if not self.complete:
            self.frames_dropped += 1
            return
        try:
            self.inner.on_message_received(msg)
        except Exception as exc:  # noqa: BLE001 - disk full, bad timestamp, ...
            self.complete = False
            self.frames_dropped += 1
            self.error = f"{type(exc).__name__}: {exc}"[:300]

    def stop(self) -> None:
        stop = getattr(self.inner, "stop", None)
        if stop is not None:
            try:
                stop()
            except Exception as exc:  # noqa: BLE001
                if self.complete:
                    self.complete, self.error = False, f"{type(exc).__name__}: {exc}"[:300]


def guard_listener(listener):
    """``listener`` itself if it never raises (a CanLogWriter), else a GuardedListener."""
    if isinstance(listener, (CanLogWriter, GuardedListener)):
        return listener
    return GuardedListener(listener)


class CanLogWriter(can.Listener):
    """A CAN log in timestamp order, written off the control loop.

    ``on_message_received`` copies the frame (the master reuses its Message objects) into a
    queue and returns; a thread sorts the frames by timestamp in a window of ``window_s``
    seconds and writes them with python-can's writer for the file's suffix (.asc, .blf, .log,
    .csv, .trc). Nothing here ever raises into the caller once the file is open:

    * a writer error (disk full, ...) stops the writing, ``complete`` turns False and
      ``error`` names the reason (first, even when a per-frame reason below came before it:
      that one follows after "; before it: "); frames after it are counted in
      ``frames_dropped``;
    * a frame with a non-finite timestamp, or one older than frames already written (it came
      more than ``window_s`` late), is not written (the order holds) and marks the log
      incomplete;
    * more than ``max_pending`` frames waiting (the writer fell behind) likewise.

    ``stop()`` writes what is left and closes the file (bounded by ``stop_timeout``).
    """

    def __init__(self, path: str, *, window_s: float = 1.0, flush_s: float = 0.1,
                 max_pending: int = 1 << 17, stop_timeout: float = 10.0):
        suffix = os.path.splitext(str(path))[1].lower()
        if suffix not in CAN_LOG_SUFFIXES:
            raise ConfigError("can-log", path, "a file name ending in " + ", ".join(CAN_LOG_SUFFIXES))
        try:
            self._writer = can.Logger(str(path))
        except (OSError, ValueError) as exc:
            raise ConfigError("can-log", path, f"a writable file ({exc})") from None
        self.path = str(path)
        self.window_s = float(window_s)
        self.flush_s = float(flush_s)
        self.max_pending = int(max_pending)
        self.stop_timeout = float(stop_timeout)
        self.complete = True
        self.error: str | None = None
        self.frames_written = 0
        self.frames_dropped = 0
        self._seq = 0
        self._pending: deque = deque()
        self._heap: list = []
        self._last_written = -math.inf
        self._newest = -math.inf
        self._writer_failed = False
        self._stop = threading.Event()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="can-log", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------------- called by the loop
    def on_message_received(self, msg) -> None:
        try:
            if self._stopped:
                return
            if len(self._pending) >= self.max_pending:
                self._incomplete(f"the log writer fell behind ({self.max_pending} frames waiting)")
                self.frames_dropped += 1
                return
            self._seq += 1
            # a copy: the caller reuses its Message objects and their data buffers
            self._pending.append((msg.timestamp, self._seq, msg.arbitration_id, msg.is_extended_id,
                                  msg.is_remote_frame, msg.is_error_frame, msg.is_rx,
                                  msg.channel, msg.dlc, bytes(msg.data)))
        except Exception as exc:  # noqa: BLE001 - never into the control loop
            self.frames_dropped += 1
            self._incomplete(f"frame not logged ({type(exc).__name__}: {exc})")

    def __call__(self, msg) -> None:
        self.on_message_received(msg)

    # ------------------------------------------------------------------------ bookkeeping
    def _incomplete(self, reason: str) -> None:
        if self.complete:
            self.complete = False
            self.error = reason[:300]

    def _writer_stopped(self, exc: Exception) -> None:
        """The writer failed: nothing more is written, and this is the reason the log names
        first (an earlier per-frame reason, e.g. one late frame, is kept after it)."""
        self._writer_failed = True
        reason = f"writer: {type(exc).__name__}: {exc}"
        if not self.complete and self.error:          # called once: writing ends here
            reason += f"; before it: {self.error}"
        self.complete = False
        self.error = reason[:300]

    def status(self) -> dict:
        """For the run's JSON: ``can_log_complete``, ``can_log_error``, counts."""
        return {"can_log": self.path, "can_log_complete": self.complete,
                "can_log_error": self.error, "can_log_frames": self.frames_written,
                "can_log_frames_dropped": self.frames_dropped}

    # ------------------------------------------------------------------------ the writer
    def _take(self) -> None:
        pend, heap = self._pending, self._heap
        while pend:
            item = pend.popleft()
            ts = item[0]
            if not isinstance(ts, (int, float)) or not math.isfinite(ts):
                self.frames_dropped += 1
                self._incomplete(f"frame 0x{item[2]:X} with timestamp {ts!r} not logged")
                continue
            self._newest = max(self._newest, ts)
            heapq.heappush(heap, item)

    def _write_until(self, t_limit: float) -> None:
        heap, w = self._heap, self._writer
        n = 0
        while heap and heap[0][0] <= t_limit:
            item = heapq.heappop(heap)
            ts = item[0]
            if self._writer_failed:
                self.frames_dropped += 1
                continue
            if ts < self._last_written:
                self.frames_dropped += 1
                self._incomplete(f"frame 0x{item[2]:X} at t={ts:.6f} came more than "
                                 f"{self.window_s:g} s after later frames (not logged: the "
                                 f"log stays in timestamp order)")
                continue
            try:
                w.on_message_received(can.Message(
                    timestamp=ts, arbitration_id=item[2], is_extended_id=item[3],
                    is_remote_frame=item[4], is_error_frame=item[5], is_rx=item[6],
                    channel=item[7], dlc=item[8], data=item[9]))
            except Exception as exc:  # noqa: BLE001 - disk full, ...
                self._writer_stopped(exc)
                self.frames_dropped += 1
                continue
            self.frames_written += 1
            self._last_written = ts
            n += 1
            if n % 64 == 0:
                time.sleep(0)          # let the control loop take the GIL

    def _run(self) -> None:
        while not self._stop.wait(self.flush_s):
            try:
                self._take()
                self._write_until(self._newest - self.window_s)
            except Exception as exc:  # noqa: BLE001
                self._incomplete(f"log thread: {type(exc).__name__}: {exc}")

    def stop(self) -> None:
        """Write the rest in order and close the file. Idempotent; never raises."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        self._thread.join(self.stop_timeout)
        if self._thread.is_alive():
            self._incomplete(f"the log thread did not finish within {self.stop_timeout:g} s")
            return
        try:
            self._take()
            self._write_until(math.inf)
        except Exception as exc:  # noqa: BLE001
            self._incomplete(f"final write: {type(exc).__name__}: {exc}")
        try:
            self._writer.stop()
        except Exception as exc:  # noqa: BLE001 - e.g. the disk filled at the last flush
            if not self._writer_failed:
                self._writer_stopped(exc)
