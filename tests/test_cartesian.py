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
