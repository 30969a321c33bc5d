"""Nonlinear impedance force control (thesis 7.9, eqs. 7.60-7.84): equilibria and their stability.

Contact law (7.73), with the wall estimate x'_e = x_e + dx_e and eps' = x'_e - x::

    m eps'' + b eps' + k eps' (1 - f_d / f_e) + f_d - f_e = 0,      f_e = k_e (x - x_e) > 0.

Substituting eps' = dx_e - f_e / k_e (dx_e constant) and multiplying by -k_e / m gives the force
equation (the corrected (7.76); the printed right-hand side has ``f_d`` where ``k f_d`` belongs)::

    f'' + (b/m) f' + ((k + k_e)/m) f + k k_e f_d dx_e / (m f) = (k k_e dx_e + (k + k_e) f_d) / m.

Equilibria (7.69): f = f_d and f = k_eff dx_e with k_eff = k k_e / (k + k_e) (analytic). With
g(f) = ((k + k_e) f + k k_e f_d dx_e / f) / m the linearisation is s^2 + (b/m) s + g'(f*), so an
equilibrium is (locally, asymptotically) stable iff b/m > 0 and g'(f*) > 0:

    at f = f_d:           g' = ((k + k_e) - k k_e dx_e / f_d) / m > 0   <=>  dx_e < f_d / k_eff  (7.80)
    at f = k_eff dx_e:    g' = ((k + k_e)/m)(1 - f_d / (k_eff dx_e)) > 0 <=>  dx_e > f_d / k_eff  (7.82)
                          (a contact force only if dx_e > 0).

At dx_e = f_d / k_eff the two equilibria meet and exchange stability (transcritical bifurcation).
Free space (7.67)/(7.70): m eps'' + b eps' + k eps' + f_d = 0 has steady state
x = x_e + dx_e + f_d / k, inside the wall (contact is made) iff dx_e > -f_d / k (7.72).
Together: -f_d/k < dx_e < f_d/k_eff (7.83) is the window in which contact is made and the desired
equilibrium f_d is the stable one. Because k_eff < k, the user-checkable (7.84)
-f_d/k < dx_e < f_d/k lies inside it (conservative). These are *local* statements: they say
nothing about the impact transient on first contact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np

from firmware_py.errors import check_finite, check_positive


def k_eff(k, ke) -> float:
    """Series stiffness of the impedance spring and the environment, k k_e / (k + k_e)."""
    return k * ke / (k + ke)


def force_rhs(f, fdot, m, b, k, ke, fd, dxe) -> float:
    """f'' of the corrected (7.76)."""
    return ((k * ke * dxe + (k + ke) * fd) - (k + ke) * f - k * ke * fd * dxe / f) / m - (b / m) * fdot


def printed_776_rhs_residual(f, m, b, k, ke, fd, dxe) -> float:
    """Static residual of (7.76) as printed (right-hand side (f_d + k k_e dx_e + f_d k_e)/m).
    Nonzero at f = f_d unless k = 1: the printed equation is a misprint."""
    return ((fd + k * ke * dxe + fd * ke) - (k + ke) * f - k * ke * fd * dxe / f) / m


def stiffness_derivative(f, m, k, ke, fd, dxe) -> float:
    """g'(f) = ((k + k_e) - k k_e f_d dx_e / f^2) / m (the linearised 'spring' at f)."""
    return ((k + ke) - (k * ke * fd * dxe / f) / f) / m


@dataclass
class Equilibrium:
    name: str
    force: float
    feasible: bool          # a contact force (f > 0)
    stable: bool            # locally asymptotically stable (meaningful when feasible)
    stiffness: float        # g'(f*)
    eigenvalues: list

    def as_dict(self):
        d = asdict(self)
        d["eigenvalues"] = [[float(np.real(z)), float(np.imag(z))] for z in self.eigenvalues]
        return d


def equilibria(k, ke, fd, dxe, m=1.0, b=200.0):
    """Both equilibria of the contact force equation with their local stability (analytic)."""
    k, ke, fd = check_positive("k", k), check_positive("ke", ke), check_positive("fd", fd)
    m, b = check_positive("m", m), check_positive("b", b)
    dxe = check_finite("dxe", dxe)
    out = []
    for name, f in (("desired f_e = f_d", fd), ("spurious f_e = k_eff*dxe", k_eff(k, ke) * dxe)):
        if f == 0.0:
            out.append(Equilibrium(name, f, False, False, math.nan, []))
            continue
        # closed forms of g'(f*) (no f^2 under/overflow); equal to stiffness_derivative(f*)
        if f == fd:
            g = ((k + ke) - k * ke * dxe / fd) / m
        else:
            g = ((k + ke) / m) * (1.0 - fd / (k_eff(k, ke) * dxe))
        eig = np.roots([1.0, b / m, g]) if math.isfinite(g) else []   # g = -inf: f* ~ 0
        out.append(Equilibrium(name, float(f), bool(f > 0.0), bool(g > 0.0 and b / m > 0.0),
                               float(g), list(eig)))
    return out


def contact_condition(k, fd, dxe) -> bool:
    """(7.72): the free-space law drives the tool into the wall iff dx_e > -f_d / k."""
    return dxe > -fd / k


@dataclass
class NonlinearVerdict:
    verdict: str            # "tracks_fd" | "no_contact" | "wrong_force" | "bifurcation"
    ok: bool
    k_eff: float
    contact_bound: float    # -f_d/k
    bifurcation_dxe: float  # f_d/k_eff (upper bound of 7.83)
    user_bound: float       # f_d/k (upper bound of 7.84, conservative)
    contact: bool
    steady_force: float | None
    equilibria: list
    explanation: str

    def as_dict(self):
        d = asdict(self)
        d["equilibria"] = [e.as_dict() for e in self.equilibria]
        return d


def analyse(k, ke, fd, dxe, m=1.0, b=200.0) -> NonlinearVerdict:
    eqs = equilibria(k, ke, fd, dxe, m, b)
    ke_ = k_eff(k, ke)
    bif = fd / ke_
    contact = contact_condition(k, fd, dxe)
    rel = abs(dxe - bif) <= 1e-12 * max(abs(bif), 1e-300)
    if not contact:
        verdict, ok, f_ss = "no_contact", False, None
        expl = (f"dxe = {dxe:.6g} <= -fd/k = {-fd / k:.6g}: the free-space steady state "
                f"x = x_e + dxe + fd/k is outside the wall; contact is never made (7.72)")
    elif rel:
        verdict, ok, f_ss = "bifurcation", False, fd
        expl = (f"dxe = fd/k_eff = {bif:.6g}: both equilibria coincide; not asymptotically "
                f"stable (transcritical bifurcation)")
    elif dxe < bif:
        verdict, ok, f_ss = "tracks_fd", True, fd
        expl = (f"-fd/k = {-fd / k:.6g} < dxe = {dxe:.6g} < fd/k_eff = {bif:.6g} (7.83): "
                f"f_e = f_d is the stable equilibrium")
        if dxe > 0:
            expl += (f"; the spurious equilibrium f_e = k_eff*dxe = {ke_ * dxe:.6g} is a saddle "
                     f"(forces starting below it fall out of contact)")
    else:
        verdict, ok, f_ss = "wrong_force", False, ke_ * dxe
        expl = (f"dxe = {dxe:.6g} > fd/k_eff = {bif:.6g}: f_e = f_d is unstable and the force "
                f"settles at k_eff*dxe = {ke_ * dxe:.6g} (7.82)")
    return NonlinearVerdict(verdict, ok, ke_, -fd / k, bif, fd / k, contact, f_ss, eqs, expl)


# --------------------------------------------------------------------------------------------
# Time-domain checks (in the x coordinate, independent of the force-equation algebra)
# --------------------------------------------------------------------------------------------
def contact_accel(x, xdot, m, b, k, ke, fd, xe, dxe):
    """x'' from (7.73) in contact (f_e = k_e (x - x_e) > 0)."""
    f = ke * (x - xe)
    eps = xe + dxe - x
    return (-b * xdot + k * eps * (1.0 - fd / f) + fd - f) / m


def free_accel(x, xdot, m, b, k, fd, xe, dxe):
    """x'' from the free-space law (7.67): m eps'' + b eps' + k eps' + f_d = 0."""
    eps = xe + dxe - x
    return (-b * xdot + k * eps + fd) / m


def simulate_contact(m, b, k, ke, fd, dxe, f0, v0=0.0, t_end=5.0, xe=0.0):
    """Integrate (7.73) from contact force f0 > 0; stops if contact is lost (f_e <= 0).
    Returns (t, f_e) arrays and whether contact was kept."""
    def rhs(t, s):
        return [s[1], contact_accel(s[0], s[1], m, b, k, ke, fd, xe, dxe)]

    def lost(t, s):
        return s[0] - xe - 1e-12 * max(1.0, abs(xe))
    lost.terminal = True
    lost.direction = -1
    from scipy.integrate import solve_ivp   # the lab's ODE check ([lab] extra)

    sol = solve_ivp(rhs, (0.0, t_end), [xe + f0 / ke, v0], method="LSODA", rtol=1e-9,
                    atol=1e-13, events=lost)
    return sol.t, ke * (sol.y[0] - xe), sol.status != 1


def simulate_free_space(m, b, k, ke, fd, dxe, x0, t_end=5.0, xe=0.0):
    """Free-space law from rest at x0 < x_e; returns (contact_made, final x)."""
    def rhs(t, s):
        return [s[1], free_accel(s[0], s[1], m, b, k, fd, xe, dxe)]

    def touch(t, s):
        return s[0] - xe
    touch.terminal = True
    touch.direction = 1
    from scipy.integrate import solve_ivp   # the lab's ODE check ([lab] extra)

    sol = solve_ivp(rhs, (0.0, t_end), [x0, 0.0], method="LSODA", rtol=1e-10, atol=1e-13,
                    events=touch)
    return sol.status == 1, float(sol.y[0, -1])
