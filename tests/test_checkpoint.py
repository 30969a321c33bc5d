"""Checkpoints: round trip, shape / robot-id checks, no pickle, permissions, and kill -9 of a
writer mid-run (the last checkpoint loads; the previous one was never half-written)."""
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from firmware_py.checkpoint import (Checkpointer, checkpoint_files, load_checkpoint, load_latest,
                                    read_checkpoint, save_checkpoint)
from firmware_py.errors import ConfigError
from firmware_py.nn.network import Network

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def trained(n_in=6, seed=0):
    net = Network(n_in, 6, 3, init="uniform", seed=seed)
    x = np.linspace(-1, 1, n_in)
    out = np.zeros(3)
    for i in range(5):
        net.forward(x + i, out)
        net.update(np.ones(3), 0.01, 0.9)
    return net


def test_round_trip_bit_exact(tmp_path):
    a = trained()
    p = save_checkpoint(tmp_path / "c.npz", a, "r1", cycle=42)
    b = Network(6, 6, 3)
    meta = load_checkpoint(p, b, "r1")
    assert meta["cycle"] == 42 and meta["robot_id"] == "r1"
    sa, sb = a.get_state(), b.get_state()
    for k in sa:
        assert np.array_equal(sa[k], sb[k]), k
    mode = stat.S_IMODE(os.stat(p).st_mode)
    assert not mode & stat.S_IWOTH and not mode & stat.S_IWGRP


def test_refuses_wrong_robot_shape_pickle_truncated(tmp_path):
    p = save_checkpoint(tmp_path / "c.npz", trained(), "r1")
    with pytest.raises(ConfigError) as e:
        load_checkpoint(p, Network(6, 6, 3), "r2")
    assert e.value.field == "checkpoint robot_id"
    with pytest.raises(ConfigError) as e:
        load_checkpoint(p, Network(6, 7, 3), "r1")
    assert "dims" in e.value.field
    # a pickled object array is never loaded
    q = tmp_path / "evil.npz"
    np.savez(q, w=np.array([object()], dtype=object))
    with pytest.raises(ConfigError):
        read_checkpoint(q)
    # truncated file
    t = tmp_path / "t.npz"
    t.write_bytes(open(p, "rb").read()[:100])
    with pytest.raises(ConfigError):
        read_checkpoint(t)
    with pytest.raises(ConfigError):
        read_checkpoint(tmp_path / "missing.npz")


def test_checkpointer_keeps_n_and_falls_back(tmp_path):
    net = trained()
    t = [0.0]
    ck = Checkpointer(tmp_path / "nn.npz", net, "r1", period_s=1.0, keep=2, clock=lambda: t[0])
    assert ck.maybe_save() is None
    for i in range(4):
        t[0] += 1.0
        assert ck.maybe_save(i)
    files = checkpoint_files(tmp_path / "nn.npz")
    assert len(files) == 2 and files[0].endswith(".000003.npz")
    # newest corrupted (e.g. disk error): the previous one loads
    with open(files[0], "r+b") as f:
        f.truncate(50)
    path, meta = load_latest(tmp_path / "nn.npz", Network(6, 6, 3), "r1")
    assert path == files[1] and meta["cycle"] == 2
    ck2 = Checkpointer(tmp_path / "nn.npz", net, "r1")   # numbering continues
    assert ck2.close().endswith(".000004.npz")


WRITER = textwrap.dedent("""
    import sys, numpy as np
    from firmware_py.checkpoint import Checkpointer
    from firmware_py.nn.network import Network
    net = Network(6, 32, 3)
    ck = Checkpointer(sys.argv[1], net, "robot-kill", period_s=1e-9, keep=2)
    x, out, i = np.linspace(-1, 1, 6), np.zeros(3), 0
    net.forward(x, out)
    ck.save(-1)
    print("ready", flush=True)
    while True:
        net.forward(x, out)
        net.update(np.full(3, 1e-3), 0.01, 0.9)
        ck.maybe_save(i)
        i += 1
""")


@pytest.mark.parametrize("delay", [0.15, 0.4, 0.75])
def test_kill_9_mid_run(tmp_path, delay):
    stem = tmp_path / "nn.npz"
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(stem)], stdout=subprocess.PIPE, env=env)
    try:
        assert p.stdout.readline().strip() == b"ready"
        time.sleep(delay)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    files = checkpoint_files(stem)
    assert 1 <= len(files) <= 3      # keep + 1 if killed between the rename and the pruning
    for f in files:            # every checkpoint file is complete (none half-written)
        arrays, meta = read_checkpoint(f)
        assert meta["robot_id"] == "robot-kill"
    path, meta = load_latest(stem, Network(6, 32, 3), "robot-kill")
    assert path == files[0]
    for older in files[1:]:
        assert read_checkpoint(older)[1]["cycle"] < meta["cycle"]
