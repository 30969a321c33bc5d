"""Robust adaptive impedance (thesis 8.2): Taylor bound, exact sampled loops, sign trap.

Parameter ranges (log-uniform):
  WIDE   m 0.01-100 kg, b 1-1e4 N s/m, k_e 1e2-1e7 N/m, lambda 0.1-20 ms
  THESIS m 0.5-2 kg,    b 400-700,     k_e 3e4-1.2e5,   lambda 1-5 ms
Run thorough: pytest -m stability --hypothesis-profile=thorough
"""
import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from firmware_py.errors import ConfigError
from firmware_py.stability.impedance import (
    IMPLEMENTED, REALISATIONS, ImpedanceLoop, check_impedance_eta, delay_equation,
    delay_equation_root_near, half_sample_bound, impedance_accel, impedance_accel_x_form_literal, impedance_report,
    inner_loop_limits, omega_update, require_impedance_eta, sampled_impedance_charpoly,
    sampled_impedance_eta_star_closed_form, simulate, simulated_state, taylor_bound,
    taylor_cubic, taylor_routh, thesis_simulation_expression)
from firmware_py.stability.routh import charpoly3, jury_cubic_conditions_shifted, schur_stable

pytestmark = pytest.mark.stability

WIDE = {"m": (0.01, 100.0), "b": (1.0, 1e4), "ke": (1e2, 1e7), "lam": (1e-4, 2e-2)}
THESIS = {"m": (0.5, 2.0), "b": (400.0, 700.0), "ke": (3e4, 1.2e5), "lam": (1e-3, 5e-3)}
# for time-domain runs: keeps the RK4 substep count moderate
MODERATE = {"m": (0.1, 10.0), "b": (10.0, 2000.0), "ke": (1e3, 1e6), "lam": (5e-4, 1e-2)}


def logu(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(lambda v: min(max(math.exp(v), lo), hi))


def params(box):
    return st.tuples(logu(*box["m"]), logu(*box["b"]), logu(*box["ke"]), logu(*box["lam"]))


realisation = st.sampled_from(REALISATIONS)


# ------------------------------------------------------------------------------------------
# Taylor cubic (8.29) and its Routh-Hurwitz bound (8.32)
# ------------------------------------------------------------------------------------------
@given(params(WIDE), st.floats(1e-6, 3.0))
def test_cubic_hurwitz_exactly_below_taylor_bound(prm, eta):
    m, b, ke, lam = prm
    T = taylor_bound(m, b, lam)
    assume(abs(eta - T) > 1e-9 * T)
    r = taylor_routh(m, b, ke, lam, eta)
    assert r["hurwitz"] == (eta < T)
    assert (r["c1"] > 0) == (eta < T)       # (8.31); c0 = k_e eta > 0 always
    assert r["c0"] > 0


@given(params(WIDE), st.floats(1e-6, 3.0))
def test_cubic_roots_agree_with_routh_away_from_boundary(prm, eta):
    m, b, ke, lam = prm
    T = taylor_bound(m, b, lam)
    assume(abs(eta - T) > 1e-3 * T)
    roots = np.roots(taylor_cubic(m, b, ke, lam, eta))
    assert (np.max(roots.real) < 0) == (eta < T)


def test_taylor_cubic_follows_from_delay_equation_symbolically():
    sp = pytest.importorskip("sympy")
    s, m, b, ke, lam, eta = sp.symbols("s m b k_e lambda eta", positive=True)
    for sign in (+1, -1):
        z1 = 1 - lam * s                               # e^{-lambda s} ~ 1 - lambda s
        char = m * s**2 + b * s + ke + sign * ke * eta * z1 / (lam * s)   # 1 - e^{-ls} ~ ls
        cubic = sp.Poly(sp.expand(char * lam * s), s).all_coeffs()
        want = taylor_cubic(m, b, ke, lam, eta, sign)
        assert all(sp.simplify(c - w) == 0 for c, w in zip(cubic, want))


# ------------------------------------------------------------------------------------------
# Exact sampled loop: methods agree
# ------------------------------------------------------------------------------------------
def _same(x, y, rel):
    if x == 0.0 or y == 0.0 or math.isinf(x) or math.isinf(y):
        return x == y
    return abs(x - y) <= rel * max(abs(x), abs(y))


@given(params(WIDE), realisation)
def test_eta_star_spectral_radius_equals_jury(prm, r):
    L = ImpedanceLoop(r, *prm)
    es, ej = L.eta_star(), L.eta_star_jury()
    assume(es == 0.0 or es > 1e-8)     # below the scan resolution the two may differ
    assert _same(es, ej, 1e-7), (es, ej)


@given(params(WIDE))
def test_sampled_impedance_closed_form(prm):
    L = ImpedanceLoop("sampled_impedance", *prm)
    cf = sampled_impedance_eta_star_closed_form(L.p, L.a)
    es = L.eta_star()
    assume(es == 0.0 or es > 1e-8)
    assert _same(es, cf, 1e-7), (es, cf)


@given(params(WIDE), st.floats(1e-4, 2.0))
def test_sampled_impedance_charpoly_closed_form(prm, eta):
    L = ImpedanceLoop("sampled_impedance", *prm)
    got = charpoly3(L.matrix(eta))
    want = sampled_impedance_charpoly(L.p, L.a, eta)
    assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * max(1.0, L.p * max(1.0, L.a)))


@given(params(WIDE), realisation, st.floats(1e-4, 2.0))
def test_spectral_radius_verdict_equals_jury_at_each_eta(prm, r, eta):
    L = ImpedanceLoop(r, *prm)
    g = L.growth(eta)
    assume(abs(g) > 1e-9)
    d = charpoly3(L.matrix_minus_identity(eta))          # polynomial about z = 1
    assert (g < 0) == all(c > 0 for c in jury_cubic_conditions_shifted(*d[1:]))


@given(params(WIDE), realisation, st.floats(1e-4, 2.0))
def test_spectral_radius_verdict_equals_schur_cohn(prm, r, eta):
    """Raw coefficients of P: a triple root cluster at z = 1 moves by ~(1e-16)^(1/3), so this
    coefficient test is only trusted 1e-4 away from the boundary (why the shifted form exists)."""
    L = ImpedanceLoop(r, *prm)
    g = L.growth(eta)
    assume(abs(g) > 1e-4)
    assert (g < 0) == schur_stable(charpoly3(L.matrix(eta)))


@given(params(WIDE), realisation)
def test_inner_loop_closed_form_limits(prm, r):
    m, b, ke, lam = prm
    L = ImpedanceLoop(r, m, b, ke, lam)
    lim = inner_loop_limits(r, m, b, ke, lam)
    assume(abs(L.inner_growth()) > 1e-9)
    if r == "sampled_impedance":
        assume(abs(L.p - 2) > 1e-9 and abs(L.a - 2) > 1e-9)
    elif r == "sampled_force":
        assume(abs(L.a - lim["a_max"]) > 1e-7 * lim["a_max"])
    assert lim["stable"] == L.inner_stable()


# ------------------------------------------------------------------------------------------
# Where the Taylor bound holds and where it does not (empirical over the stated ranges,
# tight in limits: see docs/stability.md)
# ------------------------------------------------------------------------------------------
@given(params(WIDE), st.floats(1e-4, 0.999))
def test_continuous_impedance_stable_below_taylor_bound(prm, frac):
    m, b, ke, lam = prm
    eta = frac * taylor_bound(m, b, lam)
    assert ImpedanceLoop("continuous_impedance", *prm).rho(eta) < 1.0


@given(params(WIDE), st.sampled_from(["sampled_impedance", "sampled_force"]),
       st.floats(1e-4, 0.98))
def test_sampled_loops_stable_below_reduced_taylor_bound(prm, r, frac):
    """eta <= (1 - k_e lambda / (2b)) * Taylor bound is stable whenever the inner loop is."""
    m, b, ke, lam = prm
    L = ImpedanceLoop(r, m, b, ke, lam)
    assume(L.inner_growth() < -1e-9 and L.a < 2.0)      # inner loop stable, not marginal
    eta = frac * (1.0 - L.a / 2.0) * taylor_bound(m, b, lam)
    assume(eta > 1e-7)
    assert L.rho(eta) < 1.0


@given(params(WIDE), realisation, st.floats(1e-4, 0.999))
def test_half_sample_bound_is_sufficient(prm, r, frac):
    """eta < b_eff lam / (b_eff lam + m_eff) (b_eff = b - k_e lam/2 if f_e is sampled,
    m_eff = m - b lam/2 if x' is sampled) is stable. Empirical, tight in limits."""
    m, b, ke, lam = prm
    L = ImpedanceLoop(r, m, b, ke, lam)
    hs = half_sample_bound(r, m, b, ke, lam)
    if r == "sampled_impedance":                  # b_eff, m_eff > 0 is the exact inner condition
        assume(abs(L.p - 2) > 1e-9 and abs(L.a - 2) > 1e-9)
        assert (hs > 0) == L.inner_stable()
    assume(hs * frac > 1e-8 and L.inner_growth() < -1e-9)
    assert L.rho(frac * hs) < 1.0


@given(params(THESIS), st.floats(1e-3, 0.98))
def test_thesis_range_sampled_impedance_stable_below_quarter_taylor(prm, frac):
    """Thesis-like range (k_e lambda/b <= 1.5): eta < Taylor/4 is stable when m > b lambda/2."""
    m, b, ke, lam = prm
    L = ImpedanceLoop("sampled_impedance", m, b, ke, lam)
    assume(L.p < 2.0 and L.inner_growth() < -1e-9)       # not marginal (p = 2 is the boundary)
    assert L.rho(frac * 0.25 * taylor_bound(m, b, lam)) < 1.0


@given(params(WIDE), st.floats(1.51, 10.0))
def test_sampled_impedance_unstable_well_above_taylor(prm, factor):
    m, b, ke, lam = prm
    assert ImpedanceLoop("sampled_impedance", m, b, ke, lam).rho(factor * taylor_bound(m, b, lam)) > 1.0


@given(params(WIDE), st.floats(1.01, 10.0))
def test_sampled_force_unstable_above_taylor(prm, factor):
    m, b, ke, lam = prm
    assert ImpedanceLoop("sampled_force", m, b, ke, lam).rho(factor * taylor_bound(m, b, lam)) > 1.0


@given(params(THESIS), st.floats(1.3, 10.0))
def test_thesis_range_continuous_impedance_unstable_well_above_taylor(prm, factor):
    m, b, ke, lam = prm
    assert ImpedanceLoop("continuous_impedance", *prm).rho(factor * taylor_bound(m, b, lam)) > 1.0


@given(params(WIDE), realisation, st.floats(1.0, 20.0))
def test_eta_at_least_one_is_unstable_everywhere(prm, r, eta):
    assert ImpedanceLoop(r, *prm).rho(eta) > 1.0


@given(params(WIDE), realisation)
def test_stable_set_is_one_interval_from_zero_iff_inner_loop_stable(prm, r):
    """The stable eta-set is one interval; it starts at 0 exactly when the inner loop is stable.
    (With k_e lambda / b > 2 the adaptation can stabilise an unstable inner loop on a window
    eta > 1 - 2b/(k_e lambda); the validator refuses such settings.)"""
    L = ImpedanceLoop(r, *prm)
    assume(abs(L.inner_growth()) > 1e-9)
    iv = L.stable_intervals_jury(upper=8.0)
    assert len(iv) <= 1
    if L.inner_stable():
        assert iv and iv[0][0] == 0.0
    elif iv:
        assert iv[0][0] > 0.0
        mid = 0.5 * (iv[0][0] + iv[0][1])
        assert L.rho(mid) < 1.0 and L.rho(0.5 * iv[0][0]) > 1.0


# ------------------------------------------------------------------------------------------
# The thesis's simulated gains (8.2.5)
# ------------------------------------------------------------------------------------------
@given(logu(4e4, 1e5), st.sampled_from([(0.3, 440.0), (0.2, 600.0)]))
def test_thesis_simulation_gains_stable_with_continuous_impedance(ke, gains):
    eta, b = gains
    for r in ("continuous_impedance", "sampled_force"):
        assert ImpedanceLoop(r, 1.0, b, ke, 0.005).rho(eta) < 1.0


@given(logu(4e4, 1e5), st.sampled_from([(0.3, 440.0), (0.2, 600.0)]))
def test_thesis_simulation_gains_unstable_as_executive_runs_them(ke, gains):
    """FALSE statement: 'M = I, B = 440 (600) at 200 Hz is stable as implemented'. The sampled
    impedance law needs m > b lambda / 2 = 1.1 (1.5) kg, for any eta and k_e."""
    eta, b = gains
    L = ImpedanceLoop("sampled_impedance", 1.0, b, ke, 0.005)
    assert not L.inner_stable() and L.rho(eta) > 1.0
    sim = simulate("sampled_impedance", 1.0, b, ke, 0.005, eta, 200, f_d=0.0, x0=1e-6)
    assert abs(sim["f_e"][-1]) > 1e6 * abs(sim["f_e"][0])
    # the cure: enough (not too much) target inertia, b lambda / 2 < m; m = b lambda works
    assert ImpedanceLoop("sampled_impedance", b * 0.005, b, ke, 0.005).rho(eta) < 1.0


# ------------------------------------------------------------------------------------------
# Time-domain simulation (RK4 on the physical equations, calling the law) vs the matrix
# ------------------------------------------------------------------------------------------
def _init(lam, seed):
    rng = np.random.default_rng(seed)
    y, w, o = rng.uniform(-1, 1, 3)
    return 1e-3 * y, 1e-3 * w / lam, 1e-3 * o / lam


@given(params(MODERATE), realisation, st.floats(0.01, 1.5), st.integers(0, 2**32 - 1))
def test_matrix_propagation_matches_simulation(prm, r, eta, seed):
    m, b, ke, lam = prm
    L = ImpedanceLoop(r, m, b, ke, lam)
    assume(L.continuous_rate() < 20.0)
    x0, v0, o0 = _init(lam, seed)
    n = 12
    sim = simulate(r, m, b, ke, lam, eta, n, f_d=0.0, x0=x0, v0=v0, omega0=o0,
                   step_fraction=0.025)
    S = simulated_state(sim, lam)
    P = L.matrix(eta)
    s = S[0].copy()
    scale = np.linalg.norm(S[0])
    for k in range(1, n + 1):
        s = P @ s
        scale = max(scale, np.linalg.norm(S[k]))
        assert np.linalg.norm(s - S[k]) <= 1e-4 * scale     # RK4 error; a wrong ZOH is O(1)


@given(params(MODERATE), realisation, st.floats(0.01, 1.5), st.integers(0, 2**32 - 1))
def test_time_domain_agrees_with_spectral_radius(prm, r, eta, seed):
    """The simulated per-sample growth over the second half of the run equals log rho
    (up to the modal oscillation, <= 3/k for k samples) and so does the verdict."""
    m, b, ke, lam = prm
    L = ImpedanceLoop(r, m, b, ke, lam)
    assume(L.continuous_rate() < 5.0)
    g = L.growth(eta)
    assume(abs(g) > 0.1)
    n = int(math.ceil(40.0 / abs(g)))
    x0, v0, o0 = _init(lam, seed)
    sim = simulate(r, m, b, ke, lam, eta, n, f_d=0.0, x0=x0, v0=v0, omega0=o0)
    S = np.linalg.norm(simulated_state(sim, lam), axis=1)
    k = n // 2
    rate = math.log(S[-1] / S[-1 - k]) / k       # per-sample growth of the late transient
    assert (rate < 0) == (g < 0)
    assert abs(rate - g) < 0.1 * abs(g) + 3.0 / k


def test_force_tracks_fd_in_contact():
    """With the correct sign the contact force converges to f_d from an off-equilibrium start
    (m = 2 so that the executive's loop is stable too)."""
    m, b, ke, lam, fd = 2.0, 440.0, 8e4, 0.005, 10.0
    for r in REALISATIONS:
        sim = simulate(r, m, b, ke, lam, 0.3, 600, f_d=fd, x0=fd / ke + 2e-4, unilateral=True)
        assert abs(sim["f_e"][-1] - fd) < 1e-6 * fd, r


# ------------------------------------------------------------------------------------------
# The sign of Omega
# ------------------------------------------------------------------------------------------
def test_omega_closes_a_negative_feedback_loop():
    """A force deficit (f_d > f_e) must raise Omega and a raised Omega must push the tool into
    the wall (x'' up, so f_e = k_e (x - x_e) rises). Fails if either sign is flipped."""
    m, b, eta = 1.3, 500.0, 0.2
    dV_dOmega = impedance_accel(0, 0, 0, 1.0, m, b) - impedance_accel(0, 0, 0, 0.0, m, b)
    dOmega_ddeficit = omega_update(0.0, 1.0, 0.0, eta, b) - omega_update(0.0, 0.0, 0.0, eta, b)
    assert dV_dOmega > 0 and dOmega_ddeficit > 0
    # and a force surplus decelerates the tool
    assert impedance_accel(0, 1.0, 0, 0, m, b) < 0


@given(params(WIDE), realisation, st.floats(1e-6, 3.0))
def test_literal_x_form_sign_is_unstable_for_every_eta(prm, r, eta):
    L = ImpedanceLoop(r, *prm, law=impedance_accel_x_form_literal)
    assert L.rho(eta) > 1.0
    assert L.eta_star() == 0.0


@given(params(WIDE), st.floats(1e-6, 3.0))
def test_flipped_sign_taylor_cubic_never_hurwitz(prm, eta):
    m, b, ke, lam = prm
    assert not taylor_routh(m, b, ke, lam, eta, sign=-1)["hurwitz"]


def test_flipped_sign_diverges_in_time_domain():
    m, b, ke, lam = 2.0, 440.0, 8e4, 0.005
    sim = simulate("sampled_impedance", m, b, ke, lam, 0.05, 400, f_d=0.0, x0=1e-6,
                   law=impedance_accel_x_form_literal)
    assert abs(sim["f_e"][-1]) > 1e3 * abs(sim["f_e"][0])


# ------------------------------------------------------------------------------------------
# The acceptance example: m=1 b=440 ke=8e4 lam=5 ms
# ------------------------------------------------------------------------------------------
def test_acceptance_example_report_and_time_domain():
    m, b, ke, lam = 1.0, 440.0, 8e4, 0.005
    rep = impedance_report(m, b, ke, lam)
    assert rep["taylor_bound"] == pytest.approx(0.6875, rel=1e-15)
    ex = rep["exact"]
    assert ex["continuous_impedance"] == pytest.approx(0.794423, rel=1e-5)
    assert ex["sampled_force"] == pytest.approx(0.626378, rel=1e-5)
    assert ex["sampled_impedance"] == 0.0           # b lam / m = 2.2 > 2: no eta works
    assert rep["inner_loop_ke_max"] == 0.0
    for r, v in ex.items():
        assert abs(v - 0.6875) > 0.05, r
        assert _same(v, rep["exact_jury"][r], 1e-9)
    # time-domain confirmation of each exact value (f_d = 0: deviations at full precision)
    for r in ("continuous_impedance", "sampled_force"):
        es = ex[r]
        for eta, stable in ((0.97 * es, True), (1.03 * es, False)):
            sim = simulate(r, m, b, ke, lam, eta, 1500, f_d=0.0, x0=1e-6, omega0=1e-4)
            S = np.linalg.norm(simulated_state(sim, lam), axis=1)
            assert (S[-1] < S[-300]) == stable, (r, eta)
    sim = simulate("sampled_impedance", m, b, ke, lam, 1e-3, 300, f_d=0.0, x0=1e-6)
    S = np.linalg.norm(simulated_state(sim, lam), axis=1)
    assert S[-1] > 1e20 * S[0]


# ------------------------------------------------------------------------------------------
# Statements that are FALSE, each with a concrete counterexample
# ------------------------------------------------------------------------------------------
def test_false_b_over_ke_lam_is_a_sufficient_bound():
    """8.2.5: 'eta = 0.3 < 440/(80000*0.005) = 1.1 satisfies the bound'. eta = 1.0 < 1.1 is
    unstable in every realisation (and the time domain agrees)."""
    m, b, ke, lam, eta = 1.0, 440.0, 8e4, 0.005, 1.0
    assert eta < thesis_simulation_expression(b, ke, lam)
    for r in REALISATIONS:
        assert ImpedanceLoop(r, m, b, ke, lam).rho(eta) > 1.0
    sim = simulate("continuous_impedance", m, b, ke, lam, eta, 400, f_d=0.0, x0=1e-6)
    assert abs(sim["x"][-1]) > 100 * 1e-6
    # ... nor sufficient with an inner-stable executive loop
    L = ImpedanceLoop("sampled_impedance", 10.0, 400.0, 1.2e5, 0.005)
    assert 0.3 < thesis_simulation_expression(400.0, 1.2e5, 0.005) and L.rho(0.3) > 1.0


def test_false_b_over_ke_lam_is_a_necessary_bound():
    m, b, ke, lam, eta = 1.0, 400.0, 1.2e5, 0.005, 0.75
    assert eta > thesis_simulation_expression(b, ke, lam)
    assert ImpedanceLoop("continuous_impedance", m, b, ke, lam).rho(eta) < 1.0


def test_false_taylor_bound_is_sufficient_for_sampled_loops():
    # sampled_force at the thesis numbers: eta = 0.65 < 0.6875 is unstable
    assert 0.65 < taylor_bound(1.0, 440.0, 0.005)
    assert ImpedanceLoop("sampled_force", 1.0, 440.0, 8e4, 0.005).rho(0.65) > 1.0
    # sampled_impedance with a stable inner loop: eta = 0.1 < Taylor 0.1667 is unstable
    L = ImpedanceLoop("sampled_impedance", 10.0, 400.0, 1.2e5, 0.005)
    assert L.inner_stable() and 0.1 < taylor_bound(10.0, 400.0, 0.005) and L.rho(0.1) > 1.0


def test_false_taylor_bound_is_necessary():
    # continuous_impedance at the thesis numbers: eta = 0.75 > 0.6875 is stable
    m, b, ke, lam = 1.0, 440.0, 8e4, 0.005
    assert ImpedanceLoop("continuous_impedance", m, b, ke, lam).rho(0.75) < 1.0
    sim = simulate("continuous_impedance", m, b, ke, lam, 0.75, 800, f_d=0.0, x0=1e-6)
    assert abs(sim["x"][-1]) < 1e-3 * 1e-6


def test_false_taylor_bound_within_constant_factor_for_continuous_impedance():
    """Over the wide range the Taylor bound can be arbitrarily conservative (stiff wall,
    heavy target inertia): here exact eta* exceeds it 10-fold."""
    m, b, ke, lam = 66.0, 3.6, 7e6, 0.012
    es = ImpedanceLoop("continuous_impedance", m, b, ke, lam).eta_star()
    assert es > 10 * taylor_bound(m, b, lam)


@given(params(THESIS), st.floats(0.01, 1.0), st.integers(5, 40))
def test_false_delay_equation_828_is_stable(prm, eta, k):
    """(8.28) read as a continuous-time delay equation is of neutral type and has a root with
    positive real part near s = 2 pi j k / lambda for every eta > 0: the Taylor analysis of it
    cannot be 'exact'; the sampled loop is the right object."""
    m, b, ke, lam = prm
    s = delay_equation_root_near(k, m, b, ke, lam, eta)
    scale = abs(m * s * s) + abs(b * s) + ke
    assert abs(delay_equation(s, m, b, ke, lam, eta)) < 1e-9 * scale
    assert abs(s.imag - 2 * math.pi * k / lam) < 0.5 * math.pi / lam
    assert s.real > 0


# ------------------------------------------------------------------------------------------
# Validator entry point
# ------------------------------------------------------------------------------------------
def test_check_impedance_eta_verdicts_and_errors():
    v = check_impedance_eta(2.0, 440.0, 8e4, 0.005, 0.3)
    assert v.stable and v.realisation == IMPLEMENTED and v.rho < 1 and 0.6 < v.eta_star < 0.7
    v = check_impedance_eta(1.0, 440.0, 8e4, 0.005, 0.3)
    assert not v.stable and not v.inner_stable and "inner" in v.reason
    v = check_impedance_eta(2.0, 440.0, 8e4, 0.005, 0.6, margin=0.1)
    assert not v.stable and "margin" in v.reason
    with pytest.raises(ConfigError) as e:
        require_impedance_eta(1.0, 440.0, 8e4, 0.005, 0.3)
    assert e.value.field == "m"
    with pytest.raises(ConfigError) as e:
        require_impedance_eta(2.0, 440.0, 8e4, 0.005, 0.9)
    assert e.value.field == "eta"
    with pytest.raises(ConfigError) as e:
        require_impedance_eta(2.0, 440.0, 4e5, 0.005, 0.1)
    assert e.value.field == "ke"
    assert require_impedance_eta(2.0, 440.0, 8e4, 0.005, 0.3).stable
    for bad in (0.0, -1.0, math.nan, math.inf, "x"):
        with pytest.raises(ConfigError) as e:
            check_impedance_eta(bad, 440.0, 8e4, 0.005, 0.3)
        assert e.value.field == "m"
        with pytest.raises(ConfigError) as e:
            check_impedance_eta(2.0, 440.0, 8e4, 0.005, bad)
        assert e.value.field == "eta"
    with pytest.raises(ConfigError):
        check_impedance_eta(2.0, 440.0, 8e4, 0.005, 0.3, realisation="bogus")
