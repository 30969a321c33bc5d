"""k_e over the emulator process (nnctl calibrate environment --transport socketcand) and the
press-and-fit procedure of calibration/stiffness.py."""
import numpy as np
import pytest

from firmware_py import calibration_file as cf
from calibration import stiffness
from hil.calibration_campaign import run
from firmware_py.errors import ConfigError


def test_ke_over_the_emulator_process_within_5_percent():
    cal = cf.CalibrationFile(robot_id="t")
    (row,) = run("environment", cal, seed=3, transport="socketcand")    # k_e 7720 N/m drawn
    assert abs(row["estimate"] / row["hidden"] - 1) <= 0.05 and row["ok"]
    assert abs(row["estimate"] / row["hidden"] - 1) <= 0.01       # measured 0.2 % (docs)
    assert cal.get("environment", "ke").estimate == row["estimate"]


def test_fit_recovers_slope_and_surface_and_ignores_free_space():
    rng = np.random.default_rng(1)
    x = np.linspace(0.53, 0.56, 600)
    f = np.where(x > 0.55, 5000.0 * (x - 0.55), 0.0) + rng.normal(0, 0.05, x.size)
    r = stiffness.fit(x, f, sigma=0.05)
    assert r["ke"] == pytest.approx(5000.0, rel=0.01)
    assert r["x_e"] == pytest.approx(0.55, abs=2e-4)
    assert r["samples"] < 200                 # free-space samples were left out
    with pytest.raises(ConfigError):          # never touched anything
        stiffness.fit(x, rng.normal(0, 0.05, x.size), sigma=0.05)
