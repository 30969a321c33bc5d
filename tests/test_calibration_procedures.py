"""Each procedure recovers the emulator's hidden imperfections (seeds drawn by hypothesis)."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py import calibration_file as cf
from hil.calibration_campaign import run

SEEDS = st.integers(min_value=0, max_value=10_000)
FEW = settings(max_examples=2, deadline=None, derandomize=True,
               suppress_health_check=[HealthCheck.function_scoped_fixture])


def _rows(rows, prefix):
    return [r for r in rows if r["name"].startswith(prefix)]


@FEW
@given(SEEDS)
def test_encoder_zero_offset_within_one_count(seed):
    rows = run("encoders", cf.CalibrationFile(robot_id="t"), seed=seed)
    zs = _rows(rows, "zero_offset")
    assert len(zs) == 3 and all(abs(r["estimate"] - r["hidden"]) <= 1.0 for r in zs)
    assert all(r["ok"] for r in rows)


@FEW
@given(SEEDS)
def test_amplifier_gain_within_2_percent(seed):
    rows = run("amplifiers", cf.CalibrationFile(robot_id="t"), seed=seed)
    for r in _rows(rows, "gain"):
        assert abs(r["estimate"] / r["hidden"] - 1) <= 0.005     # issue: 2 %; we get < 0.5 %
    assert all(r["ok"] for r in rows)


@FEW
@given(SEEDS)
def test_force_bias_and_noise(seed):
    rows = run("force-sensor", cf.CalibrationFile(robot_id="t"), seed=seed)
    assert all(r["ok"] for r in rows)              # bias within 1 % of range, noise within 10 %
    for r in _rows(rows, "ft_bias[F"):
        assert abs(r["estimate"] - r["hidden"]) <= 0.02     # 0.02 % of the 100 N range


@settings(max_examples=1, deadline=None, derandomize=True)
@given(SEEDS)
def test_tool_mass_within_3_percent(seed):
    rows = run("tool", cf.CalibrationFile(robot_id="t"), seed=seed)
    (m,) = _rows(rows, "tool_mass")
    assert abs(m["estimate"] / m["hidden"] - 1) <= 0.03
    assert all(r["ok"] for r in rows)


@settings(max_examples=3, deadline=None, derandomize=True)
@given(SEEDS)
def test_ke_within_5_percent_at_1_percent_noise(seed):
    rows = run("environment", cf.CalibrationFile(robot_id="t"), seed=seed)
    (k,) = rows
    assert abs(k["estimate"] / k["hidden"] - 1) <= 0.05


def test_ke_estimator_contact_detection_and_noise():
    from calibration.environment import StiffnessEstimator

    rng = np.random.default_rng(1)
    est = StiffnessEstimator(0.0, noise=0.1)
    x = np.concatenate([np.linspace(-0.01, 0, 200), np.linspace(0, 0.002, 300)])
    f = np.where(x > 0, 5000.0 * x, 0.0) + 0.1 * rng.standard_normal(x.size)
    for xi, fi in zip(x, f):
        est.update(xi, fi)
    assert est.samples > 200 and abs(est.k_hat / 5000.0 - 1) < 0.05


def test_robust_mean_rejects_outliers():
    from calibration.force_sensor import robust_mean

    rng = np.random.default_rng(0)
    x = 1.0 + 0.05 * rng.standard_normal((500, 6))
    x[::50] += 40.0
    mean, std, kept = robust_mean(x)
    assert np.all(np.abs(mean - 1.0) < 0.01) and np.all(std < 0.06) and np.all(kept <= 490)


def test_calibrated_hil_tracks_like_simulate_uncalibrated_does_not():
    """encoders + amplifiers + payload on seed 1, file loaded by the HIL (virtual transport)."""
    from hil.runner import run_hil
    from lab.simulate import simulate

    seed = 1
    cal = cf.CalibrationFile(robot_id="t")
    for p in ("encoders", "amplifiers", "payload"):
        rows = run(p, cal, seed=seed)
        assert all(r["ok"] for r in rows), rows
    (m,) = [r for r in rows if r["name"] == "payload_mass"]
    assert abs(m["estimate"] / m["hidden"] - 1) <= 0.05
    ref = simulate("rct1", "circle", cycles=2)["cycles"][-1]["E_p"]
    kw = dict(cycles=2, transport="virtual", seed=seed)
    with_cal = run_hil("rct1", "circle", calibration=cal.drive_calibration(),
                       torque_offset=cal.torque_offset(), **kw)["cycles_true"][-1]["E_p"]
    without = run_hil("rct1", "circle", **kw)["cycles_true"][-1]["E_p"]
    assert with_cal <= 2.0 * ref
    assert without > 20.0 * ref
