"""The emulated F/T sensor's timing in lockstep (hil/ft_pty.py, the F/T part of hil/emulator.py):
SYNC-driven from the first SYNC of a run to the end of the session, and noise that does not
depend on how many frames were sent while the host was busy."""
from __future__ import annotations

import termios

import numpy as np
import pytest

from drivers import can_protocol as cp
from drivers import cia402
from drivers import ft_protocol as ftp
from hil.emulator import Emulator
from hil.ft_pty import FtSensorPty

NOISE = (0.05,) * 3 + (0.002,) * 3


def _host_at_921600(ft):
    """What the host's pyserial does on open: the tty at the sensor's baud (else garbage)."""
    a = termios.tcgetattr(ft.slave)
    a[4] = a[5] = termios.B921600
    termios.tcsetattr(ft.slave, termios.TCSANOW, a)


class Capture:
    """FtSensorPty.faults stand-in: keeps every frame the sensor sends (decoded)."""

    def __init__(self):
        self.frames = []

    def ft_data(self, data):
        self.frames.append(ftp.decode_frame(bytes(data)))
        return data


@pytest.fixture
def sensors():
    made = []

    def make(**kw):
        ft = FtSensorPty(**kw)
        _host_at_921600(ft)
        ft.faults = Capture()
        made.append(ft)
        return ft

    yield make
    for ft in made:
        ft.close()


def test_sync_sampled_until_the_session_ends(sensors):
    ft = sensors()
    ft.poll(10.0)
    ft.poll(10.002)
    assert len(ft.faults.frames) == 2                      # free-running before the run
    ft.sample(10.003, lockstep=True)
    for i in range(50):                                    # the host takes its time: silence
        ft.poll(10.003 + 0.01 * i)
    fr = ft.faults.frames
    assert len(fr) == 3 and fr[-1].status & ftp.STATUS_SYNC_SAMPLE
    assert not fr[0].status & ftp.STATUS_SYNC_SAMPLE
    assert [f.seq for f in fr] == [1, 2, 3]                # one counter over both modes
    ft.free_run()                                          # new session
    ft.poll(20.0)
    assert len(fr) == 4 and not fr[-1].status & ftp.STATUS_SYNC_SAMPLE


def _tare_then_run(ft, n_free_before):
    """n_free_before free-running frames (wall-clock time), a 20-sample tare, 5 SYNC samples."""
    t = 0.0
    for _ in range(n_free_before):
        t += 0.001
        ft.poll(t)
    ft._apply(ftp.FtCommand(ftp.CommandId.TARE, 20))
    while ft.tare_target:
        t += 0.001
        ft.poll(t)
    for _ in range(7):                                     # more free-running, then the run
        t += 0.001
        ft.poll(t)
    ft.wrench[:] = (1.0, 2.0, -3.0, 0.1, 0.0, 0.0)
    for _ in range(5):
        ft.sample(t, lockstep=True)
    return ft.tare_bias.copy(), [f.counts for f in ft.faults.frames[-5:]]


def test_tare_and_run_noise_do_not_depend_on_wall_clock_frames(sensors):
    kw = dict(noise=NOISE, bias=(0.5, -0.2, 0.1, 0.0, 0.01, 0.0), seed=4)
    bias_a, run_a = _tare_then_run(sensors(**kw), 3)
    bias_b, run_b = _tare_then_run(sensors(**kw), 41)
    assert np.array_equal(bias_a, bias_b) and run_a == run_b
    bias_c, run_c = _tare_then_run(sensors(**{**kw, "seed": 5}), 3)
    assert not np.array_equal(bias_a, bias_c) and run_a != run_c     # the noise is there


# -- the emulator: the run's relative F/T noise from its first SYNC -------------------------------
def _send(emu, t, arb, data=b""):
    emu.on_frame(arb, bytes(data), t)
    return emu.pop_due(t + 1.0)


def _run(extra_setup_syncs):
    """An emulator in contact from the start; ``extra_setup_syncs`` SYNCs before the drives
    are armed (a set-up that took longer), then 5 SYNCs of the run: the F/T frames sent."""
    from firmware_py.model import RobotModel, nominal
    from hil.environment import Environment

    env = Environment("flat", ke=1000.0)                   # wall x = 0.55 m, 10 mm into it
    q0 = RobotModel(nominal()).ik(np.array([0.56, 0.0, 0.5]))
    ft = FtSensorPty(noise=NOISE, seed=2)
    _host_at_921600(ft)
    ft.faults = Capture()
    try:
        emu = Emulator(q0=q0, contact=env, ft=ft, ft_noise_pct=0.05, seed=2)
        t = 0.0
        emu.connect(t)
        b = bytearray(2)
        cp.encode_nmt(b, cp.NmtCommand.START, 0)
        _send(emu, t, 0, b)
        for _ in range(extra_setup_syncs):
            t += 1e-3
            _send(emu, t, cp.SYNC_COB_ID)
        seq = 0
        while not emu.started:
            t += 1e-3
            out = _send(emu, t, cp.SYNC_COB_ID)
            for a, d in out:
                if 0x281 <= a <= 0x283:
                    p = cp.decode_tpdo2(d)
                    cw = cia402.arming_controlword(cia402.decode_statusword(p.statusword))
                    r = bytearray(4)
                    cp.encode_rpdo1(r, 0, cw)
                    t += 1e-4
                    _send(emu, t, cp.rpdo1_cob_id(a - 0x280), r)
            seq += 1
            assert seq < 20
        for _ in range(5):
            t += 1e-3
            _send(emu, t, cp.SYNC_COB_ID)
        return [f.counts for f in ft.faults.frames]
    finally:
        ft.close()


def test_emulator_run_noise_does_not_depend_on_setup_syncs():
    a, b = _run(0), _run(7)
    assert len(a) == 6 and a == b                  # sample 0 and 5 SYNCs: the same bits
    assert len({c[0] for c in a}) == 6             # noisy: every sample differs
