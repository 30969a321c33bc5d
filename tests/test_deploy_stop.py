"""``nnctl run``'s stop paths, deterministically (issue 16, "Lost data"): the signals are sent by
the run's own steps (os.kill at a chosen point), the drives and the loop are stand-ins, the
config and the checkpoint code are the real ones. Nothing is timed.

tests/test_deploy.py runs the same paths end to end against the emulator (where a loaded
machine decides when the signal lands); here each window is hit on purpose:
  * a second (and third) SIGINT during the clean stop is noted, never skips the checkpoint;
  * a SIGINT while the drives are being enabled, and one during the brake;
  * a SIGINT while the loop winds down (its own finally) is not raised there;
  * a late SIGINT after the run cannot turn its exit code into an interrupt;
  * a checkpoint that cannot be written: the fallback, said so, exit 6; both failing: said so,
    exit 6, no traceback; an incomplete telemetry log: exit 6.
"""
from __future__ import annotations

import os
import signal
from types import SimpleNamespace

import numpy as np
import pytest

from firmware_py.system import deploy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _kill(sig=signal.SIGINT):
    # raise(3) in this (the main) thread; signal.raise_signal runs the Python handler before
    # it returns (os.kill may land in another thread and the handler run some bytecodes later,
    # after the code under test has moved on: under load that escaped into pytest)
    signal.raise_signal(sig)


class Drives:
    node_ids = (1, 2, 3)

    def __init__(self, on_enable=None, on_brake=None, on_write=None):
        self.on_enable, self.on_brake, self.on_write = on_enable, on_brake, on_write
        self.writes, self.enabled, self.braked, self.disabled = [], False, False, False

    def probe(self, attempts=10):
        return [True, True, True]

    def configure(self):              # the SDO start-up: nothing to configure here
        pass

    def read(self, q, qd):
        q[:] = 0.0
        qd[:] = 0.0
        return 1

    def write(self, tau):
        self.writes.append(np.array(tau, dtype=float))
        if self.on_write is not None:
            self.on_write(len(self.writes))

    def enable(self):
        if self.on_enable is not None:
            self.on_enable()
        self.enabled = True

    def brake(self):
        if self.on_brake is not None:
            self.on_brake()
        self.braked = True

    def disable(self):
        self.disabled = True


class Loop:
    """The executive's surface that deploy uses; ``body(self)`` is the loop."""

    def __init__(self, body, epilogue=None):
        self.body, self.epilogue = body, epilogue
        self.k = self.cycles = 0
        self.stopped_reason = None
        self.tau = np.full(3, 10.0)
        self._running = False
        from firmware_py.safety import SafetyLayer
        self.safety = SafetyLayer()      # the real one: limits and peak-torque lines

    def warmup(self):
        pass

    def run(self, n_steps):
        try:
            self._running = True
            self.body(self)
        finally:
            self._running = False
            if self.epilogue is not None:
                self.epilogue(self)
        return self.k


class Telemetry:
    def __init__(self, error=None):
        self.error = error

    def stop_writer(self):
        pass

    def status(self):
        return {"telemetry_complete": self.error is None, "telemetry_error": self.error,
                "paths": ["/tmp/run.csv"], "records": 5}


class Session:
    refused: list = []

    def __init__(self, config=None):
        pass

    def apply(self):
        return {}

    def restore(self):
        pass


@pytest.fixture
def handlers():
    """The SIGINT/SIGTERM handlers are put back after each test, whatever it left. Meanwhile a
    signal that lands outside deploy's own handler fails this test instead of raising
    KeyboardInterrupt into pytest (which would end the whole session)."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def stray(signum, frame):
        raise AssertionError(f"signal {signum} outside nnctl run's handler")
    for s in old:
        signal.signal(s, stray)
    yield
    for s, h in old.items():
        signal.signal(s, h)


@pytest.fixture
def cfg(tmp_path):
    from firmware_py.config import load_config

    text = open(os.path.join(ROOT, "examples", "robot.toml")).read()
    text = text.replace('path = "run.csv"', f'path = "{tmp_path / "run.csv"}"')
    (tmp_path / "ck").mkdir()
    text = text.replace('path = "nn.npz"', f'path = "{tmp_path / "ck" / "nn.npz"}"\n'
                        f'fallback_path = "{tmp_path / "fb.npz"}"')
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return load_config(p)


def _run(monkeypatch, cfg, drives, loop, telemetry=None, hook=None, **kw):
    from firmware_py.nn.network import Network
    from firmware_py.rt import realtime
    from firmware_py.system import builder

    net = Network(6, 6, 3, init="uniform", seed=1)
    system = SimpleNamespace(
        drives=drives, executive=loop, preflight=[], telemetry=telemetry, n_steps=1000,
        recorder=SimpleNamespace(n=0), close=lambda: None,
        setup=SimpleNamespace(table=SimpleNamespace(q=np.zeros((10, 3)), n=10, name="circle"),
                              controller=SimpleNamespace(net=net)))
    monkeypatch.setattr(builder, "build", lambda cfg, clock, n_steps: system)
    monkeypatch.setattr(realtime, "RealtimeSession", Session)
    monkeypatch.setattr(deploy, "RAMP_S", 0.02)
    lines = []

    def out(line):
        lines.append(line)
        if hook is not None:
            hook(line)
    code = deploy.run(cfg, waive_rt=True, out=out, **kw)
    return code, "\n".join(lines), net


def _stop_in_loop(loop):
    loop.k = loop.cycles = 7
    _kill()
    raise AssertionError("the first SIGINT must stop the loop")   # pragma: no cover


def _checkpoint_ok(path, net):
    from firmware_py.checkpoint import read_checkpoint

    state, meta = read_checkpoint(path)
    assert meta["robot_id"] == "puma560-lab1" and meta["cycle"] == 7
    for k, v in net.get_state().items():
        assert np.array_equal(state[k], v), k


def test_two_quick_sigint_still_ramp_brake_and_checkpoint(monkeypatch, cfg, handlers):
    """The 2nd SIGINT lands in the torque ramp, a 3rd as "stopped:" is printed: both noted; the
    ramp, the checkpoint and the brake all happen; exit 0 (stopped on request). Before the fix
    the 2nd one escaped from the stop: "SIGINT before arming", exit 0, no checkpoint."""
    ds = Drives(on_write=lambda n: _kill() if n == 1 else None)
    code, out, net = _run(monkeypatch, cfg, ds, Loop(_stop_in_loop))
    assert code == deploy.EXIT_OK, out
    assert "stopped: SIGINT (requested) after 7 cycles" in out
    assert "before arming" not in out
    assert "note: 1 more signal(s) during the stop were ignored" in out
    assert len(ds.writes) >= 2 and np.all(ds.writes[-1] == 0.0)     # the ramp ran to zero
    assert ds.braked and ds.disabled and "drives braked and disabled" in out
    _checkpoint_ok(cfg.sections["checkpoint"].path, net)


def test_a_signal_at_the_stopped_line_and_in_the_brake_are_noted(monkeypatch, cfg, handlers):
    def hook(line):
        if line.startswith("stopped:") or line.startswith("checkpoint:"):
            _kill(signal.SIGTERM)
    ds = Drives(on_brake=_kill)
    code, out, net = _run(monkeypatch, cfg, ds, Loop(_stop_in_loop), hook=hook)
    assert code == deploy.EXIT_OK, out
    assert "note: 2 more signal(s) during the stop were ignored" in out
    assert ds.braked and ds.disabled and "drives braked and disabled" in out
    _checkpoint_ok(cfg.sections["checkpoint"].path, net)


def test_sigint_while_enabling_then_in_the_brake(monkeypatch, cfg, handlers):
    """Before arming: said so, no cycle ran, the drives are still braked and disabled although
    a second SIGINT lands in the brake (it used to raise KeyboardInterrupt there)."""
    ds = Drives(on_enable=_kill, on_brake=_kill)
    loop = Loop(lambda lp: pytest.fail("the loop must not run"))
    code, out, _ = _run(monkeypatch, cfg, ds, loop)
    assert code == deploy.EXIT_OK
    assert "stopped: SIGINT (requested) before arming: no cycle ran" in out
    assert ds.braked and ds.disabled
    assert not os.path.exists(cfg.sections["checkpoint"].path)


def test_sigint_as_the_loop_winds_down_is_not_raised_there(monkeypatch, cfg, handlers):
    """The loop completed; the signal lands in its own finally (telemetry writer, watchdog,
    real-time restore): those still run, the run is reported as it ended, the torque ramps."""
    after = []

    def body(lp):
        lp.k = lp.cycles = 7

    def epilogue(lp):
        _kill()
        after.append("epilogue finished")       # not skipped by a StopRequested
    ds = Drives()
    code, out, net = _run(monkeypatch, cfg, ds, Loop(body, epilogue))
    assert after == ["epilogue finished"]
    assert code == deploy.EXIT_OK, out
    assert "stopped: completed after 7 cycles" in out
    assert "note: SIGINT arrived as the loop ended" in out
    assert ds.writes and np.all(ds.writes[-1] == 0.0)
    _checkpoint_ok(cfg.sections["checkpoint"].path, net)


def test_a_safe_stop_stays_exit_4_and_a_late_signal_keeps_it(monkeypatch, cfg, handlers):
    """restore_signals=False (nnctl run): a SIGINT after the run returned is ignored, never a
    KeyboardInterrupt (which made the exit code 130, or -2 at interpreter exit)."""
    def body(lp):
        lp.k = lp.cycles = 7
        lp.stopped_reason = "VELOCITY_LIMIT: qd beyond 4"
    code, out, net = _run(monkeypatch, cfg, Drives(), Loop(body), restore_signals=False)
    assert code == deploy.EXIT_SAFE_STOP
    assert "stopped: VELOCITY_LIMIT: qd beyond 4 after 7 cycles" in out
    _kill()                                       # would raise KeyboardInterrupt here
    _kill(signal.SIGTERM)                         # would end the process here
    assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN    # also at interpreter exit
    _checkpoint_ok(cfg.sections["checkpoint"].path, net)


def test_checkpoint_failure_goes_to_the_fallback_exit_6(monkeypatch, cfg, handlers, tmp_path):
    os.rmdir(tmp_path / "ck")                     # the directory is gone at shutdown
    code, out, net = _run(monkeypatch, cfg, Drives(), Loop(_stop_in_loop))
    assert code == deploy.EXIT_DATA, out
    assert f"checkpoint: FAILED at {tmp_path / 'ck' / 'nn.npz'}" in out
    assert f"written to the fallback {tmp_path / 'fb.npz'} instead" in out
    _checkpoint_ok(tmp_path / "fb.npz", net)


@pytest.mark.parametrize("failure", ["no directory", "RuntimeError"])
def test_both_checkpoint_paths_failing_is_said_and_exit_6(monkeypatch, cfg, handlers, tmp_path,
                                                         failure):
    """No traceback: any exception of the write (OSError, ConfigError, anything else) is a
    line saying the weights are lost, and exit 6; the drives are still braked and disabled."""
    if failure == "no directory":
        os.rmdir(tmp_path / "ck")
        (tmp_path / "fb.npz").mkdir()             # the fallback is a directory now
    else:
        from firmware_py import checkpoint

        def broken(*a, **k):
            raise RuntimeError("numpy could not serialise the state")
        monkeypatch.setattr(checkpoint, "save_checkpoint", broken)
    ds = Drives()
    code, out, _ = _run(monkeypatch, cfg, ds, Loop(_stop_in_loop))
    assert code == deploy.EXIT_DATA, out
    assert "the learned weights of this run are lost" in out
    if failure == "RuntimeError":
        assert "RuntimeError: numpy could not serialise the state" in out
    assert ds.braked and ds.disabled


def test_incomplete_telemetry_is_exit_6_and_named(monkeypatch, cfg, handlers):
    def body(lp):
        lp.k = lp.cycles = 7
    code, out, _ = _run(monkeypatch, cfg, Drives(), Loop(body),
                        telemetry=Telemetry("sink /tmp/run.csv failed: No space left on device"))
    assert code == deploy.EXIT_DATA, out
    assert "telemetry: INCOMPLETE (/tmp/run.csv): sink /tmp/run.csv failed: No space left" in out
