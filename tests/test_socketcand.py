"""The socketcand server (several clients, loopback only, token) and the master's strict
socketcand client (drivers.can_bus.SocketcandBus) over real TCP sockets."""
from __future__ import annotations

import collections
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from drivers.can_bus import SocketcandBus, TransportError, open_bus, socketcand_token
from drivers.can_drives import CanDriveSet
from firmware_py.errors import ConfigError
from hil.emulator import Emulator, serve
from hil.socketcand_server import SocketcandServer, _is_loopback

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def served():
    """(server factory); every emulator thread and server stopped afterwards."""
    made = []

    def make(**srv_kwargs):
        srv = SocketcandServer(port=0, **srv_kwargs)
        emu = Emulator()
        emu.warmup()      # as EmulatorThread and the emulator process do: no compile mid-SDO
        stop = threading.Event()
        th = threading.Thread(target=serve, args=(emu,), kwargs={"stop": stop, "socketcand": srv},
                              daemon=True)
        th.start()
        made.append((srv, stop, th))
        return srv, emu

    yield make
    for srv, stop, th in made:
        stop.set()
        th.join(5)
        srv.close()
        assert not th.is_alive()


def _cycles(ds, n, pause=0.0):
    q, qd = np.zeros(3), np.zeros(3)
    for _ in range(n):
        ds.read(q, qd)
        ds.write(np.zeros(3))
        if pause:
            time.sleep(pause)


# -------------------------------------------------------------------------- several clients
def test_can_logger_monitor_attaches_during_traffic(served):
    """`python -m can.logger -i socketcand` (python-can's own client, another process) attaches
    while the master runs cycles: it sees the master's SYNC / RxPDOs and the drives' TPDOs, and
    the emulator's session is not reset by it."""
    srv, emu = served()
    ds = CanDriveSet(interface="socketcand", channel="can0", read_timeout=1.0,
                     heartbeat_timeout=30.0, enable_timeout=30.0, probe_timeout=0.5, bus_kwargs={"host": "127.0.0.1", "port": srv.port})
    mon = None
    try:
        ds.enable()
        sessions = emu.sessions
        mon = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", "can0",
                                "--bus-kwargs", "host=127.0.0.1", f"port={srv.port}"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=dict(os.environ, PYTHONPATH=ROOT))
        t_end = time.monotonic() + 60
        while sum(c.phase == "raw" for c in srv.clients) < 2:
            assert time.monotonic() < t_end and mon.poll() is None, mon.stderr.read()
            _cycles(ds, 1, 0.005)
        time.sleep(srv.hold_s)
        n0 = ds.stats.syncs
        _cycles(ds, 50, 0.002)
        assert ds.stats.syncs - n0 == 50 and ds.stats.tpdo_missing == 0
        time.sleep(1.0)
        mon.send_signal(signal.SIGINT)
        out, err = mon.communicate(timeout=20)
    finally:
        if mon is not None and mon.poll() is None:
            mon.kill()
            mon.communicate()
        ds.close()
    seen = collections.Counter(line.split("ID:")[1].split()[0] for line in out.splitlines()
                               if "ID:" in line)
    for cob in ("080", "181", "182", "183", "201", "202", "203"):
        assert seen[cob] >= 50, (cob, seen, err[-500:])
    assert emu.sessions == sessions                 # the monitor did not start a new session
    st = srv.stats()
    assert st["clients_total"] == 2 and st["sessions"] == 1 and st["frames_dropped"] == 0


def test_clients_see_each_others_frames_not_their_own(served):
    srv, _ = served()
    a = open_bus("socketcand", "can0", port=srv.port)
    b = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0")
    try:
        time.sleep(srv.hold_s + 0.1)
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = []
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end and not any(m.arbitration_id == 0x123 for m in got):
            m = b.recv(0.2)
            if m is not None:
                got.append(m)
        assert any(m.arbitration_id == 0x123 and bytes(m.data) == b"\x01\x02" for m in got)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            m = a.recv(0.1)
            assert m is None or m.arbitration_id != 0x123        # no echo of its own frame
    finally:
        a.shutdown()
        b.shutdown()


def test_server_full_and_port_probes(served):
    srv, _ = served(max_clients=2)
    probe = socket.create_connection(("127.0.0.1", srv.port), timeout=2)   # never opens the bus
    assert probe.recv(100) == b"< hi >"
    a = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0")
    b = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0")  # replaces the probe
    try:
        third = socket.create_connection(("127.0.0.1", srv.port), timeout=2)
        assert b"busy" in third.recv(100)
        third.close()
        assert probe.recv(100) == b""                      # the probe was closed
        assert srv.stats()["refused"] == 1 and srv.stats()["clients_total"] == 3
    finally:
        probe.close()
        a.shutdown()
        b.shutdown()


# --------------------------------------------------------------------------------- access
def test_loopback_only():
    with pytest.raises(ConfigError) as e:
        SocketcandServer(host="0.0.0.0")
    assert e.value.field == "host"
    assert _is_loopback("127.0.0.1") and _is_loopback("::1") and _is_loopback("127.3.4.5")
    assert not _is_loopback("192.168.1.10") and not _is_loopback("0.0.0.0")


def test_token_with_the_stock_client_and_ours(served):
    tok = "s3cret-T0ken"
    srv, _ = served(token=tok)
    with pytest.raises(can.CanError):                      # no token
        can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0")
    with pytest.raises(can.CanError):                      # wrong token
        can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0 wrong-token")
    with pytest.raises(ConfigError):
        open_bus("socketcand", "can0", port=srv.port, token="wrong-token")
    stock = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel=f"can0 {tok}")
    ours = open_bus("socketcand", "can0", port=srv.port, token=tok)
    try:
        assert stock.recv(3.0) is not None                 # the boot-up heartbeats
        ours.send(can.Message(arbitration_id=0x123, data=b"\x07", is_extended_id=False))
        t_end = time.monotonic() + 5
        m = None
        while time.monotonic() < t_end and (m is None or m.arbitration_id != 0x123):
            m = stock.recv(0.2)
        assert m is not None and m.arbitration_id == 0x123
    finally:
        stock.shutdown()
        ours.shutdown()
    assert srv.stats()["refused"] >= 3 and srv.stats()["token"] is True


def test_token_from_file_and_environment(tmp_path, monkeypatch):
    f = tmp_path / "tok"
    f.write_text("abcdefgh12345\n")
    f.chmod(0o644)
    with pytest.raises(ConfigError) as e:
        socketcand_token(str(f))
    assert e.value.field == "token-file" and "chmod 600" in e.value.allowed
    f.chmod(0o600)
    assert socketcand_token(str(f)) == "abcdefgh12345"
    f.write_text("short\n")
    with pytest.raises(ConfigError):
        socketcand_token(str(f))
    monkeypatch.setenv("NNCTL_SOCKETCAND_TOKEN", "from-the-env-1")
    assert socketcand_token() == "from-the-env-1"
    monkeypatch.setenv("NNCTL_SOCKETCAND_TOKEN", "has space in it")
    with pytest.raises(ConfigError):
        socketcand_token()
    monkeypatch.delenv("NNCTL_SOCKETCAND_TOKEN")
    assert socketcand_token() is None


# ------------------------------------------------------- the strict client: transport errors
def _fake_server(chunks, gap=0.05, hold=1.0):
    """A socketcand-like server on loopback: for each connection (up to 2) the handshake, then
    each chunk in its own send."""
    ls = socket.socket()
    ls.bind(("127.0.0.1", 0))
    ls.listen(4)
    port = ls.getsockname()[1]
    done = threading.Event()

    def session(c):
        try:
            c.sendall(b"< hi >")
            c.recv(100)
            c.sendall(b"< ok >")
            c.recv(100)
            c.sendall(b"< ok >")
            time.sleep(0.1)
            for ch in chunks:
                c.sendall(ch)
                time.sleep(gap)
            done.wait(hold)
        except OSError:
            pass
        finally:
            c.close()

    def run():
        try:
            ls.settimeout(10)
            for _ in range(2):              # a second connection: the client's reconnect
                c, _ = ls.accept()
                threading.Thread(target=session, args=(c,), daemon=True).start()
        except OSError:
            pass
        finally:
            ls.close()

    threading.Thread(target=run, daemon=True).start()
    return port, done


def _frame(cid, ts, byte0):
    return b"< frame %03X %.6f %02X00000000000000 >" % (cid, ts, byte0)


def _drain(bus, seconds):
    out, errors = [], []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        try:
            m = bus.recv(0.05)
        except can.CanError as exc:
            errors.append(exc)
            break
        if m is not None:
            out.append((m.arbitration_id, m.timestamp, m.data[0] if m.dlc else None))
    return out, errors


def test_malformed_frame_is_a_counted_error_and_nothing_is_replayed():
    """The issue's attack: `< frame 181 1.0 0 >` inside a window of valid frames. python-can's
    parser re-delivers the frames before it as new ones; ours delivers each valid frame exactly
    once (the ones after it too) and counts one named error."""
    window = _frame(0x181, 1.0, 1) + _frame(0x182, 1.000001, 2) + b"< frame 181 1.0 0 >" + \
        _frame(0x183, 1.000002, 3)
    port, done = _fake_server([window, _frame(0x181, 2.0, 4)])
    bus = SocketcandBus("can0", "127.0.0.1", port)
    seen_errors = []
    bus.on_error = seen_errors.append
    try:
        got, raised = _drain(bus, 1.0)
    finally:
        done.set()
        bus.shutdown()
    assert got == [(0x181, 1.0, 1), (0x182, 1.000001, 2), (0x183, 1.000002, 3), (0x181, 2.0, 4)]
    assert not raised
    assert bus.errors == 1 and "malformed frame" in bus.last_error and "181 1.0 0" in bus.last_error
    assert len(seen_errors) == 1 and isinstance(seen_errors[0], TransportError)
    assert bus.wedged is None


def test_truncated_and_junk_messages_keep_the_valid_frames():
    chunks = [b"< frame 181 1.0000" + _frame(0x182, 1.1, 2),      # cut short by the next one
              b"garbage " + _frame(0x183, 1.2, 3),
              b"< frame 7FF 1.3 >< frame 80 1.3 >< frame 080 1.4  >"]  # empty ok, 2-digit id not
    port, done = _fake_server(chunks)
    bus = SocketcandBus("can0", "127.0.0.1", port)
    try:
        got, raised = _drain(bus, 1.0)
    finally:
        done.set()
        bus.shutdown()
    assert [g[0] for g in got] == [0x182, 0x183, 0x7FF, 0x080] and not raised
    assert bus.errors == 3


def test_a_wedged_parser_stops_the_bus_until_reconnect():
    port, done = _fake_server([b"< frame zz >" * 8, _frame(0x181, 5.0, 9)], hold=3.0)
    bus = SocketcandBus("can0", "127.0.0.1", port, max_consecutive_errors=8)
    try:
        got, raised = _drain(bus, 1.0)
        assert got == [] and len(raised) == 1 and isinstance(raised[0], TransportError)
        assert "8 consecutive transport errors" in bus.wedged
        with pytest.raises(TransportError):
            bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        bus.reconnect()                        # the server takes a second connection
        assert bus.wedged is None and bus.reconnects == 1
    finally:
        done.set()
        bus.shutdown()


def test_drive_set_counts_transport_errors_as_bus_errors():
    port, done = _fake_server([b"< frame 181 1.0 0 >"])
    ds = CanDriveSet(interface="socketcand", channel="can0",
                     bus_kwargs={"host": "127.0.0.1", "port": port})
    try:
        ds._drain()
        t_end = time.monotonic() + 2
        while ds.stats.bus_errors == 0 and time.monotonic() < t_end:
            ds._drain()
            time.sleep(0.01)
        assert ds.stats.bus_errors == 1 and "malformed frame" in ds.last_bus_error
        assert ds.bus.errors == 1
    finally:
        done.set()
        ds._closed = True          # nothing to disable: the fake server has no drives
        ds.bus.shutdown()


def test_a_garbled_line_is_a_bus_error_and_a_closed_connection_the_link_lost():
    """The two named stops of a transport: a garbled line moves Encoder.bus_errors (the
    executive's BUS_ERROR); the server closing the connection is the link lost (stats.link_lost:
    the DriveMonitor's EMULATOR_LOST), not one more bus error."""
    from firmware_py.safety import DriveMonitor, Reason

    port, done = _fake_server([b"< frame 181 1.0 0 >"], hold=0.0)
    ds = CanDriveSet(interface="socketcand", channel="can0",
                     bus_kwargs={"host": "127.0.0.1", "port": port})
    mon = DriveMonitor(ds)
    try:
        t_end = time.monotonic() + 5
        while ds.stats.link_lost == 0 and time.monotonic() < t_end:
            ds._drain()
            time.sleep(0.01)
        assert ds.bus_errors == 1 and "malformed frame" in ds.last_bus_error
        assert ds.stats.link_lost >= 1 and ds.bus.lost == "connection closed by the server"
        assert ds.stats.bus_errors == ds.bus_errors + ds.stats.link_lost
        assert mon.poll() == Reason.EMULATOR_LOST and mon.detail().startswith("link lost")
    finally:
        done.set()
        ds._closed = True          # nothing to disable: the fake server has no drives
        ds.bus.shutdown()


def test_a_garbled_line_inside_a_window_keeps_the_windows_tpdos(served):
    """Fault kind can_garbage against the emulator: one `< frame 181 1.0 0 >` after the first
    TPDO of a SYNC window. That cycle's sample is still complete and fresh (the TPDOs before
    and after the line delivered, none missing, none late), and the drive set counts exactly
    one bus error in that read (Encoder.bus_errors: the executive's BUS_ERROR)."""
    from hil.faults import EmulatorFaults, Fault

    srv, emu = served()
    emu.faults = inj = EmulatorFaults([Fault("can_garbage", 20, 1, {})])
    ds = CanDriveSet(interface="socketcand", channel="can0", read_timeout=1.0,
                     heartbeat_timeout=30.0, enable_timeout=30.0, probe_timeout=0.5,
                     bus_kwargs={"host": "127.0.0.1", "port": srv.port})
    q, qd = np.zeros(3), np.zeros(3)
    try:
        ds.enable()
        st = ds.stats
        seq = ds.read(q, qd)
        ds.write(np.zeros(3))
        t_end = time.monotonic() + 60
        while ds.bus_errors == 0:
            assert time.monotonic() < t_end, inj.report()
            before = (seq, st.tpdo_rx, st.tpdo_missing, st.tpdo_late, st.stale_reads)
            seq = ds.read(q, qd)
            ds.write(np.zeros(3))
        assert inj.injected[0] == 1 and ds.bus_errors == st.bus_errors == ds.bus.errors == 1
        assert "malformed frame" in ds.last_bus_error and "181 1.0 0" in ds.last_bus_error
        assert seq != before[0]                                      # a fresh sample
        assert st.tpdo_rx - before[1] == len(ds._tpdo)               # the whole window
        assert (st.tpdo_missing, st.tpdo_late, st.stale_reads) == before[2:]
        for _ in range(5):                                           # and nothing replayed
            last = (seq, st.tpdo_late, st.stale_reads)
            seq = ds.read(q, qd)
            ds.write(np.zeros(3))
            assert seq != last[0] and (st.tpdo_late, st.stale_reads) == last[1:]
        assert ds.bus_errors == 1 and ds.bus.wedged is None
    finally:
        ds.close()


def test_connection_refused_is_a_named_error_quickly():
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        open_bus("socketcand", "can0", host="127.0.0.1", port=1)
    assert e.value.field == "channel" and time.monotonic() - t0 < 3


def test_nnctl_emulate_token_file(tmp_path):
    """The emulator process with --token-file: python-can's stock client is refused without the
    token and served with it (`-c "can0 TOKEN"`)."""
    import json
    import select

    tok = tmp_path / "token"
    tok.write_text("emulate-token-42\n")
    tok.chmod(0o600)
    p = subprocess.Popen([sys.executable, "-m", "hil.emulator", "--port", "0", "--no-ft",
                          "--token-file", str(tok), "--exit-on-stdin-eof"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env=dict(os.environ, PYTHONPATH=ROOT), start_new_session=True)
    try:
        r, _, _ = select.select([p.stdout], [], [], 120)
        assert r, p.stderr.read()
        port = json.loads(p.stdout.readline())["endpoints"]["socketcand"]["port"]
        with pytest.raises(can.CanError):
            can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port,
                      channel="can0 emulate-token-42")
        try:
            m = bus.recv(5.0)
            assert m is not None and m.arbitration_id in (0x701, 0x702, 0x703)
        finally:
            bus.shutdown()
    finally:
        p.stdin.close()
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        p.stdout.close()
        p.stderr.close()


def test_send_batch_is_one_write_the_stock_client_sees_in_order(served):
    """SocketcandBus.send_batch (a cycle's RPDOs and SYNC in one write): python-can's stock
    socketcand client on the same bus receives every frame, in the order given, with its data."""
    srv, _ = served()
    a = open_bus("socketcand", "can0", port=srv.port)
    b = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="can0")
    try:
        time.sleep(srv.hold_s + 0.1)
        msgs = [can.Message(arbitration_id=0x300 + k, data=bytes([k, 0xA0 + k]),
                            is_extended_id=False) for k in range(4)]
        msgs.append(can.Message(arbitration_id=0x7F0, data=b"", is_extended_id=False))
        n0 = a.frames_tx
        a.send_batch(msgs)
        assert a.frames_tx - n0 == 5
        got = []
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end and len(got) < 5:
            m = b.recv(0.2)
            if m is not None and (0x300 <= m.arbitration_id < 0x304 or m.arbitration_id == 0x7F0):
                got.append(m)
        assert [m.arbitration_id for m in got] == [0x300, 0x301, 0x302, 0x303, 0x7F0]
        assert [bytes(m.data) for m in got] == [bytes([k, 0xA0 + k]) for k in range(4)] + [b""]
    finally:
        a.shutdown()
        b.shutdown()
