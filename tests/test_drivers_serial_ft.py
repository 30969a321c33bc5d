"""SerialForceSensor (pyserial) against the emulated F/T sensor on a pty."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers import base, ft_protocol as ftp
from drivers.serial_ft import SerialForceSensor
from firmware_py.errors import ConfigError
from hil.emulator import Emulator, serve
from hil.ft_pty import FtSensorPty


@pytest.fixture
def sensor_rig():
    made = []

    def make(**kw):
        ft = FtSensorPty(**kw)
        emu = Emulator()
        emu.warmup()  # as EmulatorThread and the emulator process do: no compile mid-exchange
        stop = threading.Event()
        th = threading.Thread(target=serve, args=(emu,), kwargs=dict(ft=ft, stop=stop), daemon=True)
        th.start()
        made.append((stop, th, ft))
        return emu, ft

    yield make
    for stop, th, ft in made:
        stop.set()
        th.join(2)
        ft.close()
        assert not th.is_alive()


def _wait_frames(s, n, timeout=2.0):
    w = np.zeros(6)
    t_end = time.monotonic() + timeout
    start = s.frames
    while s.frames - start < n and time.monotonic() < t_end:
        s.read(w)
        time.sleep(0.002)
    return w


def test_stream_read_is_nonblocking_and_scaled(sensor_rig):
    emu, ft = sensor_rig(rate_hz=1000, baud=921_600)
    emu.wrench[:] = (1.5, -2.0, 9.81, 0.1, -0.2, 0.05)
    s = SerialForceSensor(ft.path, baud=921_600, rate_hz=1000)
    try:
        w = _wait_frames(s, 20)
        assert np.allclose(w, emu.wrench, atol=1e-6)
        t0 = time.perf_counter()
        for _ in range(100):
            seq = s.read(w)
        assert (time.perf_counter() - t0) / 100 < 1e-3          # no waiting in read()
        assert seq == s.latest.seq and s.parser.crc_errors == 0   # the sensor's own counter
    finally:
        s.close()


def test_tare_removes_the_bias(sensor_rig):
    emu, ft = sensor_rig(bias=(2.0, -1.0, 0.5, 0.05, 0.0, -0.02), noise=(0.01,) * 3 + (0.001,) * 3)
    s = SerialForceSensor(ft.path)
    try:
        w = _wait_frames(s, 20)
        assert abs(w[0] - 2.0) < 0.1
        s.tare(100)
        assert s.status & ftp.STATUS_TARE_ACTIVE
        acc = []
        for _ in range(50):
            acc.append(_wait_frames(s, 1).copy())
        assert np.allclose(np.mean(acc, axis=0), 0.0, atol=0.01)
        s.clear_tare()
        w = _wait_frames(s, 20)
        assert abs(w[0] - 2.0) < 0.1
    finally:
        s.close()


def test_rate_change_and_rejection(sensor_rig):
    emu, ft = sensor_rig(rate_hz=1000, baud=921_600)
    s = SerialForceSensor(ft.path)
    try:
        s.set_rate(200)
        time.sleep(0.1)
        assert ft.rate_hz == 200
        n0 = s.frames
        _wait_frames(s, 0)
        time.sleep(0.25)
        s.read(np.zeros(6))
        assert 25 <= s.frames - n0 <= 80
        with pytest.raises(ConfigError) as e:
            s.set_rate(5000)                       # beyond what 921600 baud carries
        assert e.value.field == "rate_hz"
        # the sensor itself also refuses (status bit 6) what the host check would not catch
        s._command(ftp.CommandId.SET_RATE, 4000)
        _wait_frames(s, 5)
        assert s.status & ftp.STATUS_COMMAND_ERROR and ft.rate_hz == 200
    finally:
        s.close()


def test_set_baud_reopens_at_new_speed(sensor_rig):
    emu, ft = sensor_rig(rate_hz=500, baud=921_600)
    s = SerialForceSensor(ft.path, baud=921_600, rate_hz=500)
    try:
        s.set_baud(460_800)
        assert ft.baud == 460_800
        n = s.frames
        _wait_frames(s, 10)
        assert s.frames - n >= 10
    finally:
        s.close()


def test_wrong_baud_is_a_named_error(sensor_rig):
    emu, ft = sensor_rig(baud=921_600)
    with pytest.raises(ConfigError) as e:
        SerialForceSensor(ft.path, baud=115_200, rate_hz=100, open_timeout=0.3)
    assert e.value.field == "baud"
    with pytest.raises(ConfigError) as e:
        SerialForceSensor(ft.path, baud=12345)
    assert e.value.field == "baud"
    with pytest.raises(ConfigError) as e:
        SerialForceSensor(ft.path, baud=115_200, rate_hz=1000)   # 371 Hz max at 115200
    assert e.value.field == "rate_hz"


def test_missing_tty_is_a_named_error():
    with pytest.raises(ConfigError) as e:
        SerialForceSensor("/dev/ttyNOPE0")
    assert e.value.field == "port"
    with pytest.raises(ConfigError):
        base.create("force_sensor", "serial", port="/dev/ttyNOPE0")


def test_resynchronises_on_a_corrupted_stream(sensor_rig):
    emu, ft = sensor_rig(rate_hz=2000, baud=921_600, corrupt_probability=0.2, seed=5)
    emu.wrench[:] = (3.0, 0, 0, 0, 0, 0)
    s = SerialForceSensor(ft.path, rate_hz=2000)
    try:
        w = _wait_frames(s, 300, timeout=3.0)
        assert s.frames >= 300 and s.parser.crc_errors > 20
        assert s.parser.frames_missed > 0
        assert w[0] == pytest.approx(3.0)                   # only CRC-valid frames reach read()
    finally:
        s.close()


def test_sequence_is_the_sensors_frame_counter_so_a_repeated_frame_looks_stale():
    """read() reports the frame's own 16-bit sequence: a sensor re-sending one frame (frozen)
    gives an unchanged sequence, which the safety layer's FORCE_STALE check sees."""
    import serial

    port = serial.serial_for_url("loop://", timeout=0)
    s = SerialForceSensor("loop://", start=False, serial_factory=lambda *a, **k: port)
    w = np.zeros(6)
    assert s.read(w) == -1                                   # nothing yet
    port.write(ftp.frame_bytes(41, (1, 2, 3, 4, 5, 6)))
    assert s.read(w) == 41
    frame = ftp.frame_bytes(42, (7, 8, 9, 1, 2, 3))
    port.write(frame)
    assert s.read(w) == 42
    port.write(frame)                                        # the same frame again
    assert s.read(w) == 42 and s.frames == 3                 # received, but not new
    port.write(ftp.frame_bytes(0xFFFF, (0,) * 6) + ftp.frame_bytes(0, (0,) * 6))
    assert s.read(w) == 0                                    # wraps like the sensor's counter


def _loop_sensor(read_timeout=0.05):
    import serial

    port = serial.serial_for_url("loop://", timeout=0)
    s = SerialForceSensor("loop://", start=False, serial_factory=lambda *a, **k: port,
                          read_timeout=read_timeout)
    return port, s


def _sync_frame(seq, newton):
    return ftp.frame_bytes(seq, (round(newton * 1e6),) * 6, ftp.STATUS_SYNC_SAMPLE)


def test_follow_sync_reads_the_frame_of_the_encoders_sync():
    """Lockstep: the frame sampled at the SYNC the master counts now (seq0 + SYNCs since the
    first read), never an earlier one that arrives late; a missing frame is a stale read
    (counted, bounded wait), a repeated one is stale at once; lost / extra SYNCs re-anchor."""
    port, s = _loop_sensor(0.05)
    w = np.zeros(6)
    port.write(ftp.frame_bytes(9, (0,) * 6))               # free-running, dropped by the arming
    syncs = [100]
    s.follow_sync(lambda: syncs[0])
    assert s.frames == 1
    port.write(ftp.frame_bytes(10, (0,) * 6) + _sync_frame(11, 1.0))   # run starts at seq 11
    assert s.read(w) == 11 and w[0] == 1.0
    port.write(_sync_frame(12, 2.0))                       # already the next SYNC's frame...
    assert s.read(w) == 11 and w[0] == 1.0                 # ...but no SYNC since: same sample
    syncs[0] = 101
    assert s.read(w) == 12 and w[0] == 2.0
    syncs[0] = 102                                         # its frame does not come
    t0 = time.monotonic()
    assert s.read(w) == 12 and w[0] == 2.0                 # stale: the last sample, bounded
    assert 0.04 < time.monotonic() - t0 < 0.5 and s.stale_reads == 1
    syncs[0] = 103
    port.write(_sync_frame(13, 3.0) + _sync_frame(14, 4.0))    # 102's (late), then 103's
    assert s.read(w) == 14 and w[0] == 4.0 and s.late_frames == 1
    syncs[0] = 104
    port.write(_sync_frame(14, 4.0))                       # a frozen sensor re-sends its frame
    t0 = time.monotonic()
    assert s.read(w) == 14 and time.monotonic() - t0 < 0.03 and s.stale_reads == 2
    syncs[0] = 105
    port.write(_sync_frame(16, 6.0))                       # the counter ran on meanwhile
    assert s.read(w) == 16 and s.resyncs == 0
    # the sensor missed two SYNCs: its frames are 2 behind; three reads in a row see only
    # older frames, then the newest is taken as this SYNC's (re-anchored)
    for i, n in enumerate((108, 109, 110)):
        syncs[0] = n
        port.write(_sync_frame(17 + i, 7.0 + i))
        got = s.read(w)
    assert got == 19 and w[0] == 9.0 and s.resyncs == 1 and s.stale_reads == 4
    syncs[0] = 111
    port.write(_sync_frame(20, 10.0))
    assert s.read(w) == 20 and s.resyncs == 1
    syncs[0] = 112                                         # the master counted a SYNC short
    port.write(_sync_frame(22, 12.0))
    assert s.read(w) == 22 and s.resyncs == 2
    st = s.stats()
    assert st["follows_sync"] and st["stale_reads"] == 4 and st["late_frames"] == 4
    s.close()


def test_follow_sync_first_frame_late_or_after_lost_frames():
    # the run's first frame arrives only with the second SYNC's: it is SYNC 50's (it follows
    # the last free-running frame), so 51's is the next one
    port, s = _loop_sensor(0.02)
    w = np.zeros(6)
    syncs = [50]
    s.follow_sync(lambda: syncs[0])
    port.write(ftp.frame_bytes(6, (0,) * 6))
    assert s.read(w) == -1 and s.stale_reads == 1          # nothing for SYNC 50 yet
    syncs[0] = 51
    port.write(_sync_frame(7, 1.0) + _sync_frame(8, 2.0))
    assert s.read(w) == 8 and w[0] == 2.0 and s.late_frames == 1
    # after a gap (the first frames lost) the first one seen is taken as the present SYNC's
    port, s = _loop_sensor(0.02)
    s.follow_sync(lambda: syncs[0])
    syncs[0] = 50
    port.write(ftp.frame_bytes(6, (0,) * 6))
    assert s.read(w) == -1
    syncs[0] = 51
    port.write(_sync_frame(9, 3.0))
    assert s.read(w) == 9 and w[0] == 3.0
    syncs[0] = 52
    port.write(_sync_frame(10, 4.0))
    assert s.read(w) == 10 and s.late_frames == 0 and s.resyncs == 0
