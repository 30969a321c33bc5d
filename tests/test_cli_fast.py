"""``nnctl --help`` and every ``nnctl X --help`` stay light (issue 18, fast start).

Not a timed test (the suite runs with both cores busy): each help runs in a fresh interpreter
and we check which modules it loaded. numba (0.5 s), scipy (0.4-0.7 s) and matplotlib are what
made the help slow; none of them may be imported to print a help. The static name lists the
parsers use instead of the registries are checked against those registries here.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import pytest

from nnctl.main import SUBCOMMANDS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HEAVY = ("numba", "scipy", "matplotlib", "foxglove", "tqdm", "ray", "pyarrow")

_PROBE = """
import contextlib, io, json, sys
from nnctl.main import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        main({argv!r})
    except SystemExit as exc:
        code = exc.code
    else:
        code = None
loaded = sorted({{m.split(".")[0] for m in sys.modules}})
sys.stderr.write(json.dumps({{"code": code, "out": out.getvalue(), "loaded": loaded}}))
"""


def _probe(argv):
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run([sys.executable, "-c", _PROBE.format(argv=list(argv))], env=env,
                       capture_output=True, text=True, timeout=120)
    return json.loads(p.stderr.strip().splitlines()[-1])


@pytest.mark.parametrize("argv", [["--help"]] + [[name, "--help"] for name in SUBCOMMANDS],
                         ids=lambda a: " ".join(a))
def test_help_imports_nothing_heavy(argv):
    r = _probe(argv)
    assert r["code"] == 0
    assert "usage: nnctl" in r["out"]
    heavy = [m for m in HEAVY if m in r["loaded"]]
    assert heavy == [], f"nnctl {' '.join(argv)} imported {heavy}"
    if argv == ["--help"]:           # the top level imports no subcommand at all
        assert not {"hil", "lab", "numpy"} & set(r["loaded"])
    for name in SUBCOMMANDS:         # each help lists its own subcommand only
        if name != argv[0]:
            continue
        assert name in r["out"]


def test_version_matches_the_package():
    import firmware_py

    r = _probe(["--version"])
    assert r["code"] == 0
    assert r["out"].strip() == f"nnctl {firmware_py.__version__}"
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        assert tomllib.load(f)["project"]["version"] == firmware_py.__version__


def test_static_names_match_the_registries():
    """A scheme, trajectory, preset ... added to a registry must be added to nnctl/names.py."""
    from firmware_py.controllers import CONTROLLERS, GAIN_PRESETS, nlink
    from firmware_py.model.robots import ROBOTS
    from firmware_py.stability.impedance import IMPLEMENTED, REALISATIONS
    from firmware_py.trajectories import TRAJECTORIES
    from hil import emulator_args
    from hil.calibration_campaign import PROCEDURES
    from hil.environment import ALL_SURFACES, PROFILES
    from lab.force_simulation import ENVIRONMENTS, FORCE_CONTROLLERS
    from lab.sweep import ENGINES, PRESETS
    from nnctl import names

    assert names.JOINT_CONTROLLERS == tuple(sorted(CONTROLLERS))
    assert names.FORCE_CONTROLLERS == tuple(sorted(FORCE_CONTROLLERS))
    assert names.TRAJECTORIES == tuple(TRAJECTORIES)
    assert names.ROBOTS == tuple(ROBOTS)
    assert names.N_JOINT == tuple(nlink.NAMES)
    assert names.ENVIRONMENTS == tuple(ENVIRONMENTS)
    assert names.GAIN_PRESETS == tuple(sorted(GAIN_PRESETS))
    assert names.CALIBRATION_PROCEDURES == tuple(PROCEDURES)
    assert names.SWEEP_ENGINES == tuple(ENGINES)
    assert names.SWEEP_PRESETS == {k: v["about"] for k, v in PRESETS.items()}
    assert names.IMPEDANCE_REALISATIONS == tuple(REALISATIONS)
    assert names.IMPEDANCE_IMPLEMENTED == IMPLEMENTED
    from lab.reproduce.conditions import CONDITIONS, DEFAULT

    assert names.REPRODUCE_CONDITIONS == tuple(sorted(CONDITIONS))
    assert names.REPRODUCE_DEFAULT_CONDITIONS == DEFAULT
    assert emulator_args.ALL_SURFACES == tuple(ALL_SURFACES)
    assert emulator_args.PROFILES == tuple(PROFILES)
