"""``nnctl stability`` subcommands."""
import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from nnctl.main import main
from firmware_py.stability.impedance import simulate, simulated_state

pytestmark = pytest.mark.stability

ACCEPT = ["stability", "impedance", "--m", "1", "--b", "440", "--ke", "80000", "--lam", "0.005"]


def run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_impedance_json_acceptance_example(capsys):
    rc, out, _ = run(ACCEPT + ["--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert set(["taylor_bound", "exact", "inner_loop_ke_max", "rho", "stable"]) <= set(d)
    assert d["taylor_bound"] == 0.6875
    ex = d["exact"]
    assert set(["continuous_impedance", "sampled_impedance"]) <= set(ex)
    assert all(abs(v - 0.6875) > 0.05 for v in ex.values())
    assert ex["continuous_impedance"] == pytest.approx(0.7944225, rel=1e-6)
    assert ex["sampled_impedance"] == 0.0
    assert d["inner_loop_ke_max"] == 0.0          # b lam / m = 2.2 >= 2: no k_e works
    assert d["rho"] is None and d["stable"] is None
    # consistent with the time domain: just inside / outside the continuous-impedance eta*
    es = ex["continuous_impedance"]
    for eta, stable in ((0.97 * es, True), (1.03 * es, False)):
        sim = simulate("continuous_impedance", 1.0, 440.0, 8e4, 0.005, eta, 1000, f_d=0.0,
                       x0=1e-6, omega0=1e-4)
        S = np.linalg.norm(simulated_state(sim, 0.005), axis=1)
        assert (S[-1] < S[-300]) == stable


def test_impedance_eta_verdict_and_exit_code(capsys):
    rc, out, _ = run(ACCEPT + ["--eta", "0.3", "--json"], capsys)
    d = json.loads(out)
    assert rc == 1 and d["stable"] is False and d["rho"] > 1
    assert d["stable_by_realisation"]["continuous_impedance"] is True
    rc, out, _ = run(ACCEPT + ["--eta", "0.3", "--realisation", "continuous_impedance",
                               "--json"], capsys)
    d = json.loads(out)
    assert rc == 0 and d["stable"] is True and d["rho"] < 1
    rc, out, _ = run(["stability", "impedance", "--m", "2", "--b", "440", "--ke", "80000",
                      "--lam", "0.005", "--eta", "0.3"], capsys)
    assert rc == 0 and "verdict (sampled_impedance): STABLE" in out
    assert "Taylor bound" in out and "eta* =" in out


def test_impedance_text_reports_inner_loop_honestly(capsys):
    rc, out, _ = run(ACCEPT, capsys)
    assert rc == 0
    assert "0.6875" in out
    assert "unstable for every ke: b*lam/m = 2.2 >= 2" in out
    assert "m > b*lam/2 = 1.1" in out


@pytest.mark.parametrize("field,value", [("--m", "0"), ("--b", "-3"), ("--ke", "nan"),
                                         ("--lam", "inf"), ("--eta", "abc"), ("--eta", "0")])
def test_impedance_bad_input_exit_2_named(capsys, field, value):
    argv = ["stability", "impedance", "--m", "1", "--b", "440", "--ke", "80000", "--lam", "0.005"]
    if field in argv:
        argv[argv.index(field) + 1] = value
    else:
        argv += [field, value]
    rc, out, err = run(argv, capsys)
    assert rc == 2
    assert field.lstrip("-") + ":" in err and "allowed" in err


def test_nonlinear_impedance_cli(capsys):
    base = ["stability", "nonlinear-impedance", "--k", "500", "--ke", "50000", "--fd", "10"]
    rc, out, _ = run(base + ["--dxe", "0.01", "--json"], capsys)
    d = json.loads(out)
    assert rc == 0 and d["verdict"] == "tracks_fd" and d["ok"] is True
    assert d["bifurcation_dxe"] == pytest.approx(10 / (500 * 5e4 / 50500))
    des, spur = d["equilibria"]
    assert des["stable"] and des["force"] == 10.0
    assert spur["force"] == pytest.approx(4.9505, rel=1e-4) and not spur["stable"]
    rc, out, _ = run(base + ["--dxe", "0.03"], capsys)
    assert rc == 1 and "wrong_force" in out and "14.85" in out
    rc, out, _ = run(base + ["--dxe", "-0.03", "--json"], capsys)
    assert rc == 1 and json.loads(out)["verdict"] == "no_contact"
    rc, out, err = run(base + ["--dxe", "nan"], capsys)
    assert rc == 2 and "dxe:" in err
    rc, out, err = run(["stability", "nonlinear-impedance", "--k", "500", "--ke", "50000",
                        "--fd", "-1", "--dxe", "0.01"], capsys)
    assert rc == 2 and "fd:" in err


@pytest.mark.skipif(shutil.which("nnctl") is None, reason="nnctl not installed")
def test_nnctl_entry_point():
    p = subprocess.run(["nnctl"] + ACCEPT + ["--json"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0
    assert json.loads(p.stdout)["taylor_bound"] == 0.6875
