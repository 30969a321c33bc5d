"""One wiring path (issue "Firmware that stands alone"): ``nnctl run`` and ``nnctl hil`` build
the running system with the same function, firmware_py.system.builder.build, from the same
deployment TOML; and the robot-PC process loads nothing of the emulated world or the lab."""
import json
import os
import subprocess
import sys

import pytest

from test_deploy import ENV, ROOT, config, emulator_process

DEPLOY = os.path.join(ROOT, "examples", "deploy.toml")


def test_nnctl_run_loads_no_module_of_hil_or_the_lab(tmp_path):
    """A dry run of ``nnctl run`` against an emulator the test started: afterwards sys.modules
    holds no module of ``hil`` or ``lab`` (the robot PC never imports the emulated world)."""
    with emulator_process("--no-ft") as ep:
        cfg = config(tmp_path, ep["socketcand"]["port"])
        code = ("import json, sys\nfrom nnctl.main import main\n"
                f"rc = main(['run', '--config', {str(cfg)!r}, '--dry-run', '--waive-rt'])\n"
                "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('hil', 'lab'))\n"
                "print('MODULES', json.dumps(bad))\nsys.exit(rc)\n")
        p = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True,
                           text=True, timeout=300)
    out = p.stdout + p.stderr
    assert p.returncode == 0, out
    assert "dry run: every check passed" in out
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("MODULES "))
    assert json.loads(line[len("MODULES "):]) == []


@pytest.fixture
def spy(monkeypatch):
    """Every call of the builder, with the config it was given."""
    from firmware_py.system import builder

    calls = []
    real = builder.build

    def build(cfg, **kw):
        calls.append(cfg)
        return real(cfg, **kw)

    monkeypatch.setattr(builder, "build", build)
    return calls


def test_run_and_hil_with_the_same_config_go_through_the_builder(tmp_path, spy, capsys):
    """``nnctl run --config X`` (pointed at an emulator) and ``nnctl hil --config X`` both call
    builder.build with the config of X; the HIL result names the wiring it ran."""
    from nnctl.main import main

    text = open(DEPLOY).read().replace('path = "run.csv"', f'path = "{tmp_path / "run.csv"}"')
    text = text.replace('path = "nn.npz"', f'path = "{tmp_path / "nn.npz"}"')
    with emulator_process("--no-ft") as ep:
        cfg = tmp_path / "deploy.toml"
        cfg.write_text(text.replace("port = 29536", f"port = {ep['socketcand']['port']}"))
        assert main(["run", "--config", str(cfg), "--dry-run", "--waive-rt"]) == 0
    assert len(spy) == 1 and spy[0].source == str(cfg)
    assert main(["hil", "--config", str(cfg), "--cycles", "1", "--json"]) == 0
    assert len(spy) == 2 and spy[1].source.startswith(str(cfg))
    out = capsys.readouterr().out
    r = json.loads(out[out.index("{"):])
    assert r["hil"]["wiring"] == "firmware_py.system.builder.build"
    # the file's settings reached both: controller, rate, limits
    for c in spy:
        assert c.controller.name == "rct1" and c.controller.rate_hz == 200.0
        assert tuple(c.limits.tau_max) == (300.0, 600.0, 300.0)    # the drives: 3x rated
    assert spy[1].drivers_can.port != 29536          # the HIL pointed the bus at its emulator
