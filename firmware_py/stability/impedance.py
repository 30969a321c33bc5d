"""Stability of the robust adaptive impedance controller (thesis 8.2, eqs. 8.14-8.32, 8.41).

Contact space, force-controlled direction, stiffness gain k = 0 (8.14), flat wall at x_e,
environment f_e = k_e (x - x_e) (so contact means x > x_e), desired force f_d, estimated wall
x'_e = x_e + dx_e with its motion taken as zero. The controller computes the acceleration
command (8.41, force-control branch, i.e. (8.17) solved for x'')::

    V = x''_e' + (f_d - f_e + b (e_dot' + Omega)) / m,     e' = x'_e - x,  e_dot' = -x_dot
      = (f_d - f_e - b x_dot + b Omega) / m

and adapts Omega once per sample period lambda from the previous sample's force error (8.18)::

    Omega(t_n) = Omega(t_{n-1}) + eta (f_d - f_e(t_{n-1})) / b.

Sign: Omega enters V with the sign of +b Omega in (8.17) *written in e' = x'_e - x*; moved into
the x coordinate that is m x'' + b x' = f_d - f_e + b Omega. Writing instead the "literal"
m x'' + b x' + b Omega = f_d - f_e (the "+ b Omega" of (8.17) pasted next to (8.16), which is in
x) together with the "+ eta (f_d - f_e)/b" update is positive feedback: unstable for every
eta > 0 (see :func:`impedance_accel_x_form_literal` and docs/stability.md).

All three realisations below depend on the parameters only through the dimensionless
p = b lambda / m, a = k_e lambda / b and eta (state y = x - x*, w = lambda x', omega = lambda
Omega, time in units of lambda). They differ in which terms of V are sampled (held over the
period by a zero-order hold); Omega is always held:

``continuous_impedance``  f_e and x' act continuously; only Omega is sampled. This is the
                          model behind the thesis's analysis (8.19)-(8.32).
``sampled_impedance``     the whole law V is computed at the sample instants from the sampled
                          f_e and x' and held: x'' = V_n. This is what the executive runs
                          (8.39)-(8.42) with an ideal inner robust position loop.
``sampled_force``         the damping b x' acts continuously (e.g. a physical or analog
                          damper) but f_e and Omega are sampled.

Labels used in this package: *analytic* (derived in closed form), *exact* (exact for the stated
discrete-time model, computed from its loop matrix), *empirical* (observed over a stated
parameter range by search and by the property tests, not proven).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, asdict

import numpy as np

from firmware_py.errors import ConfigError, check_positive, check_choice
from firmware_py.stability.roots import bisect
from firmware_py.stability.routh import (Quad, charpoly3, is_hurwitz,
                                         jury_cubic_conditions_shifted, positive_set_of_polys,
                                         routh_array)

REALISATIONS = ("continuous_impedance", "sampled_impedance", "sampled_force")
#: The realisation the firmware executive implements (impedance law computed each tick).
IMPLEMENTED = "sampled_impedance"

# (force term held, velocity term held) per realisation; Omega is always held.
_HELD = {
    "continuous_impedance": (False, False),
    "sampled_force": (True, False),
    "sampled_impedance": (True, True),
}

#: eta below this is treated as 0 when searching for the boundary (resolution of eta*).
ETA_RESOLUTION = 1e-9


# --------------------------------------------------------------------------------------------
# The control law (the single place where the sign of Omega lives)
# --------------------------------------------------------------------------------------------
def impedance_accel(f_d, f_e, xdot, omega, m, b, xe_dot=0.0, xe_ddot=0.0):
    """Contact-space acceleration command (8.41, force control, k = 0).

    V = x_e'' + (f_d - f_e + b (e_dot' + Omega)) / m with e_dot' = x_e' - x'. The wall motion
    (x_e', x_e'') is unknown to the controller and defaults to zero, which is what Omega
    compensates: at a moving wall the steady state needs b Omega = m x_e'' + b x_e'.
    """
    e_dot = xe_dot - xdot
    return xe_ddot + (f_d - f_e + b * (e_dot + omega)) / m


def impedance_accel_x_form_literal(f_d, f_e, xdot, omega, m, b, xe_dot=0.0, xe_ddot=0.0):
    """The sign trap, kept only to test against: m x'' + b x' + b Omega = f_d - f_e, i.e. the
    "+ b Omega" of (8.17) read in the x coordinate of (8.16). With the "+" update (8.18) this is
    positive feedback and unstable for every eta > 0. Never use it in a controller."""
    return xe_ddot + (f_d - f_e + b * (xe_dot - xdot) - b * omega) / m


def omega_update(omega, f_d, f_e_prev, eta, b):
    """(8.18): Omega(t) = Omega(t - lambda) + eta (f_d - f_e)(t - lambda) / b."""
    return omega + eta * (f_d - f_e_prev) / b


# --------------------------------------------------------------------------------------------
# Taylor-approximated analysis (8.26)-(8.32), analytic
# --------------------------------------------------------------------------------------------
def taylor_bound(m, b, lam) -> float:
    """(8.32): 0 < eta < b lambda / (b lambda + m). Analytic for the cubic (8.29), which comes
    from a first-order Taylor expansion e^{-lambda s} ~ 1 - lambda s of the delay."""
    return b * lam / (b * lam + m)


def half_sample_bound(realisation, m, b, ke, lam) -> float:
    """Taylor bound with the zero-order holds' half-sample delays folded into the parameters
    (a closed-form *sufficient* condition; conservative over the whole WIDE test range, tight
    as b lambda/m -> 0 and, for ``sampled_impedance``, as b lambda/m -> 2; empirical):

        eta < b_eff lambda / (b_eff lambda + m_eff),
        b_eff = b - k_e lambda / 2   if f_e is sampled (k_e x(t - lambda/2) ~ k_e x - k_e lambda/2 x'),
        m_eff = m - b lambda / 2     if x' is sampled  (b x'(t - lambda/2) ~ b x' - b lambda/2 x'').

    b_eff > 0 and m_eff > 0 are exactly the inner-loop conditions of ``sampled_impedance``
    (k_e lambda/b < 2, b lambda/m < 2). Returns 0.0 when either is <= 0."""
    check_choice("realisation", realisation, REALISATIONS)
    hold_f, hold_v = _HELD[realisation]
    b_eff = b - ke * lam / 2.0 if hold_f else b
    m_eff = m - b * lam / 2.0 if hold_v else m
    if b_eff <= 0.0 or m_eff <= 0.0:
        return 0.0
    return b_eff * lam / (b_eff * lam + m_eff)


def thesis_simulation_expression(b, ke, lam) -> float:
    """The expression b / (k_e lambda) quoted as 'the bound' in 8.2.5. It is not a stability
    bound of any realisation (tests record counterexamples in both directions)."""
    return b / (ke * lam)


def taylor_cubic(m, b, ke, lam, eta, sign: int = +1) -> np.ndarray:
    """Coefficients of (8.29), highest power first.

    Derivation: with the correct sign the force error eps = f_d - f_e obeys (8.28),
        m s^2 + b s + k_e + sign k_e eta e^{-lambda s} / (1 - e^{-lambda s}) = 0,
    (``sign = +1``; ``-1`` is the flipped, positive-feedback law). Replace e^{-lambda s} by
    1 - lambda s in the numerator and 1 - e^{-lambda s} by lambda s, multiply by lambda s:
        lambda m s^3 + b lambda s^2 + k_e lambda (1 - sign eta) s + sign k_e eta = 0.
    """
    return np.array([lam * m, b * lam, ke * lam * (1.0 - sign * eta), sign * ke * eta])


def taylor_routh(m, b, ke, lam, eta, sign: int = +1) -> dict:
    """The Routh-Hurwitz array (8.30) of the cubic and its two conditions (8.31).

    c1 = (b lambda * k_e lambda (1 - eta) - lambda m * k_e eta) / (b lambda) > 0 and
    c0 = k_e eta > 0; with m, b, lambda, k_e > 0 these are 0 < eta < b lambda / (b lambda + m).
    """
    coeffs = taylor_cubic(m, b, ke, lam, eta, sign)
    arr = routh_array(coeffs)
    c1 = (coeffs[1] * coeffs[2] - coeffs[0] * coeffs[3]) / coeffs[1]
    return {"coeffs": coeffs, "routh": arr, "c1": c1, "c0": coeffs[3],
            "hurwitz": is_hurwitz(coeffs)}


# --------------------------------------------------------------------------------------------
# Exact discrete-time loop
# --------------------------------------------------------------------------------------------
def phi1(A) -> np.ndarray:
    """phi1(A) = int_0^1 exp(A tau) d tau = sum_k A^k / (k+1)! for a small square matrix, by
    scaling and squaring with phi1(2X) = phi1(X) (I + X phi1(X) / 2). exp(A) - I = A phi1(A)
    then carries full relative accuracy even when A is small (no I + small - I)."""
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    I = np.eye(n)
    nrm = float(np.max(np.sum(np.abs(A), axis=1)))
    s = max(0, int(math.ceil(math.log2(nrm / 0.25)))) if nrm > 0.25 else 0
    X = A / (2.0 ** s)
    term = I.copy()
    P = I.copy()
    for k in range(1, 20):          # ||X|| <= 1/4: 1/4^19/20! is far below rounding
        term = term @ X / (k + 1)
        P = P + term
    for _ in range(s):
        P = P @ (I + 0.5 * (X @ P))
        X = 2.0 * X
    return P


def _law_partials(law, m, b):
    """Partial derivatives of the (linear) law V(f_d, f_e, x', Omega) by exact evaluation."""
    v0 = law(0.0, 0.0, 0.0, 0.0, m, b)
    return (law(0.0, 1.0, 0.0, 0.0, m, b) - v0,   # dV/df_e
            law(0.0, 0.0, 1.0, 0.0, m, b) - v0,   # dV/dx'
            law(0.0, 0.0, 0.0, 1.0, m, b) - v0)   # dV/dOmega


class ImpedanceLoop:
    """The sampled closed loop of one realisation, state s_n = [y, w, omega] at t_n with
    y = x - x*, w = lambda x', omega = lambda Omega (x* = x_e + f_d/k_e, Omega* = 0), time in
    units of lambda: s_{n+1} = P s_n.

    The loop matrix is built from the control law and the update functions themselves (their
    partial derivatives), then sampled exactly (zero-order hold) with a matrix exponential, so
    whatever sign the law has, the analysis has. Internally it keeps M = P - I, computed without
    forming I + (small), so that slow loops (roots clustered at z = 1, small b lambda / m) keep
    their accuracy; stability is decided on log|1 + mu| for the eigenvalues mu of M.
    """

    def __init__(self, realisation, m, b, ke, lam, *, law=impedance_accel, update=omega_update):
        check_choice("realisation", realisation, REALISATIONS)
        self.realisation = realisation
        self.m, self.b, self.ke, self.lam = (check_positive("m", m), check_positive("b", b),
                                             check_positive("ke", ke), check_positive("lam", lam))
        self.law, self.update = law, update
        self.p = self.b * self.lam / self.m
        self.a = self.ke * self.lam / self.b
        gf, gv, gw = _law_partials(law, self.m, self.b)
        lam2 = self.lam * self.lam
        # d w / d tau = c_y y + c_w w + c_o omega   (tau = t / lambda)
        c_y, c_w, c_o = lam2 * gf * self.ke, self.lam * gv, self.lam * gw
        hold_f, hold_v = _HELD[realisation]
        Ac = np.array([[0.0, 1.0],
                       [0.0 if hold_f else c_y, 0.0 if hold_v else c_w]])
        Psi = phi1(Ac)                       # int_0^1 exp(Ac tau) d tau
        Gam = Psi[:, 1]                      # ZOH input vector (input enters w' only)
        held = np.array([c_y if hold_f else 0.0, c_w if hold_v else 0.0, c_o])
        M0 = np.zeros((3, 3))
        M0[:2, :2] = Ac @ Psi                # exp(Ac) - I
        M0[:2, :] += np.outer(Gam, held)
        self._M0 = M0
        self._cont_A = Ac

    # --- Omega row -------------------------------------------------------------------------
    def _omega_row(self, eta):
        u0 = self.update(0.0, 0.0, 0.0, eta, self.b)
        du_df = self.update(0.0, 0.0, 1.0, eta, self.b) - u0     # dOmega+/df_e
        du_do = self.update(1.0, 0.0, 0.0, eta, self.b) - u0     # dOmega+/dOmega
        return np.array([self.lam * du_df * self.ke, 0.0, du_do - 1.0])

    def matrix_minus_identity(self, eta) -> np.ndarray:
        M = self._M0.copy()
        M[2, :] = self._omega_row(eta)
        return M

    def matrix(self, eta) -> np.ndarray:
        """The loop matrix P (s_{n+1} = P s_n)."""
        return self.matrix_minus_identity(eta) + np.eye(3)

    def eigenvalues(self, eta) -> np.ndarray:
        return 1.0 + np.linalg.eigvals(self.matrix_minus_identity(eta))

    @staticmethod
    def _log_modulus(mu) -> np.ndarray:
        """log|1 + mu| without cancellation."""
        mu = np.asarray(mu)
        with np.errstate(divide="ignore"):       # mu = -1 (a root at z = 0) gives -inf
            return 0.5 * np.log1p(2.0 * mu.real + (mu.real * mu.real + mu.imag * mu.imag))

    def growth(self, eta) -> float:
        """log of the spectral radius: < 0 stable, > 0 unstable (accurate near 0)."""
        return float(np.max(self._log_modulus(np.linalg.eigvals(self.matrix_minus_identity(eta)))))

    def rho(self, eta) -> float:
        """Spectral radius of the loop matrix (exact for this model)."""
        return math.exp(self.growth(eta))

    def inner_growth(self) -> float:
        return float(np.max(self._log_modulus(np.linalg.eigvals(self._M0[:2, :2]))))

    def inner_stable(self) -> bool:
        return self.inner_growth() < 0.0

    # --- boundary -------------------------------------------------------------------------
    def eta_star(self, eta_max: float = 1e3) -> float:
        """sup{eta' : rho(eta) < 1 for all 0 < eta < eta'} from the spectral radius: geometric
        scan for the first unstable eta, then bisection on log rho(eta). Returns 0.0 when
        the loop is unstable for every eta >= ETA_RESOLUTION (inner loop unstable, or positive
        feedback) and ``math.inf`` if no instability is found up to ``eta_max``."""
        if not self.inner_stable():
            return 0.0

        def root(lo, hi):
            return bisect(self.growth, lo, hi)

        # The stable set is one interval (0, eta*) when the inner loop is stable (checked by
        # the Jury-interval test over the whole parameter range), so the first unstable point of
        # any grid brackets eta*.
        prev = None
        for g in np.geomspace(ETA_RESOLUTION, 8.0, 49):
            if self.growth(g) >= 0.0:
                return 0.0 if prev is None else root(prev, g)
            prev = g
        hi = 8.0
        while hi < eta_max:
            lo, hi = hi, min(2.0 * hi, eta_max)
            for g in np.linspace(lo, hi, 33)[1:]:
                if self.growth(g) >= 0.0:
                    return root(prev, g)
                prev = g
        return math.inf

    def stable_intervals_jury(self, upper: float = 8.0):
        """All eta-intervals in (0, upper) where the loop is Schur stable, from the Jury
        conditions on the characteristic polynomial (its coefficients are affine in eta: only
        the Omega row depends on eta). Independent of any eigenvalue computation."""
        c0 = charpoly3(self.matrix_minus_identity(0.0))
        c1 = charpoly3(self.matrix_minus_identity(1.0)) - c0
        d2, d1, d0 = (Quad(c0[i], c1[i]) for i in (1, 2, 3))
        return positive_set_of_polys(jury_cubic_conditions_shifted(d2, d1, d0), upper)

    def eta_star_jury(self, upper: float = 8.0) -> float:
        iv = self.stable_intervals_jury(upper)
        if iv and iv[0][0] == 0.0:
            return iv[0][1] if iv[0][1] < upper else math.inf
        return 0.0

    def continuous_rate(self) -> float:
        """Largest |eigenvalue| of the continuous part, per unit of lambda (for step sizing)."""
        return float(np.max(np.abs(np.linalg.eigvals(self._cont_A))))


def loop(realisation, m, b, ke, lam, **kw) -> ImpedanceLoop:
    return ImpedanceLoop(realisation, m, b, ke, lam, **kw)


def exact_eta_star(realisation, m, b, ke, lam, **kw) -> float:
    """Exact stability interval (0, eta*) of the sampled loop (spectral-radius method)."""
    return ImpedanceLoop(realisation, m, b, ke, lam, **kw).eta_star()


# --------------------------------------------------------------------------------------------
# Closed forms (analytic)
# --------------------------------------------------------------------------------------------
def sampled_impedance_charpoly(p, a, eta) -> np.ndarray:
    """Characteristic polynomial of the ``sampled_impedance`` loop in closed form
    (p = b lambda/m, a = k_e lambda/b):
        z^3 + ((a+2)p/2 - 3) z^2 + (a eta p/2 - 2p + 3) z + (a eta p - a p + 2p - 2)/2."""
    return np.array([1.0, ((a + 2.0) * p - 6.0) / 2.0, (a * eta * p - 4.0 * p + 6.0) / 2.0,
                     (a * eta * p - a * p + 2.0 * p - 2.0) / 2.0])


def sampled_impedance_eta_star_closed_form(p, a) -> float:
    """Analytic eta* of the ``sampled_impedance`` loop from the Jury conditions of
    :func:`sampled_impedance_charpoly`:

    P(1) = a eta p > 0;  -P(-1) = 4 (2 - p) > 0;  |a0| < 1 gives eta < 1 + (4 - 2p)/(a p)
    (and eta > 1 - 2/a); |b0| > |b2| gives Q(eta) < 0 and R(eta) < 0 with
        Q = a p eta^2 + (4 + 2p - 3 a p) eta + 2p (a - 2),
        R = a^2 p eta^2 + (6 a p - 12 a - a^2 p) eta - 4 (a - 2)(p - 2).
    For p < 2 and a < 2 both quadratics are negative at eta = 0, so eta* is the least of their
    positive roots and 1 + (4 - 2p)/(a p). For small p, eta* = p (1 - a/2) + O(p^2).
    Returns 0.0 when p >= 2 or a >= 2 (inner loop unstable)."""
    if p >= 2.0 or a >= 2.0:
        return 0.0

    def pos_root(c2, c1, c0):
        disc = c1 * c1 - 4.0 * c2 * c0
        # c0 < 0 < c2: one positive root; use the cancellation-free form
        return (-2.0 * c0) / (c1 + math.sqrt(disc))

    eq = pos_root(a * p, 4.0 + 2.0 * p - 3.0 * a * p, 2.0 * p * (a - 2.0))
    er = pos_root(a * a * p, 6.0 * a * p - 12.0 * a - a * a * p, -4.0 * (a - 2.0) * (p - 2.0))
    e3 = 1.0 + (4.0 - 2.0 * p) / (a * p)
    return min(eq, er, e3)


def inner_loop_limits(realisation, m, b, ke, lam) -> dict:
    """Stability of the impedance loop alone (eta = 0), analytic:

    - ``continuous_impedance``: m s^2 + b s + k_e is Hurwitz for all positive values: no limit.
    - ``sampled_impedance`` (x'' = V_n held): characteristic z^2 - (2 - a p/2 - p) z
      + (1 - p + a p/2); Jury gives k_e lambda / b < 2 AND b lambda / m < 2.
    - ``sampled_force`` (m x'' + b x' = u_n held): with c = exp(-p), beta = (1 - c)/p the
      characteristic is z^2 + (a(1 - beta) - 1 - c) z + c + a(beta - c) and Jury gives
      k_e lambda / b < min(2(1 + c)/(1 + c - 2 beta), (1 - c)/(beta - c)); -> 2 as m -> 0.

    Returns {"stable", "a_max" (limit on k_e lambda/b, inf if none), "ke_max", "condition"}.
    """
    check_choice("realisation", realisation, REALISATIONS)
    p, a = b * lam / m, ke * lam / b
    if realisation == "continuous_impedance":
        a_max, cond, extra_ok = math.inf, "none (continuous m s^2 + b s + k_e is always stable)", True
    elif realisation == "sampled_impedance":
        a_max = 2.0 if p < 2.0 else 0.0
        cond = "ke*lam/b < 2 and b*lam/m < 2"
        extra_ok = p < 2.0
    else:
        c = math.exp(-p)
        beta = -math.expm1(-p) / p
        a_max = min(2.0 * (1.0 + c) / (1.0 + c - 2.0 * beta), (1.0 - c) / (beta - c))
        cond = "ke*lam/b < min(2(1+c)/(1+c-2beta), (1-c)/(beta-c)), c = exp(-b lam/m)"
        extra_ok = True
    stable = bool(extra_ok and a < a_max)
    return {"stable": stable, "a": a, "p": p, "a_max": a_max,
            "ke_max": (a_max * b / lam) if math.isfinite(a_max) else math.inf,
            "condition": cond}


# --------------------------------------------------------------------------------------------
# The thesis's continuous-time delay equation (8.28), read literally
# --------------------------------------------------------------------------------------------
def delay_equation(s, m, b, ke, lam, eta):
    """(m s^2 + b s + k_e)(1 - e^{-lambda s}) + k_e eta e^{-lambda s}: (8.28) times
    (1 - e^{-lambda s}). A neutral delay equation (s^2 multiplies a delayed term)."""
    ez = np.exp(-lam * s)
    return (m * s * s + b * s + ke) * (1.0 - ez) + ke * eta * ez


def delay_equation_root_near(k: int, m, b, ke, lam, eta, iters: int = 60) -> complex:
    """The root of (8.28) near s = 2 pi j k / lambda (Newton from the asymptotic estimate
    s ~ j w + k_e eta / (lambda (m w^2 - j b w)), w = 2 pi k / lambda). For large k its real
    part is ~ k_e eta lambda / (4 pi^2 k^2 m) > 0: (8.28) as a continuous-time equation has
    infinitely many right-half-plane roots for every eta > 0."""
    w = 2.0 * math.pi * k / lam
    s = 1j * w + ke * eta / (lam * (m * w * w - 1j * b * w))
    for _ in range(iters):
        ez = np.exp(-lam * s)
        f = (m * s * s + b * s + ke) * (1.0 - ez) + ke * eta * ez
        df = (2 * m * s + b) * (1.0 - ez) + (m * s * s + b * s + ke) * lam * ez - ke * eta * lam * ez
        step = f / df
        s = s - step
        if abs(step) <= 1e-14 * abs(s):
            break
    return complex(s)


# --------------------------------------------------------------------------------------------
# Time-domain simulation (independent of the loop matrix: RK4 on the physical equations)
# --------------------------------------------------------------------------------------------
def simulate(realisation, m, b, ke, lam, eta, n_samples, *, f_d=10.0, x_e=0.0, x0=None, v0=0.0,
             omega0=0.0, substeps=None, law=impedance_accel, update=omega_update,
             unilateral=False, step_fraction=0.1):
    """Integrate the hybrid sampled system with RK4 substeps, calling the control law and the
    update directly. Returns arrays at the sample instants: x, v, omega, f_e (length n+1).

    ``x0`` defaults to the equilibrium x* = x_e + f_d/k_e. ``unilateral=True`` sets f_e = 0
    when x < x_e (loss of contact); the linear analysis assumes contact is kept. Unless given,
    ``substeps`` makes (fastest continuous rate) * step <= ``step_fraction``.
    """
    check_choice("realisation", realisation, REALISATIONS)
    hold_f, hold_v = _HELD[realisation]
    if substeps is None:
        if hold_f and hold_v:
            substeps = 1          # x'' constant over the period: RK4 is exact
        else:
            rate = (b / m + math.sqrt(ke / m)) if not hold_f else b / m
            substeps = max(4, int(math.ceil(rate * lam / step_fraction)))
    h = lam / substeps
    x = x_e + f_d / ke if x0 is None else float(x0)
    v = float(v0)
    om = float(omega0)

    def force(xx):
        d = xx - x_e
        return ke * d if (d > 0.0 or not unilateral) else 0.0

    xs = np.empty(n_samples + 1)
    vs = np.empty(n_samples + 1)
    oms = np.empty(n_samples + 1)
    fs = np.empty(n_samples + 1)
    for n in range(n_samples + 1):
        fn = force(x)
        xs[n], vs[n], oms[n], fs[n] = x, v, om, fn
        if n == n_samples:
            break
        vn, om_n = v, om

        def acc(xx, vv):
            return law(f_d, fn if hold_f else force(xx), vn if hold_v else vv, om_n, m, b)

        for _ in range(substeps):
            k1x, k1v = v, acc(x, v)
            k2x, k2v = v + 0.5 * h * k1v, acc(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
            k3x, k3v = v + 0.5 * h * k2v, acc(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
            k4x, k4v = v + h * k3v, acc(x + h * k3x, v + h * k3v)
            x += h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
            v += h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        om = update(om_n, f_d, fn, eta, b)
    return {"x": xs, "v": vs, "omega": oms, "f_e": fs, "x_star": x_e + f_d / ke}


def simulated_state(sim, lam) -> np.ndarray:
    """Dimensionless deviation states [y, w, omega] (rows = samples) of a :func:`simulate` run."""
    return np.column_stack([sim["x"] - sim["x_star"], lam * sim["v"], lam * sim["omega"]])


# --------------------------------------------------------------------------------------------
# Report and validator entry point
# --------------------------------------------------------------------------------------------
@dataclass
class ImpedanceVerdict:
    stable: bool
    rho: float
    eta: float
    eta_star: float
    taylor_bound: float
    inner_stable: bool
    realisation: str
    reason: str
    params: dict = field(default_factory=dict)

    def as_dict(self):
        return asdict(self)


def _validate(m, b, ke, lam):
    return (check_positive("m", m), check_positive("b", b), check_positive("ke", ke),
            check_positive("lam", lam))


def check_impedance_eta(m, b, ke, lam, eta, realisation=IMPLEMENTED, margin=0.0) -> ImpedanceVerdict:
    """Verdict for one adaptation rate: stable iff the spectral radius of the sampled loop is
    < 1 and eta <= (1 - margin) eta*. Raises ConfigError only for invalid inputs (non-finite,
    non-positive); use :func:`require_impedance_eta` to refuse unstable settings."""
    m, b, ke, lam = _validate(m, b, ke, lam)
    eta = check_positive("eta", eta)
    if not (0.0 <= margin < 1.0):
        raise ConfigError("margin", margin, "a number in [0, 1)")
    L = ImpedanceLoop(realisation, m, b, ke, lam)
    r = L.rho(eta)
    es = L.eta_star()
    inner = L.inner_stable()
    lim = inner_loop_limits(realisation, m, b, ke, lam)
    if not inner:
        reason = (f"inner impedance loop unstable ({lim['condition']}; "
                  f"b*lam/m = {L.p:.6g}, ke*lam/b = {L.a:.6g})")
        if r < 1.0:
            reason += ("; rho < 1 only because the adaptation stabilises it, which fails "
                       "whenever Omega is frozen: refused")
    elif r >= 1.0:
        reason = f"rho = {r:.6g} >= 1: eta = {eta:.6g} is outside the stable interval (0, {es:.6g})"
    elif eta > (1.0 - margin) * es:
        reason = f"eta = {eta:.6g} within the {margin:.0%} margin of eta* = {es:.6g}"
    else:
        reason = f"rho = {r:.6g} < 1 (stable interval 0 < eta < {es:.6g})"
    ok = bool(inner and r < 1.0 and eta <= (1.0 - margin) * es)
    return ImpedanceVerdict(stable=ok, rho=r, eta=eta, eta_star=es,
                            taylor_bound=taylor_bound(m, b, lam), inner_stable=inner,
                            realisation=realisation, reason=reason,
                            params={"m": m, "b": b, "ke": ke, "lam": lam})


def require_impedance_eta(m, b, ke, lam, eta, realisation=IMPLEMENTED, margin=0.0) -> ImpedanceVerdict:
    """Like :func:`check_impedance_eta` but raises ConfigError naming the field to change when
    the setting is not stable (for a config validator)."""
    v = check_impedance_eta(m, b, ke, lam, eta, realisation, margin)
    if v.stable:
        return v
    m, b, ke, lam = _validate(m, b, ke, lam)
    if not v.inner_stable:
        if realisation == "sampled_impedance" and b * lam >= 2.0 * m:
            raise ConfigError("m", m, f"> b*lam/2 = {b * lam / 2.0:.6g} (sampled impedance loop "
                                      f"needs b*lam/m < 2)")
        lim = inner_loop_limits(realisation, m, b, ke, lam)
        raise ConfigError("ke", ke, f"< {lim['ke_max']:.6g} ({lim['condition']})")
    raise ConfigError("eta", eta, f"0 < eta < {(1.0 - margin) * v.eta_star:.6g} "
                                  f"({realisation}, rho = {v.rho:.6g})")


def impedance_report(m, b, ke, lam, eta=None, realisation=IMPLEMENTED) -> dict:
    """Everything ``nnctl stability impedance`` prints, as a JSON-ready dict (inf -> None)."""
    m, b, ke, lam = _validate(m, b, ke, lam)
    check_choice("realisation", realisation, REALISATIONS)
    if eta is not None:
        eta = check_positive("eta", eta)
    loops = {r: ImpedanceLoop(r, m, b, ke, lam) for r in REALISATIONS}
    exact = {r: L.eta_star() for r, L in loops.items()}
    jury = {r: L.eta_star_jury() for r, L in loops.items()}
    intervals = {r: [[float(lo), float(hi)] for lo, hi in L.stable_intervals_jury()]
                 for r, L in loops.items()}
    inner = {r: inner_loop_limits(r, m, b, ke, lam) for r in REALISATIONS}

    def fin(v):
        return None if (v is None or not math.isfinite(v)) else float(v)

    out = {
        "params": {"m": m, "b": b, "ke": ke, "lam": lam, "eta": eta},
        "dimensionless": {"p": b * lam / m, "a": ke * lam / b},
        "taylor_bound": taylor_bound(m, b, lam),
        # closed-form sufficient bound per realisation (Taylor with half-sample corrections)
        "half_sample_bound": {r: half_sample_bound(r, m, b, ke, lam) for r in REALISATIONS},
        "exact": {r: fin(v) for r, v in exact.items()},
        "exact_jury": {r: fin(v) for r, v in jury.items()},
        # every stable eta-interval in (0, 8) (Jury); differs from (0, eta*) only when the inner
        # loop is unstable and the adaptation stabilises it on a window (k_e lambda/b > 2)
        "stable_intervals": intervals,
        # sup of k_e keeping the inner loop (eta = 0) of the chosen realisation stable; None if
        # unbounded, 0.0 if no k_e works (sampled_impedance with b*lam/m >= 2)
        "inner_loop_ke_max": fin(inner[realisation]["ke_max"]),
        "inner_loop": {r: {"stable": d["stable"], "ke_max": fin(d["ke_max"]),
                           "a_max": fin(d["a_max"]), "condition": d["condition"]}
                       for r, d in inner.items()},
        "thesis_b_over_ke_lam": thesis_simulation_expression(b, ke, lam),
        "realisation": realisation,
        "rho": None,
        "stable": None,
        "rho_by_realisation": None,
        "stable_by_realisation": None,
    }
    if eta is not None:
        rhos = {r: L.rho(eta) for r, L in loops.items()}
        out["rho_by_realisation"] = rhos
        out["stable_by_realisation"] = {r: bool(v < 1.0) for r, v in rhos.items()}
        out["rho"] = rhos[realisation]
        out["stable"] = bool(rhos[realisation] < 1.0)
    return out
