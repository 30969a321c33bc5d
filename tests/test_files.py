"""Bounded inputs and safe outputs (issue 16, items 8 and 9): only regular files are read, with
size caps, never blocking on a FIFO; writes are atomic and never follow a planted link; output
paths are checked before the work; hostile command-line values end in one line and exit 2."""
from __future__ import annotations

import io
import os
import resource
import signal
import subprocess
import sys
import textwrap
import threading
import zipfile

import numpy as np
import pytest

from firmware_py import files
from firmware_py.errors import ConfigError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def fifo(tmp_path):
    p = tmp_path / "pipe.toml"
    os.mkfifo(p)
    return p


def _returns_within(fn, timeout=60.0):
    """Run ``fn`` in a thread; its exception (or result) if it returned in time, else fail:
    a FIFO that blocks the reader would hang here."""
    out = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            out["exc"] = exc
    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "blocked (a FIFO must be refused without blocking)"
    return out


def test_only_regular_files_are_read(tmp_path, fifo):
    out = _returns_within(lambda: files.read_bytes(fifo, "config"))
    assert isinstance(out["exc"], ConfigError) and "FIFO" in out["exc"].allowed
    for p, what in (("/dev/zero", "character device"), (tmp_path, "directory")):
        with pytest.raises(ConfigError) as e:
            files.read_bytes(p, "config")
        assert what in e.value.allowed and e.value.field == "config"
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (files.TEXT_CAP + 1))
    with pytest.raises(ConfigError) as e:
        files.read_text(big, "config")
    assert "at most 1 MiB" in e.value.allowed
    with pytest.raises(ConfigError) as e:
        files.read_text(tmp_path / "missing.toml", "config")
    assert "existing" in e.value.allowed
    ok = tmp_path / "ok.toml"
    ok.write_text("a = 1\n")
    assert files.read_text(ok, "config") == "a = 1\n"


def test_every_loader_refuses_a_fifo_and_dev_zero(tmp_path, fifo):
    from firmware_py import calibration_file as cf
    from firmware_py.checkpoint import read_checkpoint
    from firmware_py.config import load_config
    from firmware_py.telemetry import read_log
    from hil.faults import load_scenario

    loaders = [load_config, cf.load, read_checkpoint, lambda p: load_scenario(p, 0.005),
               read_log]
    for load in loaders:
        for p in (fifo, "/dev/zero"):
            out = _returns_within(lambda: load(p))
            assert isinstance(out.get("exc"), ConfigError), (load, p, out)


def test_output_paths_are_checked_before_the_work(tmp_path, fifo):
    for p, why in ((tmp_path, "directory"), (fifo, "FIFO"), ("/dev/full", "character device"),
                   (tmp_path / "no" / "x.csv", "existing directory")):
        with pytest.raises(ConfigError) as e:
            files.check_output(p, "out")
        assert why in e.value.allowed, e.value
    assert files.check_output(tmp_path / "new.csv", "out").endswith("new.csv")


def test_atomic_write_never_follows_a_planted_symlink(tmp_path, monkeypatch):
    """The temp name is unpredictable (secrets); even if guessed, O_EXCL|O_NOFOLLOW refuses it."""
    from firmware_py import calibration_file as cf

    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    monkeypatch.setattr(files.secrets, "token_hex", lambda n: "guessed")
    target = tmp_path / "calib.toml"
    os.symlink(victim, tmp_path / ".calib.toml.guessed.tmp")
    cal = cf.CalibrationFile(robot_id="r1")
    cal.set("payload", "mass", 1.0, 0.1, "kg")
    with pytest.raises(ConfigError) as e:
        cf.save(cal, target)
    assert e.value.field == "out"
    assert victim.read_text() == "precious\n" and not target.exists()
    monkeypatch.undo()
    cf.save(cal, target)                           # a fresh random name: written
    assert cf.load(target).get("payload", "mass").estimate == 1.0
    assert victim.read_text() == "precious\n"
    assert sorted(os.listdir(tmp_path)) == [".calib.toml.guessed.tmp", "calib.toml", "victim"]


def test_a_full_disk_is_a_named_error_and_leaves_no_temp_file(tmp_path):
    """RLIMIT_FSIZE makes every write past 4 KiB fail (EFBIG), as a full disk would."""
    code = textwrap.dedent(f"""
        import os, resource, signal, sys
        sys.path.insert(0, {ROOT!r})
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
        from firmware_py import files
        from firmware_py.errors import ConfigError
        try:
            files.atomic_write({str(tmp_path / "out.bin")!r}, b"x" * 100000, "out")
        except ConfigError as exc:
            print("ConfigError", exc.field, exc.allowed)
        print(sorted(os.listdir({str(tmp_path)!r})))
        """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "ConfigError out a writable file (File too large)" in p.stdout
    assert p.stdout.strip().endswith("[]")         # no temp file left, no partial target


# -- checkpoints: nothing is decompressed or allocated before it is checked -------------------------
def _npz(members: dict, compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def _npy_header(shape, dtype="<f8") -> bytes:
    from numpy.lib import format as npf

    b = io.BytesIO()
    npf.write_array_header_1_0(b, {"descr": dtype, "fortran_order": False, "shape": shape})
    return b.getvalue()


def test_checkpoint_header_claiming_2_40_floats_is_refused_without_allocating(tmp_path):
    from firmware_py.checkpoint import read_checkpoint

    p = tmp_path / "huge.npz"
    p.write_bytes(_npz({"w.npy": _npy_header((1 << 40,)) + b"\0" * 64}))
    with pytest.raises(ConfigError) as e:
        read_checkpoint(p)
    assert "header" in str(e.value)


def test_zip_bomb_is_refused_before_it_is_decompressed(tmp_path):
    from firmware_py.checkpoint import DATA_CAP, read_checkpoint

    data = _npy_header((DATA_CAP // 8 + 1024,)) + bytes(DATA_CAP + 8192)   # ~256 MiB of zeros
    p = tmp_path / "bomb.npz"
    p.write_bytes(_npz({"w.npy": data}, zipfile.ZIP_DEFLATED))
    del data
    assert os.path.getsize(p) < 1 << 20                    # a small file on disk
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with pytest.raises(ConfigError) as e:
        read_checkpoint(p)
    assert "MiB together" in str(e.value)
    assert resource.getrlimit(resource.RLIMIT_AS) == (soft, hard)


def test_checkpoint_still_round_trips(tmp_path):
    from firmware_py.checkpoint import load_checkpoint, save_checkpoint
    from firmware_py.nn.network import Network

    a = Network(6, 6, 3, init="uniform", seed=1)
    save_checkpoint(tmp_path / "c.npz", a, "r1", cycle=3)
    b = Network(6, 6, 3)
    assert load_checkpoint(tmp_path / "c.npz", b, "r1")["cycle"] == 3
    for k, v in a.get_state().items():
        assert np.array_equal(v, b.get_state()[k]), k


# -- the CLI: every hostile value is one line and exit 2 -----------------------------------------
def _rc(argv, capsys):
    from nnctl.main import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:       # argparse's own usage errors
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _nested(tmp_path, name="nested.toml"):
    p = tmp_path / name
    p.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    return p


def _junk(tmp_path):
    p = tmp_path / "junk.csv"
    p.write_text("not,a,telemetry,log\n1,2\n")
    return p


HOSTILE = [
    ("sweep seeds", lambda t: ["sweep", "--schemes", "pd", "--dry-run", "--out", t / "s.csv",
                               "--seeds", "0..100000000"], "seeds"),
    ("sweep eta grid", lambda t: ["sweep", "--schemes", "rct1", "--dry-run", "--out", t / "s.csv",
                                  "--eta-grid", "1e-6:1e-2:1000000000"], "eta-grid"),
    ("sweep out dir", lambda t: ["sweep", "--schemes", "pd", "--out", t], "out"),
    ("sweep workers", lambda t: ["sweep", "--schemes", "pd", "--dry-run", "--out", t / "s.csv",
                                 "--workers", "100000"], "workers"),
    ("sweep plot dir", lambda t: ["sweep", "--schemes", "pd", "--dry-run", "--out",
                                  t / "s.csv", "--plot", t / "d.png"], "plot"),
    ("hil soak duration", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                                     "--transport", "virtual", "--duration", "1e300"],
     "duration"),
    ("simulate cycles", lambda t: ["simulate", "--controller", "pd", "--trajectory", "circle",
                                   "--cycles", "100000000000"], "cycles"),
    ("simulate T", lambda t: ["simulate", "--controller", "pd", "--trajectory", "circle",
                              "--T", "1e-300"], "T"),
    ("simulate calibration fifo", lambda t: ["simulate", "--controller", "pd", "--trajectory",
                                             "circle", "--calibration", t / "pipe.toml"],
     "calibration"),
    ("simulate calibration /dev/zero", lambda t: ["simulate", "--controller", "pd",
                                                  "--trajectory", "circle", "--calibration",
                                                  "/dev/zero"], "calibration"),
    ("force duration", lambda t: ["simulate", "--controller", "raic", "--duration", "1e300"],
     "duration"),
    ("stability m", lambda t: ["stability", "impedance", "--m", "1e300", "--b", "200", "--ke",
                               "1000", "--lam", "0.001"], "m"),
    ("stability lam", lambda t: ["stability", "impedance", "--m", "1", "--b", "200", "--ke",
                                 "1000", "--lam", "1e-300"], "lam"),
    ("plot junk", lambda t: ["plot", _junk(t)], "log"),
    ("plot fifo", lambda t: ["plot", t / "pipe.toml"], "log"),
    ("plot out dir", lambda t: ["plot", _junk(t), "-o", t / "nodir" / "x"], "out"),
    ("run config fifo", lambda t: ["run", "--config", t / "pipe.toml", "--dry-run"], "config"),
    ("run config nested", lambda t: ["run", "--config", _nested(t), "--dry-run"], "config"),
    ("hil seed", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                            "--transport", "virtual", "--seed=-1"], "seed"),
    ("hil faults nested", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                                     "--faults", _nested(t)], "faults"),
    ("hil faults fifo", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                                   "--faults", t / "pipe.toml"], "faults"),
    ("hil can-log dir", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                                   "--transport", "virtual", "--can-log", t / "d.asc"], "can-log"),
    ("hil remote channel", lambda t: ["hil", "--controller", "pd", "--trajectory", "circle",
                                      "--channel", "10.1.2.3:29536"], "channel"),
    ("calibrate out dir", lambda t: ["calibrate", "encoders", "--out", t], "out"),
    ("calibrate out fifo", lambda t: ["calibrate", "encoders", "--out", t / "pipe.toml"], "out"),
    ("bench duration", lambda t: ["bench", "--only", "loop", "--duration", "inf"], "duration"),
    ("bench steps", lambda t: ["bench", "--only", "controllers", "--steps", "10000000000"],
     "steps"),
    ("bench arm steps", lambda t: ["bench", "--robot", "panda", "--steps", "10000000000"],
     "steps"),
]


@pytest.mark.parametrize("name, argv, field", HOSTILE, ids=[h[0] for h in HOSTILE])
def test_hostile_flags_are_one_line_and_exit_2(name, argv, field, tmp_path, fifo, capsys):
    (tmp_path / "d.asc").mkdir()
    (tmp_path / "d.png").mkdir()
    old = signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(TimeoutError(name)))
    signal.alarm(300)               # a hang fails the test instead of blocking the suite
    try:
        code, err = _rc(argv(tmp_path), capsys)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert code == 2, (name, err)
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert f"error: {field}" in err[0] or f"argument --{field}" in err[0], err


OUTPUT_BEFORE_WORK = [
    ("simulate joint --plot", ["simulate", "--controller", "pd", "--trajectory", "circle",
                               "--plot", "{d}"], "plot"),
    ("simulate force --plot", ["simulate", "--controller", "raic", "--plot", "{d}"], "plot"),
    ("bench --log", ["bench", "--only", "loop", "--no-rt", "--log", "{d}"], "log"),
    ("hil --scenario --plot", ["hil", "--scenario", "fig-8.15", "--plot", "{d}"], "plot"),
    ("calibrate --out", ["calibrate", "encoders", "--out", "{d}"], "out"),
]


@pytest.mark.parametrize("name, argv, field", OUTPUT_BEFORE_WORK,
                         ids=[c[0] for c in OUTPUT_BEFORE_WORK])
def test_an_unwritable_output_is_refused_before_any_work(name, argv, field, tmp_path,
                                                         monkeypatch, capsys):
    """A directory where the output file should go: exit 2 naming the flag, and the work
    (simulation, benchmark loop, HIL scenario, calibration procedure) never starts. These used
    to run to the end first."""
    import hil.calibration_campaign
    import hil.force_hil
    import lab.force_simulation
    import lab.simulate
    import nnctl.bench

    def no_work(*a, **k):
        raise AssertionError(f"{name}: the work started before the output path was checked")
    for mod, attr in ((lab.simulate, "simulate"), (lab.force_simulation, "simulate_force"),
                      (nnctl.bench, "bench_loop"), (hil.force_hil, "run_scenario_hil"),
                      (hil.calibration_campaign, "run")):
        monkeypatch.setattr(mod, attr, no_work)
    d = tmp_path / ("out.png" if field == "plot" else "out.csv" if field == "log"
                    else "out.toml")
    d.mkdir()
    code, err = _rc([a.format(d=d) for a in argv], capsys)
    assert code == 2, (name, err)
    assert len(err) == 1 and f"error: {field}" in err[0] and "directory" in err[0], err
