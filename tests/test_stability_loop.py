"""The stability gate guards the loop that runs (issue 16 item 7): firmware_py.stability.loop.

Property: over random (m, b, k_e, lambda) in the supported range (and the arm's inertia along the
normal M, the fraction g of it the model knows, the joints' damping c), 0.9 x the gate's bound
converges and 1.1 x diverges in a time-domain simulation of the same loop (RK4 plant, the law and
the TDC step written out: not the loop matrix). Then the full robot simulation at fig-8.11's
setting, and the gates of raic and of the deployment config.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from firmware_py.errors import ConfigError
from firmware_py.stability.impedance import exact_eta_star
from firmware_py.stability.loop import TdcImpedanceLoop, simulate_loop

pytestmark = pytest.mark.stability


def _log_uniform(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(math.exp)


#: the supported range of the gate (docs/stability.md, "The loop that runs")
PARAMS = st.fixed_dictionaries({
    "m": _log_uniform(0.5, 5.0), "b": _log_uniform(50.0, 2000.0),
    "ke": _log_uniform(1e3, 2e5), "T": _log_uniform(5e-4, 5e-3),
    "d": st.integers(1, 3), "M": st.floats(2.0, 30.0), "g": st.floats(0.25, 1.0),
    "c": st.floats(0.0, 100.0)})


def _loop(p):
    return TdcImpedanceLoop(p["m"], p["b"], p["ke"], p["d"] * p["T"], p["T"], p["M"], p["g"],
                            p["c"])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(PARAMS, st.integers(0, 2**16))
def test_gate_bound_against_simulation(p, seed):
    L = _loop(p)
    es = L.eta_star()
    assume(0.0 < es < math.inf)           # inner loop unstable (es = 0): every eta is refused
    for factor, sign in ((0.9, -1.0), (1.1, 1.0)):
        predicted = L.growth(factor * es)
        assert np.sign(predicted) == sign
        # long enough for the slowest mode to show (the length only, not the verdict)
        n = int(min(2_000_000, max(4000, 60.0 / abs(predicted))))
        measured = simulate_loop(L, factor * es, n, seed=seed)
        assert np.sign(measured) == sign, (p, factor, predicted, measured, n)


def test_exact_model_and_rigid_arm_is_the_ideal_sampled_impedance_loop():
    """g = 1 and M -> inf: the TDC realises V exactly (x'' = V held): the analysis of
    firmware_py.stability.impedance ('sampled_impedance') is the limit of this one."""
    ideal = exact_eta_star("sampled_impedance", 1.0, 440.0, 8e4, 1e-3)
    L = TdcImpedanceLoop(1.0, 440.0, 8e4, 1e-3, 1e-3, 1e7, 1.0, 0.0)
    assert L.eta_star() == pytest.approx(ideal, rel=1e-4)


def test_fig_8_11_eta_is_refused_and_its_bound_holds_on_the_full_robot():
    """fig-8.11: eta = 0.3 at 1 ms is inside the ideal bound 0.3428 but outside the bound of the
    loop that runs (0.252: the nominal model knows 0.34 of the arm's inertia along the wall with
    the 10 kg payload); on the full robot simulation 0.9 x that bound settles after the crack
    and 1.1 x grows."""
    from lab.force_simulation import simulate_force

    base = dict(environment="crack", ke=8e4, xe_error=0.03, fd=20.0, task="slide", T=0.001,
                gains=((300, 100, 300), (440, 40, 440)))
    with pytest.raises(ConfigError) as e:
        simulate_force("raic", eta=0.3, ke_estimate=8e4, duration=0.01, **base)
    assert e.value.field == "eta" and "the loop that runs" in e.value.allowed
    ok = simulate_force("raic", eta=0.06, ke_estimate=8e4, duration=0.01, **base)
    v = ok["diagnostics"]["stability"]
    assert v["stable"] and "TDC" in v["reason"]
    from firmware_py.force.tasks import make_task
    from firmware_py.model import nominal, true_robot
    from firmware_py.stability.loop import check_loop_eta

    table, _ = make_task("slide", 0.001, 8.0, 20.0, 0.03, standoff=0.05)
    bound = check_loop_eta(1.0, 440.0, 8e4, 1e-3, 0.06, 1e-3, nominal(), true_robot(), table.x,
                           table.frame[0]).eta_star
    assert 0.24 < bound < 0.26
    runs = {}
    for f in (0.9, 1.1):
        r = simulate_force("raic", eta=f * bound, duration=8.0, keep_log=True, **base)
        lg = r["_log"]
        err = np.abs(lg["fd"] - lg["fe"])
        runs[f] = (float(err[lg["t"] > 7.0].max()), float(err[lg["t"] < 4.5].max()))
    assert runs[0.9][0] < 0.5            # settled after the crack
    assert runs[1.1][1] > 100.0          # grows on the crack, where the bound is tightest


def test_config_refuses_an_eta_the_loop_that_runs_does_not_keep():
    from firmware_py.config import parse_config

    head = '[robot]\nid = "x"\npayload = 10.0\n[controller]\nname = "pd"\n'      # 200 Hz
    ok = head + "[force]\nm = 1.0\nb = 200.0\nke = 10000.0\nlam = 0.005\neta = 0.3\n"
    assert parse_config(ok).force.eta == 0.3
    # ideal sampled loop: eta* = 0.62; with the TDC and the 10 kg arm at 200 Hz: unstable
    bad = ok.replace("ke = 10000.0", "ke = 20000.0")
    with pytest.raises(ConfigError) as e:
        parse_config(bad)
    assert e.value.field == "force.eta" and "inner loop" in e.value.allowed
    assert parse_config(bad + "allow_unstable = true\n").warnings
    with pytest.raises(ConfigError) as e:
        parse_config(ok.replace("lam = 0.005", "lam = 0.0075"))
    assert e.value.field == "force.lam"
