"""Polynomial stability tests as code: Routh-Hurwitz (continuous time) and Jury / Schur-Cohn
(discrete time).

These work on polynomial *coefficients*, never on computed roots, so they stay exact up to the
rounding of a few products even at the stability boundary (``np.roots`` does not).
Coefficients are given highest power first, as in ``numpy.polyval``.
"""
from __future__ import annotations

import numpy as np


def routh_array(coeffs) -> np.ndarray:
    """The Routh array of ``coeffs`` (highest power first), one row per power s^n ... s^0.

    Rows are padded with zeros. A zero pivot (a degenerate, marginal case) is left as 0 and the
    following row is then undefined (nan); :func:`is_hurwitz` reports such polynomials as not
    Hurwitz, which is correct for the marginal case.
    """
    c = np.asarray(coeffs, dtype=float)
    c = np.trim_zeros(c, "f")
    n = len(c) - 1
    if n < 1:
        raise ValueError("need a polynomial of degree >= 1")
    width = (n + 2) // 2
    rows = np.zeros((n + 1, width + 1))
    rows[0, : len(c[0::2])] = c[0::2]
    rows[1, : len(c[1::2])] = c[1::2]
    for i in range(2, n + 1):
        pivot = rows[i - 1, 0]
        for j in range(width):
            if pivot == 0.0:
                rows[i, j] = np.nan
            else:
                rows[i, j] = (pivot * rows[i - 2, j + 1] - rows[i - 2, 0] * rows[i - 1, j + 1]) / pivot
    return rows[:, :width]


def is_hurwitz(coeffs) -> bool:
    """True when every root of the polynomial has negative real part (Routh: first column of
    the Routh array has no sign change and no zero)."""
    first = routh_array(coeffs)[:, 0]
    if not np.all(np.isfinite(first)):
        return False
    return bool(np.all(first > 0) or np.all(first < 0))


def schur_stable(coeffs) -> bool:
    """True when every root lies strictly inside the unit circle (Schur-Cohn / Jury reduction).

    Each step checks |a_n| > |a_0| and replaces p(z) by (a_n p(z) - a_0 p*(z)) / z, where p* is
    the reversed polynomial. When |a_n| > |a_0|, Rouche's theorem on |z| = 1 (where |p*| = |p|)
    shows a_n p - a_0 p* has as many roots inside the circle as p, one of them z = 0, so p is
    Schur stable exactly when the reduced polynomial (degree n-1) is. Real coefficients; any
    degree. For degree 3 it agrees with :func:`jury_cubic_conditions_shifted`.
    """
    a = np.trim_zeros(np.asarray(coeffs, dtype=float), "f")
    while len(a) > 1:
        lead, const = a[0], a[-1]
        if not abs(lead) > abs(const):
            return False
        a = (lead * a - const * a[::-1])[:-1]
    return True


def jury_cubic_conditions_shifted(d2, d1, d0):
    """The Jury conditions of a monic cubic, each a value that must be > 0 for all roots to be
    strictly inside the unit circle, for the cubic written about z = 1,
    P(z) = (z-1)^3 + d2 (z-1)^2 + d1 (z-1) + d0, i.e. d = coefficients of the characteristic
    polynomial of M = P - I. When the roots cluster near z = 1 (slow loops: small b lambda/m)
    the d's are small and these forms avoid the cancellation of 1 + a2 + a1 + a0 etc.
    (a2 = d2 - 3, a1 = d1 - 2 d2 + 3, a0 = d0 - d1 + d2 - 1, expanded symbolically)."""
    return [
        d0,                                             # P(1)
        8 - 4 * d2 + 2 * d1 - d0,                       # -P(-1)
        2 - d0 + d1 - d2,                               # 1 - a0
        d0 - d1 + d2,                                   # 1 + a0
        d1 * d2 - d0 - d0 * d2 + 2 * d0 * d1 - d0 * d0 - d1 * d1,
        -d0 * d0 + d0 * (2 * d1 - 3 * d2 + 5) - d1 * d1 + d1 * (3 * d2 - 4) - 2 * d2 * d2 + 4 * d2,
    ]


def charpoly3(P) -> np.ndarray:
    """Characteristic polynomial [1, a2, a1, a0] of a 3x3 matrix, from its entries
    (trace, principal minors, determinant) rather than from its eigenvalues."""
    P = np.asarray(P, dtype=float)
    if P.shape != (3, 3):
        raise ValueError("need a 3x3 matrix")
    tr = P[0, 0] + P[1, 1] + P[2, 2]
    minors = (P[0, 0] * P[1, 1] - P[0, 1] * P[1, 0]
              + P[0, 0] * P[2, 2] - P[0, 2] * P[2, 0]
              + P[1, 1] * P[2, 2] - P[1, 2] * P[2, 1])
    det = (P[0, 0] * (P[1, 1] * P[2, 2] - P[1, 2] * P[2, 1])
           - P[0, 1] * (P[1, 0] * P[2, 2] - P[1, 2] * P[2, 0])
           + P[0, 2] * (P[1, 0] * P[2, 1] - P[1, 1] * P[2, 0]))
    return np.array([1.0, -tr, minors, -det])


class Quad:
    """A real polynomial of degree <= 2 in one parameter t, c0 + c1 t + c2 t^2 (cheap
    arithmetic for the Jury conditions, whose coefficients are affine in the parameter)."""

    __slots__ = ("c",)

    def __init__(self, c0=0.0, c1=0.0, c2=0.0):
        self.c = (float(c0), float(c1), float(c2))

    @staticmethod
    def _q(o):
        return o if isinstance(o, Quad) else Quad(o)

    def __add__(self, o):
        o = self._q(o)
        return Quad(*(a + b for a, b in zip(self.c, o.c)))

    __radd__ = __add__

    def __neg__(self):
        return Quad(*(-a for a in self.c))

    def __sub__(self, o):
        return self + (-self._q(o))

    def __rsub__(self, o):
        return self._q(o) - self

    def __mul__(self, o):
        o = self._q(o)
        a, b = self.c, o.c
        if (a[2] != 0.0 and (b[1] != 0.0 or b[2] != 0.0)) or (b[2] != 0.0 and a[1] != 0.0):
            raise ValueError("degree > 2")
        return Quad(a[0] * b[0], a[0] * b[1] + a[1] * b[0], a[0] * b[2] + a[1] * b[1] + a[2] * b[0])

    __rmul__ = __mul__

    def __call__(self, t):
        return self.c[0] + t * (self.c[1] + t * self.c[2])

    def real_roots(self):
        c0, c1, c2 = self.c
        if c2 == 0.0:
            return [] if c1 == 0.0 else [-c0 / c1]
        disc = c1 * c1 - 4.0 * c2 * c0
        if disc < 0.0:
            return []
        sq = disc ** 0.5
        q = -0.5 * (c1 + (sq if c1 >= 0.0 else -sq))      # cancellation-free
        roots = [q / c2]
        if q != 0.0:
            roots.append(c0 / q)
        return roots


def positive_set_of_polys(conditions, upper: float, *, zero_tol: float = 1e-13):
    """Intervals of t in (0, upper) on which every condition (a :class:`Quad` or a constant)
    is > 0. Returns a list of (lo, hi) tuples.

    Exact up to the rounding of the roots: the breakpoints are the real roots of the
    conditions, and the sign pattern is checked between them. Roots within
    ``zero_tol * upper`` of 0 are rounding images of a root at t = 0 and are ignored.
    """
    polys = [c if isinstance(c, Quad) else Quad(c) for c in conditions]
    points = {0.0, float(upper)}
    for p in polys:
        for r in p.real_roots():
            if zero_tol * upper < r < upper:
                points.add(float(r))
    pts = sorted(points)
    out = []
    for lo, hi in zip(pts[:-1], pts[1:]):
        mid = 0.5 * (lo + hi)
        if all(p(mid) > 0 for p in polys):
            if out and out[-1][1] == lo:
                out[-1] = (out[-1][0], hi)
            else:
                out.append((lo, hi))
    return out
