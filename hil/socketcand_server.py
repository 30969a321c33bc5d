"""The emulated CAN bus as a socketcand-compatible server on loopback (raw mode), several
clients at once.

python-can's built-in client connects with ``can.Bus(interface="socketcand", host="127.0.0.1",
port=PORT, channel="can0", tcp_tune=True)``; so does a bus monitor during a HIL run::

    python -m can.logger -i socketcand -c can0 --host 127.0.0.1 --port PORT

(``nnctl hil --json`` prints PORT under ``hil.endpoints.socketcand``.) The master's own client
is drivers.can_bus.SocketcandBus. The text protocol (can/interfaces/socketcand, python-can 4.6)::

    server: < hi >                     on connect
    client: < open can0 >              server: < ok >   (another channel: < error ... >)
    client: < rawmode >                server: < ok >
    client: < send 201 4 f 0 e8 3 >    a frame to the bus (id hex, length hex, bytes hex)
    server: < frame 181 1712345678.123456 40E2010085FF3706 >  a frame from the bus
    client: < echo >                   server: < echo >

**Several clients.** Every client in raw mode sees every frame on the bus: the emulator's, and
those the other clients send (not its own, as SocketCAN without ``recv_own_messages``). The
emulator's session opens when the first client enters raw mode and closes when the last one
leaves, so a monitor that attaches or leaves during a run changes nothing for the master.
Each client has its own output buffer (``out_limit`` bytes): a client that does not read loses
its own frames (counted: ``frames_dropped`` for clients that send, ``monitor_frames_dropped``
for listen-only ones) and never slows the bus down. At most ``max_clients`` at once; a further
connection gets ``< error busy >`` (a client that never opened the bus is replaced first, so
port probes do not fill the server).

**Access.** Binds the given loopback address only and refuses a peer that is not loopback
(defence in depth). With ``token`` set, a client must present it in the open command::

    client: < open can0 TOKEN >        server: < ok >  (wrong / missing: < error ... >, closed)

With python-can's stock client that is the channel string: ``can.Bus(interface="socketcand",
channel="can0 TOKEN", ...)`` or ``python -m can.logger -i socketcand -c "can0 TOKEN" ...``;
drivers.can_bus.SocketcandBus takes ``token=``. Without a token, any local process can open the
bus, and anything on the bus can move the robot (docs/reliability.md, threat model). The token
is compared in constant time; ``nnctl emulate --token-file FILE`` (or the environment variable
``NNCTL_SOCKETCAND_TOKEN``) sets it.

Client quirks the server respects: the stock client compares the handshake replies as exact
strings of one ``recv`` each, so nothing may follow ``< ok >`` of rawmode until the client has
spoken again (frames are held until its first message, at most ``hold_s``); a frame without
data still carries the separator before ``>`` (``< frame 080 1.000000  >``); identifiers of
standard frames are exactly three hex digits. Nagle is off (TCP_NODELAY). Never sends UDP
beacons.
"""
from __future__ import annotations

import errno
import hmac
import ipaddress
import socket
import time

from firmware_py.errors import ConfigError

DEFAULT_PORT = 29536
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


class _Client:
    def __init__(self, sock: socket.socket, peer):
        self.sock = sock
        self.peer = peer
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.phase = "hi"          # hi -> open -> raw
        self.raw_since = 0.0
        self.released = False      # frames may be sent (handshake surely consumed)
        self.sent_frames = 0       # frames this client put on the bus (0: a monitor)
        self.dropped = 0
        self.closing = False       # flush what is queued (an error line), then close


def _is_loopback(addr) -> bool:
    try:
        return ipaddress.ip_address(str(addr).split("%")[0]).is_loopback
    except ValueError:
        return False


class SocketcandServer:
    name = "socketcand"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "can0",
                 hold_s: float = 0.2, out_limit: int = 1 << 20, *, token: str | None = None,
                 max_clients: int = 8):
        if host not in LOOPBACK_HOSTS:
            raise ConfigError("host", host, "a loopback address (127.0.0.1 or ::1)")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError("port", port, "a TCP port 0..65535 (0: any free port)")
        if token is not None and (not token or any(c.isspace() or c in "<>" for c in token)):
            raise ConfigError("token", "(hidden)", "a non-empty token without spaces, '<' or '>'")
        self.channel = channel
        self.hold_s = hold_s
        self.out_limit = out_limit
        self.max_clients = int(max_clients)
        self._token = token.encode() if token else None
        family, addr = (socket.AF_INET6, "::1") if host == "::1" else (socket.AF_INET, "127.0.0.1")
        self.listener = socket.socket(family, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((addr, port))
        except OSError as exc:
            self.listener.close()
            raise ConfigError("port", port, f"a free TCP port on {addr} ({exc.strerror})") from None
        self.listener.listen(8)
        self.listener.setblocking(False)
        self.host, self.port = self.listener.getsockname()[:2]
        self.clients: list[_Client] = []
        self.events: list[str] = []
        self.on_event = None          # or a callable(name), called synchronously
        self.frames_rx = 0
        self.frames_tx = 0
        self.frames_dropped = 0
        self.monitor_frames_dropped = 0
        self.errors = 0
        self.sessions = 0
        self.clients_total = 0
        self.refused = 0              # not loopback, wrong token, server full

    @property
    def client(self) -> _Client | None:
        """The first client in raw mode (compatibility with the one-client server)."""
        return next((c for c in self.clients if c.phase == "raw"), None)

    @property
    def requires_token(self) -> bool:
        return self._token is not None

    # ------------------------------------------------------------------------------- sockets
    def read_fds(self) -> list:
        return [self.listener] + [c.sock for c in self.clients]

    def write_fds(self) -> list:
        return [c.sock for c in self.clients if c.outbuf and (c.released or c.phase != "raw")]

    def _event(self, name: str) -> None:
        """The session opened / closed: handled at once (frames that follow belong to it)."""
        if self.on_event is not None:
            self.on_event(name)
        else:
            self.events.append(name)

    def take_events(self) -> list[str]:
        ev, self.events = self.events, []
        return ev

    def _n_raw(self) -> int:
        return sum(1 for c in self.clients if c.phase == "raw")

    def _accept(self) -> None:
        try:
            sock, peer = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if not _is_loopback(peer[0]):
            self.refused += 1
            sock.close()
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if len(self.clients) >= self.max_clients:
            probe = next((c for c in self.clients if c.phase == "hi"), None)
            if probe is not None:
                self._drop_client(probe)      # a client that never opened the bus (a port probe)
            else:
                self.refused += 1
                try:
                    sock.sendall(b"< error busy >")
                finally:
                    sock.close()
                return
        sock.setblocking(False)
        c = _Client(sock, peer)
        self.clients.append(c)
        self.clients_total += 1
        self._queue(c, "< hi >")
        self._flush(c)

    def _drop_client(self, c: _Client) -> None:
        if c not in self.clients:
            return
        try:
            c.sock.close()
        except OSError:
            pass
        was_raw = c.phase == "raw"
        self.clients.remove(c)
        if was_raw and self._n_raw() == 0:
            self._event("close")

    def _client_of(self, sock) -> _Client | None:
        for c in self.clients:
            if c.sock is sock:
                return c
        return None

    def handle_readable(self, sock, sink) -> None:
        if sock is self.listener:
            self._accept()
            return
        c = self._client_of(sock)
        if c is None:
            return
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client(c)
            return
        if c.closing:
            return
        c.inbuf += data
        buf = c.inbuf
        while True:
            start = buf.find(b"<")
            if start < 0:
                buf.clear()
                break
            end = buf.find(b">", start)
            if end < 0:
                if start:
                    del buf[:start]
                if len(buf) > 4096:
                    buf.clear()
                    self.errors += 1
                break
            msg = bytes(buf[start + 1:end]).decode("ascii", "replace").split()
            del buf[:end + 1]
            self._message(c, msg, sink)
            if c not in self.clients or c.closing:
                return

    def _refuse(self, c: _Client, text: str) -> None:
        """An error line, then the connection closes (once the line is out)."""
        self.refused += 1
        self._queue(c, text)
        c.closing = True
        self._flush(c)

    def _token_ok(self, parts: list[str]) -> bool:
        if self._token is None:
            return True
        given = parts[2].encode() if len(parts) > 2 else b""
        return hmac.compare_digest(self._token, given)

    def _message(self, c: _Client, parts: list[str], sink) -> None:
        if not parts:
            return
        cmd = parts[0]
        if c.phase == "raw" and not c.released:
            c.released = True
        if cmd == "send" and c.phase == "raw":
            try:
                arb = int(parts[1], 16)
                n = int(parts[2], 16)
                data = bytes(int(x, 16) for x in parts[3:3 + n])
                if n > 8 or len(data) != n:
                    raise ValueError
            except (ValueError, IndexError):
                self.errors += 1
                self._queue(c, "< error malformed send >")
                return
            self.frames_rx += 1
            c.sent_frames += 1
            extended = len(parts[1]) > 3
            self._forward(c, arb, data, extended)
            sink(arb, data, extended)
        elif cmd == "open" and c.phase == "hi":
            if len(parts) < 2 or parts[1] != self.channel:
                self._queue(c, "< error could not open bus >")
                self._flush(c)
                return
            if not self._token_ok(parts):
                self._refuse(c, "< error authentication failed >")
                return
            c.phase = "open"
            self._queue(c, "< ok >")
            self._flush(c)
        elif cmd == "rawmode" and c.phase == "open":
            first = self._n_raw() == 0
            c.phase = "raw"
            c.raw_since = time.monotonic()
            self._queue(c, "< ok >")
            self._flush(c)
            if first:
                self.sessions += 1
                self._event("open")
        elif cmd == "echo":
            self._queue(c, "< echo >")
            self._flush(c)
        else:
            self.errors += 1
            self._queue(c, "< error unknown command >")

    def poll(self, now_monotonic: float | None = None) -> None:
        now = now_monotonic or time.monotonic()
        for c in list(self.clients):
            if c.phase == "raw" and not c.released and now - c.raw_since >= self.hold_s:
                c.released = True
            if c.outbuf and (c.released or c.phase != "raw"):
                self._flush(c)

    # ----------------------------------------------------------------------------- frames
    def _queue(self, c: _Client, text: str) -> None:
        c.outbuf += text.encode("ascii")

    def _flush(self, c: _Client) -> None:
        if c.outbuf:
            try:
                n = c.sock.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    return
                self._drop_client(c)
                return
            del c.outbuf[:n]
        if c.closing and not c.outbuf:
            self._drop_client(c)

    def handle_writable(self, sock) -> None:
        c = self._client_of(sock)
        if c is not None:
            self._flush(c)

    @staticmethod
    def _line(arb_id: int, data, ts: float, extended: bool) -> bytes:
        secs = int(ts)
        usecs = int((ts - secs) * 1e6)
        head = b"%08X" % arb_id if extended else b"%03X" % arb_id
        return b"< frame %s %d.%06d %s >" % (head, secs, usecs, bytes(data).hex().upper().encode())

    def _put(self, c: _Client, line: bytes, flush: bool = True) -> None:
        if len(c.outbuf) > self.out_limit:
            c.dropped += 1
            if c.sent_frames:
                self.frames_dropped += 1
            else:
                self.monitor_frames_dropped += 1
            return
        c.outbuf += line
        if flush and c.released:
            self._flush(c)

    def _forward(self, sender: _Client, arb_id: int, data, extended: bool) -> None:
        """A client's frame to every other client (a bus: the others see it)."""
        others = [c for c in self.clients if c is not sender and c.phase == "raw"]
        if others:
            line = self._line(arb_id, data, time.time(), extended)
            for c in others:
                self._put(c, line)

    def send_frame(self, arb_id: int, data, ts: float | None = None) -> None:
        """A frame from the bus (the emulator, another transport) to every client."""
        self.send_frames(((arb_id, data, ts),))

    def send_frames(self, frames) -> None:
        """Frames from the bus, ``[(arb_id, data, ts), ...]`` (a burst: a SYNC's TPDOs), in one
        write per client: one wake-up of the master instead of one per frame."""
        raw = [c for c in self.clients if c.phase == "raw"]
        if not raw or not frames:
            return
        for arb_id, data, ts in frames:
            if arb_id < 0:      # hil.emulator_core.RAW_LINE: a garbled line (fault injection)
                line = bytes(data)
            else:
                line = self._line(arb_id, data, time.time() if ts is None else ts, arb_id > 0x7FF)
                self.frames_tx += 1
            for c in raw:
                self._put(c, line, flush=False)
        for c in raw:
            if c.released:
                self._flush(c)

    def stats(self) -> dict:
        return {"host": self.host, "port": self.port, "channel": self.channel,
                "frames_rx": self.frames_rx, "frames_tx": self.frames_tx,
                "frames_dropped": self.frames_dropped,
                "monitor_frames_dropped": self.monitor_frames_dropped, "errors": self.errors,
                "sessions": self.sessions, "clients_total": self.clients_total,
                "refused": self.refused, "token": self.requires_token}

    def close(self) -> None:
        for c in list(self.clients):
            self._drop_client(c)
        try:
            self.listener.close()
        except OSError:
            pass
