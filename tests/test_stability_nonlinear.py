"""Nonlinear impedance (thesis 7.9): equilibria, local stability, bifurcation, contact condition.

Ranges: k 10-1e4 N/m, k_e 1e3-1e6 N/m, f_d 0.1-100 N, dx_e within +-5 f_d/k_eff; m 0.1-10,
b chosen from the damping ratio. Time-domain checks integrate (7.73) in the x coordinate, so
they do not reuse the force-equation algebra they check.
"""
import math

import numpy as np
import pytest
from hypothesis import assume, given, strategies as st

from firmware_py.errors import ConfigError
from firmware_py.stability.nonlinear import (
    analyse, contact_accel, contact_condition, equilibria, force_rhs, k_eff,
    printed_776_rhs_residual, simulate_contact, simulate_free_space, stiffness_derivative)

pytestmark = pytest.mark.stability


def logu(lo, hi):
    return st.floats(math.log(lo), math.log(hi)).map(lambda v: min(max(math.exp(v), lo), hi))


env = st.tuples(logu(10, 1e4), logu(1e3, 1e6), logu(0.1, 100))      # k, k_e, f_d
rel_dxe = st.floats(-5.0, 5.0)                                        # dx_e in units of f_d/k_eff


@given(env, rel_dxe, logu(0.1, 10), logu(1.0, 1e4))
def test_both_equilibria_solve_the_force_equation(e, rd, m, b):
    k, ke, fd = e
    dxe = rd * fd / k_eff(k, ke)
    assume(abs(rd) > 1e-6)
    for eq in equilibria(k, ke, fd, dxe, m, b):
        f = eq.force
        scale = (k + ke) * abs(f) + k * ke * fd * abs(dxe) / abs(f) + k * ke * abs(dxe) + (k + ke) * fd
        assert abs(force_rhs(f, 0.0, m, b, k, ke, fd, dxe)) * m <= 1e-12 * scale
        # ... and the static contact law (7.73) in the x coordinate
        x = f / ke
        assert abs(contact_accel(x, 0.0, m, b, k, ke, fd, 0.0, dxe)) * m <= 1e-12 * scale


@given(env, rel_dxe, logu(0.1, 10), logu(1.0, 1e4))
def test_local_stability_conditions(e, rd, m, b):
    """f = f_d stable iff dxe < f_d/k_eff (7.80); f = k_eff dxe stable iff dxe > f_d/k_eff
    (7.82), and a contact force iff dxe > 0."""
    k, ke, fd = e
    bif = fd / k_eff(k, ke)
    assume(abs(rd - 1.0) > 1e-6 and abs(rd) > 1e-6)
    dxe = rd * bif
    des, spur = equilibria(k, ke, fd, dxe, m, b)
    assert des.feasible and des.stable == (dxe < bif)
    assert spur.feasible == (dxe > 0)
    if spur.feasible:
        assert spur.stable == (dxe > bif)
    # linearisation: eigenvalues of s^2 + (b/m) s + g' in the left half plane iff stable
    for eq in (des, spur):
        if eq.feasible:
            assert (max(np.real(eq.eigenvalues)) < 0) == eq.stable


@given(env, rel_dxe)
def test_linearisation_matches_numerical_derivative(e, rd):
    k, ke, fd = e
    dxe = rd * fd / k_eff(k, ke)
    assume(abs(rd) > 1e-3)
    for eq in equilibria(k, ke, fd, dxe):
        if not eq.feasible:
            continue
        f, h = eq.force, 1e-6 * eq.force
        num = -(force_rhs(f + h, 0, 1.0, 1.0, k, ke, fd, dxe) - force_rhs(f - h, 0, 1.0, 1.0, k, ke, fd, dxe)) / (2 * h)
        g = stiffness_derivative(f, 1.0, k, ke, fd, dxe)
        assert abs(num - g) <= 1e-5 * ((k + ke) + abs(g))


@given(env)
def test_transcritical_bifurcation_at_fd_over_keff(e):
    k, ke, fd = e
    bif = fd / k_eff(k, ke)
    below = equilibria(k, ke, fd, bif * (1 - 1e-6))
    above = equilibria(k, ke, fd, bif * (1 + 1e-6))
    assert below[0].stable and not below[1].stable
    assert not above[0].stable and above[1].stable
    at = equilibria(k, ke, fd, bif)
    assert abs(at[0].force - at[1].force) <= 1e-12 * fd          # equilibria coincide
    assert analyse(k, ke, fd, bif).verdict == "bifurcation"


@given(env, rel_dxe)
def test_verdicts_follow_the_bounds(e, rd):
    k, ke, fd = e
    bif = fd / k_eff(k, ke)
    dxe = rd * bif
    assume(abs(rd - 1) > 1e-9 and abs(dxe + fd / k) > 1e-9 * bif)
    v = analyse(k, ke, fd, dxe)
    if dxe <= -fd / k:
        assert v.verdict == "no_contact" and not v.ok
    elif dxe < bif:
        assert v.verdict == "tracks_fd" and v.ok and v.steady_force == fd
    else:
        assert v.verdict == "wrong_force" and v.steady_force == pytest.approx(k_eff(k, ke) * dxe)


@given(env)
def test_user_bound_784_is_inside_783(e):
    k, ke, fd = e
    assert fd / k < fd / k_eff(k, ke)


# ---------------------------------------------------------------------------------------------
# Time domain, x coordinate (7.73) with f_e = k_e (x - x_e)
# ---------------------------------------------------------------------------------------------
@given(logu(100, 3000), logu(1e4, 2e5), logu(1, 50), st.floats(0.05, 0.9),
       st.sampled_from([-1.0, 1.0]))
def test_contact_converges_to_fd_inside_the_window(k, ke, fd, frac, side):
    m = 1.0
    b = 1.5 * math.sqrt(m * (k + ke))          # damping ratio ~0.75 of the contact dynamics
    bif = fd / k_eff(k, ke)
    dxe = frac * bif if side > 0 else -frac * fd / k
    des = equilibria(k, ke, fd, dxe, m, b)[0]
    slowest = min(-np.real(des.eigenvalues))
    # start 10% above f_d (for dxe > 0 the saddle k_eff dxe lies below f_d)
    t, f, kept = simulate_contact(m, b, k, ke, fd, dxe, f0=1.1 * fd, t_end=25.0 / slowest)
    assert kept
    assert abs(f[-1] - fd) < 1e-3 * fd


@given(logu(100, 3000), logu(1e4, 2e5), logu(1, 50), st.floats(1.2, 3.0))
def test_contact_settles_at_keff_dxe_beyond_the_bifurcation(k, ke, fd, over):
    """Beyond f_d/k_eff the force leaves f_d and settles at the spurious equilibrium."""
    m = 1.0
    b = 1.5 * math.sqrt(m * (k + ke))
    keff = k_eff(k, ke)
    dxe = over * fd / keff
    spur = equilibria(k, ke, fd, dxe, m, b)[1]
    slowest = min(-np.real(spur.eigenvalues))
    t, f, kept = simulate_contact(m, b, k, ke, fd, dxe, f0=1.05 * fd, t_end=30.0 / slowest)
    assert kept
    assert abs(f[-1] - keff * dxe) < 1e-3 * keff * dxe


@given(logu(100, 3000), logu(1e4, 2e5), logu(1, 50), st.floats(-3.0, 1.0))
def test_free_space_contact_iff_dxe_above_minus_fd_over_k(k, ke, fd, rel):
    """(7.72), with an overdamped free-space impedance started at rest outside the wall."""
    m = 1.0
    b = 3.0 * math.sqrt(m * k)                  # overdamped: no overshoot
    dxe = rel * fd / k
    assume(abs(rel + 1.0) > 0.05)
    made, xf = simulate_free_space(m, b, k, ke, fd, dxe, x0=-0.05 - 2 * fd / k, t_end=60 * b / k)
    assert made == contact_condition(k, fd, dxe) == (dxe > -fd / k)


# ---------------------------------------------------------------------------------------------
# The thesis's numbers, and statements that are false
# ---------------------------------------------------------------------------------------------
def test_thesis_polishing_numbers():
    k, ke, fd = 500.0, 5e4, 10.0
    assert fd / k == pytest.approx(0.02)                       # "-f_d/k = -10/500 = -0.02 m"
    assert k_eff(k, ke) * 0.03 == pytest.approx(14.85, abs=0.01)  # "f_e = k_eff dxe = 14.85 N"
    assert analyse(k, ke, fd, 0.010).verdict == "tracks_fd"
    assert analyse(k, ke, fd, 0.030).verdict == "wrong_force"
    assert analyse(k, ke, fd, -0.025).verdict == "no_contact"
    for d in (-0.008, -0.005, -0.001):
        assert analyse(k, ke, fd, d).verdict == "tracks_fd"


def test_false_fd_over_keff_is_25_2_mm():
    """7.9.5.2 quotes f_d/k_eff = 25.2 mm; with f_d = 10, k = 500, k_e = 5e4 (the same section's
    numbers, which reproduce its 14.85 N) it is 20.2 mm."""
    bif = 10.0 / k_eff(500.0, 5e4)
    assert bif == pytest.approx(0.0202, abs=1e-4)
    assert abs(bif - 0.0252) > 4e-3
    # a wall error between the two (e.g. 22 mm) already gives the wrong force
    assert analyse(500.0, 5e4, 10.0, 0.022).verdict == "wrong_force"


def test_false_printed_776_and_768():
    k, ke, fd = 500.0, 5e4, 10.0
    # printed (7.76): f_e = f_d is not an equilibrium unless k = 1
    assert abs(printed_776_rhs_residual(fd, 1.0, 200.0, k, ke, fd, 0.01)) > 1.0
    assert abs(printed_776_rhs_residual(fd, 1.0, 200.0, 1.0, ke, fd, 0.01)) < 1e-9
    # printed (7.68) f^2 - (f_d + k eps) f - k eps f_d = 0 does not have the roots (7.69);
    # multiplying the steady state by f_e gives + k eps f_d
    eps = 0.004
    printed = np.roots([1.0, -(fd + k * eps), -k * eps * fd])
    correct = np.roots([1.0, -(fd + k * eps), k * eps * fd])
    assert not np.allclose(sorted(printed.real), sorted([fd, k * eps]))
    assert np.allclose(sorted(correct.real), sorted([fd, k * eps]))


def test_false_fd_equilibrium_is_guaranteed():
    """7.9.1: 'f_e = k eps needs k_e = -k, physically impossible, so f_e = f_d is guaranteed'.
    With the wall estimated 30 mm inside the wall the force settles at 14.85 N instead."""
    k, ke, fd = 500.0, 5e4, 10.0
    b = 1.5 * math.sqrt(k + ke)
    t, f, kept = simulate_contact(1.0, b, k, ke, fd, 0.03, f0=fd * 1.01, t_end=5.0)
    assert kept and f[-1] == pytest.approx(14.85, abs=0.01)


def test_bad_input_is_named():
    with pytest.raises(ConfigError) as e:
        analyse(500.0, 5e4, 0.0, 0.01)
    assert e.value.field == "fd"
    with pytest.raises(ConfigError) as e:
        analyse(500.0, 5e4, 10.0, math.nan)
    assert e.value.field == "dxe"
    with pytest.raises(ConfigError) as e:
        analyse(-1.0, 5e4, 10.0, 0.01)
    assert e.value.field == "k"
