"""Cartesian-space control (Ch. 6): tables, computed torque, NN schemes, singularity guard."""
import numpy as np
import pytest

from firmware_py.cartesian import CartesianTable, circle_table
from firmware_py.cartesian.schemes import CartesianScheme
from firmware_py.cartesian.table import make_table
from firmware_py.controllers.base import Gains, Measurement, Reference
from firmware_py.errors import ConfigError
from firmware_py.model import RobotModel, nominal
from lab.force_simulation import simulate_cartesian


def test_circle_table_is_consistent_with_the_kinematics():
    t = circle_table(0.005)
    assert isinstance(t, CartesianTable) and t.n == 800
    m = RobotModel(nominal())
    for k in (0, 200, 555):
        assert m.fk(t.q[k]) == pytest.approx(t.x[k], abs=1e-9)
        assert m.jacobian(t.q[k]) @ t.qd[k] == pytest.approx(t.xd[k], abs=1e-9)
    assert t.row(4.0) == 0 and t.row(0.005) == 1     # periodic


def test_cartesian_computed_torque_is_nearly_exact_on_the_nominal_plant():
    # what remains is the sampling of J^-1 (V - Jdot qdot) at the sample instant (~2e-6 m^2)
    r = simulate_cartesian("none", cycles=2, uncertainty=False)
    assert r["cycles"][1]["E_p"] < 1e-5
    lit = simulate_cartesian("none", cycles=2, uncertainty=False, ct_eval="sample")
    assert lit["cycles"][1]["E_p"] > 5 * r["cycles"][1]["E_p"]


def test_scheme_4_compensates_the_payload_and_friction():
    unc = simulate_cartesian("none", cycles=2)["cycles"][1]["E_p"]
    s4 = simulate_cartesian("s4", cycles=2, eta=1e-4)["cycles"][1]
    assert unc > 1.0
    assert s4["E_p"] < 1e-3 * unc
    assert abs(s4["phi_max"]) < 1.0      # metres: a small reference correction


@pytest.mark.parametrize("scheme,eta", [("s1", 0.01), ("s2", 0.05), ("s3", 0.01),
                                        ("fel", 0.0008)])
def test_every_scheme_learns(scheme, eta):
    gains = (1e4, 500.0) if scheme == "fel" else None
    base = simulate_cartesian("none", cycles=2, gains=gains)["cycles"][1]["E_p"]
    r = simulate_cartesian(scheme, cycles=2, eta=eta, gains=gains)
    assert "safe_stop" not in r
    assert r["cycles"][1]["E_p"] < base


def _through_singularity(T=0.005, n=200):
    """A straight line that runs the arm out to full stretch (q3 = 0) and back."""
    m = RobotModel(nominal())
    s = np.linspace(0.0, 1.0, n)
    a, b = np.array([0.45, 0.0, 0.80]), np.array([0.86, 0.0, 0.70])
    x = a + np.outer(0.5 - 0.5 * np.cos(2 * np.pi * s), b - a)
    xd = np.gradient(x, T, axis=0)
    xdd = np.gradient(xd, T, axis=0)
    # the table's IK refuses the unreachable part, so build it on the reachable half and
    # command the stretched point through ref.x directly
    tab = make_table("line", T, x[:20], xd[:20], xdd[:20], model=m)
    return tab, x, xd, xdd


@pytest.mark.parametrize("policy", ["damp", "hold"])
def test_singularity_guard_keeps_the_torque_finite(policy):
    m = RobotModel(nominal())
    tab, *_ = _through_singularity()
    c = CartesianScheme(m, Gains.of(100.0, 20.0), 0.005, task=tab, scheme="none",
                        singular=policy)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    meas.q[:] = (0.0, 0.3, 0.0)          # stretched: J singular
    meas.qd[:] = (0.0, 0.1, -0.1)
    c.reset(meas, ref)
    c.task = None                        # drive ref.x by hand
    ref.x[:] = (0.9, 0.0, 0.9)
    c.update(0.0, 0.005, meas, ref, tau)
    assert np.all(np.isfinite(tau))
    assert c.singular_events == 1
    assert np.abs(tau).max() < 1e3


def test_singularity_refuse_policy_rejects_a_table_near_a_singularity():
    m = RobotModel(nominal())
    T = 0.005
    x = np.tile([0.85, 0.0, 0.60], (10, 1))     # 0.855 m from the shoulder: nearly stretched
    tab = make_table("edge", T, x, np.zeros((10, 3)), np.zeros((10, 3)), model=m)
    with pytest.raises(ConfigError) as e:
        CartesianScheme(m, Gains.of(100.0, 20.0), T, task=tab, scheme="none", singular="refuse",
                        sigma0=0.2)
    assert e.value.field == "task"


def test_unreachable_cartesian_path_is_a_named_error():
    with pytest.raises(ConfigError):
        make_table("far", 0.005, np.tile([1.2, 0.0, 0.6], (4, 1)), np.zeros((4, 3)),
                   np.zeros((4, 3)))


def test_bad_scheme_options():
    tab = circle_table(0.005)
    m = RobotModel(nominal())
    for kw in ({"scheme": "s9"}, {"filter": 4}, {"singular": "panic"}, {"inner": "x"}):
        with pytest.raises(ConfigError):
            CartesianScheme(m, Gains.of(100.0, 20.0), 0.005, task=tab, **kw)


# -- issue 17: readings and conditions of the Ch. 6 tables --------------------------------------
def test_pd_scheme_is_the_network_free_cartesian_pd_not_computed_torque():
    g = (100.0, 20.0)
    pd = simulate_cartesian("pd", cycles=1, gains=g)
    fel0 = simulate_cartesian("fel", cycles=1, gains=g, eta=0.0)     # w(0) = 0: Phi stays 0
    ct = simulate_cartesian("none", cycles=1, gains=g)
    assert pd["cycles"][0]["E_p"] == pytest.approx(fel0["cycles"][0]["E_p"], rel=1e-9)
    # without the model K_P = 100 N/m cannot hold the arm up; computed torque nearly can
    assert pd["cycles"][0]["E_p"] > 10 * ct["cycles"][0]["E_p"]
    assert "eta" not in pd["diagnostics"]


def test_scheme_4_error_gain_readings():
    m, table = RobotModel(nominal()), circle_table(0.005)
    g = Gains.of(100.0, 20.0)
    for f, exact in ((1, 100.0), (2, 100.0 + 20.0 / 0.005), (3, 100.0 + 4000.0 + 40000.0)):
        c = CartesianScheme(m, g, 0.005, task=table, scheme="s4", filter=f, grad="exact")
        assert c.grad_gain == pytest.approx([exact] * 3)
        c = CartesianScheme(m, g, 0.005, task=table, scheme="s4", filter=f)
        assert c.grad_gain == pytest.approx([100.0] * 3)      # (6.23): K_P for every filter
    with pytest.raises(ConfigError) as e:
        CartesianScheme(m, g, 0.005, task=table, scheme="s4", grad="newton")
    assert e.value.field == "grad"


def test_table_6_2_thesis_condition_reproduces_filters_2_and_3_at_the_printed_eta():
    from lab.reproduce.cartesian import _run

    for f, eta, ep, ev, hi in ((2, 1.5e-6, 0.0016, 0.0186, 0.14), (3, 1e-7, 0.1927, 0.9922, 0.14)):
        r = _run("s4", eta, "thesis", filter=f)
        assert r["stable"]
        assert 0.5 < r["E_p"] / ep < 2.0 and 0.5 < r["E_v"] / ev < 2.0
        assert r["phi_max"] == pytest.approx(hi, rel=0.1)
    tip = _run("s4", 1.5e-6, "firmware", filter=2)       # the tip payload: Phi_x 1.7 x larger
    assert tip["phi_max"] > 1.5 * 0.14


def test_ranks_agree_orders_strict_pairs_and_ignores_thesis_ties():
    from lab.reproduce.cartesian import compare, ranks_agree

    rows = [{"thesis": {"E_p": 1.0}, "E_p": 0.1, "ratio": {"E_p": 0.1}},
            {"thesis": {"E_p": 2.0}, "E_p": 0.3, "ratio": {"E_p": 0.15}},
            {"thesis": {"E_p": 2.0}, "E_p": 0.2, "ratio": {"E_p": 0.1}}]
    assert ranks_agree(rows, "E_p") is True          # the tie (2.0, 2.0) imposes nothing
    rows[0]["E_p"] = 0.25
    assert ranks_agree(rows, "E_p") is False
    c = compare(rows)
    assert c["ordering_matches"] is False and c["max_ratio"] == pytest.approx(10.0)
    assert ranks_agree([{"thesis": {"E_p": "withheld"}, "E_p": 1.0}], "E_p") is None


def test_conditions_are_checked_and_change_the_world():
    from lab.reproduce.cartesian import GAINS_6_3, table_6_2, true_params

    assert true_params("thesis").M3 == pytest.approx(21.36) and true_params("thesis").payload == 0
    assert true_params("firmware").payload == 10.0
    assert GAINS_6_3["thesis"] == (100.0, 20.0)
    with pytest.raises(ConfigError) as e:
        table_6_2(conditions="lab")
    assert e.value.field == "conditions"


def test_cartesian_rows_feed_the_shared_comparison():
    """table-6.x reports carry Compared values and the summary of lab/reproduce/compare.py, so
    ``nnctl reproduce all`` and ``--json`` treat Table 6.2 like the joint tables."""
    from lab.reproduce.cartesian import compared
    from lab.reproduce.compare import summary

    rows = [{"case": "F1", "thesis": {"E_p": 0.0011, "phi_min": -0.025, "phi_max": 0.144},
             "E_p": 1e-4, "phi_min": -0.05, "phi_max": 0.15,
             "search": {"eta": 1e-4, "E_p": 2e-4, "E_v": 1.0}},
            {"case": "F2", "thesis": {"E_p": 0.0016, "phi_min": -0.019, "phi_max": 0.14},
             "E_p": 2e-3, "phi_min": -0.01, "phi_max": None, "search": None}]
    items = compared(rows)
    assert [(c.scheme, c.metric) for c in items] == [
        ("F1", "E_p"), ("F1", "phi_min"), ("F1", "phi_max"),
        ("F2", "E_p"), ("F2", "phi_min"), ("F2", "phi_max")]
    s = summary(items)
    assert items[0].search == 2e-4 and items[0].search_value == 1e-4 and items[3].search is None
    assert items[5].ratio == float("inf")          # a diverged cell has no phi
    # E_p 0.0011 < 0.0016 kept; phi_min -0.025 < -0.019 (x 1.3) kept; phi_max a tie
    assert items[0].rank_ok is True and items[1].rank_ok is True and items[2].rank_ok is None
    assert s["ordering_matches"] is True and s["max_ratio"] == "inf" and s["cells"] == 6
