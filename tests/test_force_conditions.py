"""Ch. 8.2 at the thesis's lambda = 5 ms (issue 17): the law faster than the delay, Omega once
per lambda, and the 5 ms alternatives (docs/force.md, "How the thesis can run Ch. 8.2 at 5 ms")."""
import numpy as np
import pytest

from firmware_py import force
from firmware_py.controllers.base import Gains, Measurement, Reference
from firmware_py.errors import ConfigError
from firmware_py.force import fused
from firmware_py.force.tasks import make_task
from firmware_py.model import RobotModel, nominal
from lab.force_simulation import simulate_force

GAINS = ((300, 100, 300), (440, 40, 440))


def _omegas(omega_update, numpy_path, n=16):
    table, _ = make_task("slide", 0.001, 0.1, 20.0, 0.01)
    c = force.make("raic", RobotModel(nominal()), 0.001, table, eta=0.3, lam=0.005,
                   omega_update=omega_update, gains=Gains.of(*GAINS))
    if numpy_path:
        fused.detach(c)
    meas, ref, tau = Measurement(), Reference(), np.zeros(3)
    meas.q[:] = table.q[0]
    c.reset(meas, ref)
    out = []
    for k in range(n):
        # in contact, short of f_d by a varying amount (a constant error would make the
        # lam / T interleaved chains of "per_sample" step together, like "held")
        meas.wrench[0] = 12.0 + 0.5 * k
        c.update(k * 0.001, 0.001, meas, ref, tau)
        out.append(c.omega)
    return np.array(out)


def test_held_omega_changes_once_per_lambda_in_both_paths():
    held = _omegas("held", numpy_path=False)
    assert np.array_equal(held, _omegas("held", numpy_path=True))
    steps = np.nonzero(np.diff(held))[0] + 1          # cycles where Omega changed
    assert len(steps) >= 2 and all(k % 5 == 0 for k in steps)
    per = _omegas("per_sample", numpy_path=False)
    assert np.array_equal(per, _omegas("per_sample", numpy_path=True))
    assert np.count_nonzero(np.diff(per)) > 2 * len(steps)
    with pytest.raises(ConfigError) as e:
        _omegas("sometimes", numpy_path=True)
    assert e.value.field == "omega_update"


def test_held_and_per_sample_are_one_law_at_lambda_equal_T():
    kw = dict(task="slide", duration=1.2, T=0.001, gains=GAINS, eta=0.06)
    a = simulate_force("raic", "flat", 8e4, 0.03, 20.0, omega_update="held", **kw)
    b = simulate_force("raic", "flat", 8e4, 0.03, 20.0, omega_update="per_sample", **kw)
    assert a["metrics"] == b["metrics"]


def test_the_thesis_condition_settles_where_5_ms_sampling_does_not():
    kw = dict(task="slide", duration=1.5, gains=GAINS, eta=0.3)
    thesis = simulate_force("raic", "flat", 8e4, 0.03, 20.0, T=0.001, lam=0.005, **kw)
    sampled = simulate_force("raic", "flat", 8e4, 0.03, 20.0, T=0.005, **kw)
    softer = simulate_force("raic", "flat", 8e3, 0.03, 20.0, T=0.005, **kw)
    e = {k: r["metrics"]["rms_force_error_contact"]
         for k, r in (("thesis", thesis), ("sampled", sampled), ("softer", softer))}
    assert "safe_stop" not in thesis and e["thesis"] < 2.0
    assert e["sampled"] > 5 * e["thesis"]
    assert e["softer"] < 2.0


def test_thesis_bands_report_each_figure_and_all():
    from hil.force_hil import THESIS_BANDS, thesis_bands

    inside = {"overshoot_pct": 60.0, "settling_s": 2.0, "motion_max_dev_pct": 12.0}
    b = thesis_bands(inside)
    assert b["all"] is True and b["settling_s"]["band"] == list(THESIS_BANDS["settling_s"])
    b = thesis_bands(dict(inside, settling_s=None, overshoot_pct=90.0))
    assert b["all"] is False
    assert b["settling_s"]["inside"] is False and b["overshoot_pct"]["inside"] is False
    assert b["motion_max_dev_pct"]["inside"] is True
