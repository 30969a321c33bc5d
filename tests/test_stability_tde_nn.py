"""Time-delay robust position control (8.8-8.9, 8.38-8.42) and the NN update (4.23-4.27).

Ranges: K_P 1-1e4, K_D 0.1-500, lambda 0.1-10 ms; NN: n_H 1-12, alpha 0-0.99.
"""
import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from firmware_py.errors import ConfigError
from firmware_py.stability.nn_update import (heavy_ball_eta_max, heavy_ball_rho,
                                             output_layer_eta_max, simulate_output_layer)
from firmware_py.stability.tde import (pd_impulse_l1, simulate_tde, tde_frozen_condition,
                                       tde_loop_matrix, tde_ratio_interval,
                                       tde_ratio_interval_closed_form, tde_rho)

pytestmark = pytest.mark.stability


def logu(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(lambda v: min(max(math.exp(v), lo), hi))


gains = st.tuples(logu(1.0, 1e4), logu(0.1, 500.0), logu(1e-4, 1e-2))


@given(gains)
def test_tde_interval_spectral_radius_equals_closed_form(g):
    kp, kd, lam = g
    cf = tde_ratio_interval_closed_form(kp, kd, lam)
    num = tde_ratio_interval(kp, kd, lam)
    if cf is None or not (cf[0] < 1.0 < cf[1]):
        assert num is None
        return
    assert num is not None
    assert num[0] == pytest.approx(cf[0], rel=1e-6, abs=1e-12)
    assert num[1] == pytest.approx(cf[1], rel=1e-9)


@given(gains, st.floats(1e-3, 3.0))
def test_tde_verdict_inside_closed_form_interval(g, r):
    kp, kd, lam = g
    cf = tde_ratio_interval_closed_form(kp, kd, lam)
    rho = tde_rho(r, kp, kd, lam)
    assume(abs(rho - 1.0) > 1e-9)
    inside = cf is not None and cf[0] < r < cf[1]
    assert (rho < 1.0) == inside


@given(gains, st.floats(0.05, 2.5), st.integers(5, 60))
def test_tde_simulation_matches_loop_matrix(g, r, n):
    kp, kd, lam = g
    qs = simulate_tde(r, kp, kd, lam, n, q0=1.0, h=3.7, d=2.0)   # h and d drop out
    P = tde_loop_matrix(r, kp, kd, lam)
    s = np.array([1.0, 0.0, 0.0])
    big = 1.0
    for k in range(1, n + 1):
        s = P @ s
        big = max(big, abs(s[0]), abs(qs[k]))
        assert abs(s[0] - qs[k]) <= 1e-9 * big


def test_tde_thesis_gains():
    """Ch. 4/8 gains K_D = 20, K_P = 100 at 200 Hz: d^/d must lie in (2/81, 40/21)."""
    lo, hi = tde_ratio_interval_closed_form(100.0, 20.0, 0.005)
    assert lo == pytest.approx(2.0 / 81.0) and hi == pytest.approx(40.0 / 21.0)
    assert tde_rho(0.5 * (lo + hi), 100.0, 20.0, 0.005) < 1
    assert tde_rho(0.9 * lo, 100.0, 20.0, 0.005) > 1          # a far too small D^ fails too
    assert tde_rho(1.05 * hi, 100.0, 20.0, 0.005) > 1


@given(st.integers(0, 2**32 - 1), st.floats(0.0, 30.0))
def test_payload_keeps_frozen_tde_condition(seed, payload_scale):
    """D = D^ + dD with dD PSD (payload): eig(D^{-1} D^) in (0, 1], so 0 < eig < 2 holds."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    D_hat = A @ A.T + 0.1 * np.eye(3)
    j = rng.normal(size=(3, 1))
    D = D_hat + payload_scale * (j @ j.T)
    eig, ok = tde_frozen_condition(D, D_hat)
    assert ok and np.all(eig <= 1.0 + 1e-9) and np.all(eig > 0)
    # an over-estimate beyond 2x violates it
    eig2, ok2 = tde_frozen_condition(D_hat, 2.5 * D_hat)
    assert not ok2


@given(logu(1.0, 1e4), st.floats(0.05, 5.0))
def test_pd_error_gain(kp, zeta):
    kd = 2.0 * zeta * math.sqrt(kp)
    l1 = pd_impulse_l1(kp, kd)
    if zeta >= 1.0:
        assert l1 == pytest.approx(1.0 / kp)
    else:
        assert l1 >= 1.0 / kp * (1 - 1e-9)
        # check against a direct Riemann sum of |h|
        wd = math.sqrt(kp - kd * kd / 4.0)
        t = np.linspace(0.0, 40.0 / (zeta * math.sqrt(kp)), 400001)
        h = np.exp(-kd / 2 * t) * np.sin(wd * t) / wd
        assert l1 == pytest.approx(np.trapezoid(np.abs(h), t), rel=1e-3)


# ---------------------------------------------------------------------------------------------
# NN update with momentum (frozen regressor, linear output layer)
# ---------------------------------------------------------------------------------------------
@given(logu(0.01, 100.0), st.floats(0.0, 0.99), logu(0.01, 100.0), st.floats(0.01, 3.0))
def test_heavy_ball_bound_is_exact(p, alpha, mu, frac):
    eta_max = heavy_ball_eta_max(p, alpha, mu)
    assume(abs(frac - 1.0) > 1e-6)
    assert (heavy_ball_rho(frac * eta_max, alpha, p, mu) < 1.0) == (frac < 1.0)


@given(st.integers(1, 12), st.floats(0.0, 0.95), st.integers(0, 2**32 - 1),
       st.sampled_from([0.9, 1.1]))
def test_output_layer_update_converges_below_and_diverges_above(n_h, alpha, seed, frac):
    """The actual update W += eta v phi^T + alpha dW with v = G (target - W phi) and a frozen
    sigmoid-layer regressor: converges below 2(1+alpha)/(||phi||^2 mu_max), diverges above."""
    rng = np.random.default_rng(seed)
    phi = np.concatenate([rng.uniform(0.05, 0.95, n_h), [1.0]])
    A = rng.normal(size=(3, 3))
    G = A @ A.T + 0.2 * np.eye(3)
    mu_max = float(np.max(np.linalg.eigvalsh(G)))
    eta = frac * heavy_ball_eta_max(phi @ phi, alpha, mu_max)
    errs = simulate_output_layer(eta, alpha, phi, G, rng.normal(size=3), 3000, settle=1e-4)
    if frac < 1.0:
        assert errs[-1] < 1e-3 * errs[0]
    else:
        assert errs[-1] > 1e3 * errs[0]
    # the n_H-only bound is sufficient
    assert output_layer_eta_max(n_h, alpha, mu_max) <= heavy_ball_eta_max(phi @ phi, alpha, mu_max)


def test_nn_thesis_defaults_and_errors():
    assert output_layer_eta_max(6, 0.9) == pytest.approx(2 * 1.9 / 7)
    with pytest.raises(ConfigError):
        heavy_ball_eta_max(7.0, 1.0)
    with pytest.raises(ConfigError):
        output_layer_eta_max(0, 0.9)
