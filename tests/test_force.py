"""Force controllers (Ch. 7, 8.2) through the executive on the contact plant."""
import math

import numpy as np
import pytest

from firmware_py import force
from firmware_py.controllers.base import Gains, Measurement, Reference
from firmware_py.errors import ConfigError
from firmware_py.force.reference import (nonlinear_impedance_bound, noise_ratio,
                                         noise_ratio_direct, offset_known, offset_sensed,
                                         position_error_ratio, position_error_ratio_direct)
from firmware_py.force.tasks import make_task
from firmware_py.model import RobotModel, nominal
from firmware_py.metrics import force_metrics
from lab.force_simulation import simulate_force

# (controller, ke, T, dx_e, options): the Ch. 7 laws on a soft wall at 5 ms, the
# stiff-environment laws (7.9, 7.10, 8.2) at 1 ms (docs/force.md, "sampling period").
CASES = [
    ("hybrid", 1000.0, 0.005, 0.0, {}),
    ("tbic", 1000.0, 0.005, 0.0, {}),
    ("tbnnic", 1000.0, 0.005, 0.0, {"eta": 0.02}),
    ("pbic", 1000.0, 0.005, 0.0, {}),
    ("pbnnic", 1000.0, 0.005, 0.0, {}),
    ("nlimp", 5e4, 0.001, 0.01, {"eta": 0.002}),
    ("srnn", 5e4, 0.001, 0.01, {"eta": 0.002}),
    ("raic", 5e4, 0.001, 0.01, {}),
]


@pytest.mark.parametrize("name,ke,T,dxe,opts", CASES, ids=[c[0] for c in CASES])
def test_each_force_controller_tracks_a_constant_force_on_a_flat_wall(name, ke, T, dxe, opts):
    r = simulate_force(name, "flat", ke, dxe, 10.0, task="slide", duration=3.0, T=T,
                       uncertainty=False, **opts)
    m = r["metrics"]
    assert "safe_stop" not in r
    assert m["contact_s"] is not None and m["contact_s"] < 2.0
    assert m["f_ss"] == pytest.approx(10.0, abs=0.1)
    assert m["settling_s"] is not None


def test_nn_schemes_compensate_the_payload_and_friction_the_plain_laws_do_not():
    plain = simulate_force("tbic", "flat", 1000.0, 0.0, 10.0, task="slide", duration=2.5,
                           friction=(0.5, 0.8))["metrics"]
    nn = simulate_force("tbnnic", "flat", 1000.0, 0.0, 10.0, task="slide", duration=2.5,
                        friction=(0.5, 0.8), eta=0.02)["metrics"]
    assert abs(plain["f_ss"] - 10.0) > 2.0
    assert nn["f_ss"] == pytest.approx(10.0, abs=0.2)


def test_no_nan_at_first_contact_with_the_f_e_zero_branches():
    # (7.29): the reference offset at f_e = 0 is the L'Hopital limit f_d / k, not 0/0
    assert offset_sensed(5.0, 0.0, 0.5, 0.5, 100.0) == pytest.approx(0.05)
    assert offset_sensed(5.0, 1e-9, 0.5, 0.5, 100.0, f_min=0.5) == pytest.approx(0.05)
    fd, k, ke, xe = 5.0, 100.0, 1000.0, 0.5
    fe = 3.0
    assert offset_sensed(fd, fe, xe + fe / ke, xe, k) == pytest.approx(offset_known(fd, k, ke))
    # (7.67): the nonlinear-impedance training signal in free space never divides by f_e
    table, _ = make_task("slide", 0.001, 0.1, 10.0, 0.01)
    c = force.make("nlimp", RobotModel(nominal()), 0.001, table)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    meas.q[:] = table.q[0]
    c.reset(meas, ref)
    for fe in (0.0, 1e-12, 0.3, 0.6, 2.0):
        meas.wrench[0] = fe
        c.update(0.0, 0.001, meas, ref, tau)
        assert np.all(np.isfinite(tau))


def test_bad_inputs_are_named_errors():
    with pytest.raises(ConfigError) as e:
        simulate_force("raic", "flat", 1000.0, 0.0, 0.0)
    assert e.value.field == "fd"
    with pytest.raises(ConfigError) as e:
        simulate_force("raic", "flat", 1000.0, 0.0, -2.0)
    assert e.value.field == "fd"
    with pytest.raises(ConfigError) as e:
        simulate_force("tbic", "flat", -1.0, 0.0, 5.0)
    assert e.value.field == "ke"
    with pytest.raises(ConfigError) as e:
        simulate_force("tbic", "flat", 1000.0, 0.0, 5.0,
                       env_options={"p0": (1.6, 0.0, 0.5)})
    assert e.value.field == "environment"
    with pytest.raises(ConfigError) as e:
        simulate_force("nope", "flat", 1000.0, 0.0, 5.0)
    assert e.value.field == "controller"
    with pytest.raises(ConfigError) as e:
        simulate_force("tbic", "ramp", 1000.0, 0.0, 5.0)
    assert e.value.field == "environment"
    # a direct construction with a non-positive f_d in the table
    table, _ = make_task("slide", 0.005, 0.5, 0.0)
    with pytest.raises(ConfigError) as e:
        force.make("nlimp", RobotModel(nominal()), 0.005, table)
    assert e.value.field == "fd"


def _raic_after_one_contact_cycle(fd, fe, omega_sign=1.0):
    table, _ = make_task("slide", 0.001, 0.1, fd, 0.01)
    c = force.make("raic", RobotModel(nominal()), 0.001, table, eta=0.06,
                   omega_sign=omega_sign, gains=Gains.of((300, 100, 300), (440, 40, 440)))
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    meas.q[:] = table.q[0]
    c.reset(meas, ref)
    meas.wrench[0] = fe
    for _ in range(3):
        c.update(0.0, 0.001, meas, ref, tau)
    return c


def test_omega_grows_with_a_force_deficit_and_pushes_toward_the_surface():
    c = _raic_after_one_contact_cycle(fd=20.0, fe=15.0)
    assert c.omega > 0.0
    # V_n = (f_d - f_e - b x' + b Omega) / m: the deficit plus Omega push along +n
    assert c.Vf[0] > (20.0 - 15.0)


def test_omega_sign_trap_is_positive_feedback_and_the_correct_sign_is_not():
    kw = dict(task="slide", duration=6.0, T=0.001,
              gains=((300, 100, 300), (440, 40, 440)))
    ok = simulate_force("raic", "crack", 8e4, 0.03, 20.0, eta=0.06, **kw)
    trap = simulate_force("raic", "crack", 8e4, 0.03, 20.0, eta=0.06, omega_sign=-1, **kw)
    off = simulate_force("raic", "crack", 8e4, 0.03, 20.0, eta=0.0, **kw)
    e_ok = ok["metrics"]["rms_force_error_contact"]
    e_off = off["metrics"]["rms_force_error_contact"]
    e_trap = trap["metrics"]["rms_force_error_contact"]
    assert e_ok * 5 < e_off
    assert e_trap > e_off


def test_sensitivity_formulas_match_the_thesis_examples():
    assert noise_ratio(1000, 100, 0.1) == pytest.approx(1.00833, abs=1e-5)
    assert noise_ratio(1000, 100, -0.1) == pytest.approx(0.99, abs=1e-9)
    assert position_error_ratio(500, 1e12, 0.0005, 5.0, stiff=True) == pytest.approx(0.9524,
                                                                                    abs=1e-4)
    fd, k, ke, xe, fe = 5.0, 100.0, 1000.0, 0.5, 4.0
    x = xe + fe / ke
    for nf in (-0.4, 0.4):
        assert noise_ratio_direct(fd, fe, x, xe, k, nf) == pytest.approx(
            noise_ratio(ke, k, nf / fe))
    assert position_error_ratio_direct(fd, fe, x, xe, k, 0.001) == pytest.approx(
        position_error_ratio(k, ke, 0.001, fe))
    lo, hi = nonlinear_impedance_bound(10.0, 500.0, 50000.0)
    assert lo == pytest.approx(-0.02) and hi == pytest.approx(0.0202, abs=1e-4)


def test_sensor_noise_costs_under_one_percent_of_force_as_7_54_predicts():
    """k_e = 1000, k = 100, +-10 % noise: (7.54) bounds the reference error by 1 %; the
    simulated mean force stays within 1 % of f_d."""
    r = simulate_force("tbic", "flat", 1000.0, 0.0, 5.0, task="slide", duration=3.0,
                       uncertainty=False, noise_pct=0.10, seed=1)
    assert r["metrics"]["f_ss"] == pytest.approx(5.0, rel=0.01)


def test_force_metrics_on_a_known_signal():
    t = np.arange(0, 4, 0.01)
    fd = np.full_like(t, 10.0)
    fe = np.where(t < 1.0, 0.0, 10.0 + 5.0 * np.exp(-(t - 1.0) / 0.1))
    m = force_metrics(t, fe, fd, None)
    assert m["contact_s"] == pytest.approx(1.0)
    assert m["overshoot_pct"] == pytest.approx(50.0)
    assert m["settling_s"] == pytest.approx(0.1 * math.log(10.0), abs=0.02)
    assert m["f_ss"] == pytest.approx(10.0, abs=1e-6)
