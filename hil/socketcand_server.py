"""The emulated CAN bus as a socketcand-compatible server on 127.0.0.1 (raw mode only).

python-can's built-in client connects with ``can.Bus(interface="socketcand", host="127.0.0.1",
port=PORT, channel="can0", tcp_tune=True)``. The text protocol as that client speaks it
(can/interfaces/socketcand/socketcand.py, python-can 4.6)::

    server: < hi >                     on connect
    client: < open can0 >              server: < ok >   (another channel: < error ... >)
    client: < rawmode >                server: < ok >
    client: < send 201 5 6 ff f 0 2a > a frame to the bus (id hex, length hex, bytes hex)
    server: < frame 181 1712345678.123456 40E2010085FF3706 >  a frame from the bus
    client: < echo >                   server: < echo >

Client quirks the server respects: the handshake replies are compared as exact strings of one
``recv`` each, so nothing may follow ``< ok >`` of rawmode until the client has spoken again
(frames are held until its first message, at most ``hold_s``); a frame without data must still
carry the separator before ``>`` (``< frame 080 1.000000  >``) or the client's parser fails;
identifiers of standard frames are exactly three hex digits. One client at a time; a second
connection gets ``< error busy >`` and is closed (unless the first never opened the bus: then
it is replaced, so a port probe does not lock the server). Nagle is off on both ends (TCP_NODELAY).
Never binds anything but the given loopback address; never sends UDP beacons.
"""
from __future__ import annotations

import errno
import socket
import time

from firmware_py.errors import ConfigError

DEFAULT_PORT = 29536


class _Client:
    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.phase = "hi"          # hi -> open -> raw
        self.raw_since = 0.0
        self.released = False      # frames may be sent (handshake surely consumed)


class SocketcandServer:
    name = "socketcand"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, channel: str = "can0",
                 hold_s: float = 0.2, out_limit: int = 1 << 20):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ConfigError("host", host, "a loopback address (127.0.0.1)")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError("port", port, "a TCP port 0..65535 (0: any free port)")
        self.channel = channel
        self.hold_s = hold_s
        self.out_limit = out_limit
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind(("127.0.0.1", port))
        except OSError as exc:
            self.listener.close()
            raise ConfigError("port", port, f"a free TCP port on 127.0.0.1 ({exc.strerror})") from None
        self.listener.listen(2)
        self.listener.setblocking(False)
        self.host, self.port = self.listener.getsockname()
        self.client: _Client | None = None
        self.events: list[str] = []
        self.on_event = None          # or a callable(name), called synchronously
        self.frames_rx = 0
        self.frames_tx = 0
        self.frames_dropped = 0
        self.errors = 0
        self.sessions = 0

    # ------------------------------------------------------------------------------- sockets
    def read_fds(self) -> list:
        fds = [self.listener]
        if self.client:
            fds.append(self.client.sock)
        return fds

    def write_fds(self) -> list:
        c = self.client
        return [c.sock] if c and c.outbuf and (c.released or c.phase != "raw") else []

    def _event(self, name: str) -> None:
        """A session opened / closed: handled at once (frames that follow belong to it)."""
        if self.on_event is not None:
            self.on_event(name)
        else:
            self.events.append(name)

    def take_events(self) -> list[str]:
        ev, self.events = self.events, []
        return ev

    def _accept(self) -> None:
        try:
            sock, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.client is not None and self.client.phase == "hi":
            self._drop_client()          # a client that never opened the bus (a port probe)
        if self.client is not None:
            try:
                sock.sendall(b"< error busy >")
            finally:
                sock.close()
            return
        sock.setblocking(False)
        self.client = _Client(sock)
        self._queue(self.client, "< hi >")
        self._flush(self.client)

    def _drop_client(self) -> None:
        c = self.client
        if c is None:
            return
        try:
            c.sock.close()
        except OSError:
            pass
        was_raw = c.phase == "raw"
        self.client = None
        if was_raw:
            self._event("close")

    def handle_readable(self, sock, sink) -> None:
        if sock is self.listener:
            self._accept()
            return
        c = self.client
        if c is None or sock is not c.sock:
            return
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client()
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
            if self.client is not c:
                return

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
                return
            self.frames_rx += 1
            sink(arb, data, len(parts[1]) > 3)
        elif cmd == "open" and c.phase == "hi":
            if len(parts) < 2 or parts[1] != self.channel:
                self._queue(c, "< error could not open bus >")
                self._flush(c)
                return
            c.phase = "open"
            self._queue(c, "< ok >")
            self._flush(c)
        elif cmd == "rawmode" and c.phase == "open":
            c.phase = "raw"
            c.raw_since = time.monotonic()
            self._queue(c, "< ok >")
            self._flush(c)
            self.sessions += 1
            self._event("open")
        elif cmd == "echo":
            self._queue(c, "< echo >")
            self._flush(c)
        else:
            self.errors += 1
            self._queue(c, "< error unknown command >")

    def poll(self, now_monotonic: float | None = None) -> None:
        c = self.client
        if c and c.phase == "raw" and not c.released:
            if (now_monotonic or time.monotonic()) - c.raw_since >= self.hold_s:
                c.released = True
        if c and c.outbuf and c.released:
            self._flush(c)

    # ----------------------------------------------------------------------------- frames
    def _queue(self, c: _Client, text: str) -> None:
        c.outbuf += text.encode("ascii")

    def _flush(self, c: _Client) -> None:
        if not c.outbuf:
            return
        try:
            n = c.sock.send(c.outbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                return
            self._drop_client()
            return
        del c.outbuf[:n]

    def handle_writable(self, sock) -> None:
        c = self.client
        if c and sock is c.sock:
            self._flush(c)

    def send_frame(self, arb_id: int, data, ts: float | None = None) -> None:
        c = self.client
        if c is None or c.phase != "raw":
            return
        if len(c.outbuf) > self.out_limit:
            self.frames_dropped += 1
            return
        ts = time.time() if ts is None else ts
        secs = int(ts)
        usecs = int((ts - secs) * 1e6)
        c.outbuf += b"< frame %03X %d.%06d %s >" % (arb_id, secs, usecs, bytes(data).hex().upper().encode())
        self.frames_tx += 1
        if c.released:
            self._flush(c)

    def stats(self) -> dict:
        return {"host": self.host, "port": self.port, "channel": self.channel,
                "frames_rx": self.frames_rx, "frames_tx": self.frames_tx,
                "frames_dropped": self.frames_dropped, "errors": self.errors,
                "sessions": self.sessions}

    def close(self) -> None:
        self._drop_client()
        try:
            self.listener.close()
        except OSError:
            pass
