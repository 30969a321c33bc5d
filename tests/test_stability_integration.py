"""The controllers use the stability module: an unstable force-law eta is refused unless forced."""
import pytest

from firmware_py.errors import ConfigError
from lab.force_simulation import simulate_force


def test_raic_refuses_eta_outside_the_exact_interval_unless_forced():
    kw = dict(environment="flat", ke=80000.0, xe_error=0.0, fd=20.0, T=0.001, duration=0.05)
    with pytest.raises(ConfigError) as e:
        simulate_force("raic", eta=1.0, ke_estimate=80000.0, **kw)
    assert e.value.field == "eta" and "sampled_impedance" in e.value.allowed
    r = simulate_force("raic", eta=1.0, ke_estimate=80000.0, force_unstable=True, **kw)
    assert r["diagnostics"]["stability"]["stable"] is False
    ok = simulate_force("raic", eta=0.06, ke_estimate=80000.0, **kw)
    assert ok["diagnostics"]["stability"]["stable"] is True
