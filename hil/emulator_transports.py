"""The emulator behind its transports: python-can's in-process ``virtual`` bus, a socketcand
server on 127.0.0.1 (:mod:`hil.socketcand_server`), an SLCAN adapter on a pty
(:mod:`hil.slcan_pty`) and the serial F/T sensor on a pty (:mod:`hil.ft_pty`).

:func:`serve` runs an :class:`hil.emulator_core.Emulator` until stopped; every frame goes out
with the emulator's bus timestamp (socketcand's ``< frame ID SECS.USECS ... >``, the virtual
bus with ``preserve_timestamps``), which the master's freshness window reads. SLCAN has no
timestamp in its frames: the client stamps them on arrival.
"""
from __future__ import annotations

import os
import select
import threading
import time


#: a burst due within this many seconds is waited for by polling, not by a select() timeout
#: (waking from one takes 50-100 us on a virtual machine: a tenth of a 1 kHz cycle). Costs at
#: most this much CPU per burst; only real time with bus timing has future releases.
RELEASE_SPIN_S = 150e-6


class VirtualPort:
    """The emulator on python-can's in-process ``virtual`` bus (a thread of the test process)."""

    name = "virtual"

    def __init__(self, channel: str):
        import can

        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False,
                           preserve_timestamps=True)
        self._can = can
        self.frames_rx = 0
        self.frames_tx = 0

    def recv(self, timeout: float):
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        self.frames_rx += 1
        return msg

    def send_frame(self, arb_id: int, data, ts=None) -> None:
        if arb_id < 0:          # a raw socketcand line (RAW_LINE): no such thing on this bus
            return
        msg = self._can.Message(arbitration_id=arb_id, data=data, is_extended_id=False)
        msg.timestamp = ts if ts is not None else time.time()
        self.bus.send(msg)
        self.frames_tx += 1

    def stats(self) -> dict:
        return {"channel": str(self.channel), "frames_rx": self.frames_rx, "frames_tx": self.frames_tx}

    def close(self) -> None:
        self.bus.shutdown()


def serve(emu, *, socketcand=None, slcan=None, virtual: VirtualPort | None = None,
          ft=None, stop: threading.Event | None = None, exit_on_disconnect: bool = False,
          watch_fd: int | None = None, busy_poll: bool = False) -> str:
    """Run the emulator behind its transports until ``stop`` is set (or a disconnect/EOF).

    Returns the reason it stopped. ``watch_fd``: stop when this fd reaches EOF (the parent's
    pipe: the emulator never outlives the process that started it). ``busy_poll``: poll the
    fds without sleeping while a master is connected (waking a halted virtual CPU from select()
    can take milliseconds; costs a whole CPU, and starves everything else under SCHED_FIFO).
    """
    stop = stop or threading.Event()
    clock = emu.time_fn
    can_ports = [p for p in (socketcand, slcan, virtual) if p is not None]
    if virtual is not None:
        emu.connect(clock())

    def sink_from(port):
        def sink(arb_id, data, extended=False):
            now = clock()
            emu.on_frame(arb_id, data, now, extended)
            for other in can_ports:      # a bus: the other attachments see the frame too
                if other is not port and other is not virtual:
                    other.send_frame(arb_id, data)
        return sink

    sinks = {id(p): sink_from(p) for p in can_ports}

    why = {"reason": None}

    def on_event(name):
        if name == "open":
            emu.connect(clock())
        elif name == "close":
            emu.disconnect(clock())
            if exit_on_disconnect:
                why["reason"] = why["reason"] or "disconnected"
                stop.set()

    for port in (socketcand, slcan):
        if port is not None:
            port.on_event = on_event
            for ev in port.take_events():
                on_event(ev)
    def send_due(now):
        due = emu.pop_due(now, stamps=True)
        if due:
            for p in can_ports:
                _send_burst(p, due)

    while not stop.is_set():
        now = clock()
        send_due(now)             # first: a SYNC's TPDOs go out before any other work
        t_next = emu.poll(now)
        if ft is not None:
            ft.wrench[:] = emu.wrench
            t_next = min(t_next, ft.poll(now))
        send_due(now)
        rel = emu.next_release()
        if rel is not None:
            t_next = min(t_next, rel)
        if socketcand is not None:
            socketcand.poll()
        if stop.is_set():
            break
        now = clock()
        timeout = max(0.0, min(0.05, t_next - now))
        if emu.connected and (busy_poll or (rel is not None and rel - now < RELEASE_SPIN_S)):
            timeout = 0.0       # a burst is due within RELEASE_SPIN_S: spin, a timer wakes late
        rlist, wlist = [], []
        if socketcand is not None:
            rlist += socketcand.read_fds()
            wlist += socketcand.write_fds()
        for dev in (slcan, ft):
            if dev is not None:
                rlist.append(dev.fileno())
                if dev.wants_write:
                    wlist.append(dev.fileno())
        if watch_fd is not None:
            rlist.append(watch_fd)
        if virtual is not None:
            if rlist or wlist:
                r, w, _ = select.select(rlist, wlist, [], 0)
                _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop)
                timeout = min(timeout, 0.002)
            msg = virtual.recv(timeout)
            while msg is not None:
                emu.on_frame(msg.arbitration_id, msg.data, clock(), msg.is_extended_id)
                for a, d, ts in emu.pop_due(clock(), stamps=True):
                    virtual.send_frame(a, d, ts)
                msg = virtual.recv(0.0)
            continue
        try:
            r, w, _ = select.select(rlist, wlist, [], timeout)
        except InterruptedError:
            continue
        if _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop):
            why["reason"] = why["reason"] or "parent gone"
    return why["reason"] or "stopped"


def _send_burst(port, due) -> None:
    many = getattr(port, "send_frames", None)
    if many is not None:
        many(due)
        return
    for a, d, ts in due:
        port.send_frame(a, d, ts)


def _dispatch_fds(r, w, socketcand, slcan, ft, sinks, watch_fd, stop) -> bool:
    for fd in r:
        if watch_fd is not None and fd == watch_fd:
            try:
                data = os.read(watch_fd, 4096)
            except OSError:
                data = b""
            if not data:
                stop.set()
                return True
        elif socketcand is not None and fd in socketcand.read_fds():
            socketcand.handle_readable(fd, sinks[id(socketcand)])
        elif slcan is not None and fd == slcan.fileno():
            slcan.handle_read(sinks[id(slcan)])
        elif ft is not None and fd == ft.fileno():
            ft.handle_read()
    for fd in w:
        if socketcand is not None and fd in socketcand.write_fds():
            socketcand.handle_writable(fd)
        elif slcan is not None and fd == slcan.fileno():
            slcan.handle_write()
        elif ft is not None and fd == ft.fileno():
            ft.handle_write()
    return False


class EmulatorThread:
    """The emulator on the ``virtual`` bus in a background thread (tests, ``--transport virtual``)."""

    def __init__(self, emu, channel: str, ft=None):
        self.emu = emu
        self.port = VirtualPort(channel)
        self.ft = ft
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, name="hil-emulator", daemon=True)
        self.error: BaseException | None = None

    def _run(self):
        try:
            serve(self.emu, virtual=self.port, ft=self.ft, stop=self.stop_event)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller
            self.error = exc

    def start(self) -> "EmulatorThread":
        self.emu.warmup()
        self.thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)
        self.port.close()
        if self.ft is not None:
            self.ft.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
