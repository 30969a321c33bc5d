"""A bracketing root finder for the stability bounds the firmware checks at configuration time
(numpy only: the robot-PC install has no scipy)."""
from __future__ import annotations

import math


def bisect(f, lo: float, hi: float, *, rtol: float = 1e-15, maxiter: int = 400) -> float:
    """A root of ``f`` in [lo, hi], where f(lo) and f(hi) differ in sign (or one is 0).

    Plain bisection: each step halves the bracket, so 400 steps reach the resolution of a double
    for any bracket; it stops once the bracket is below ``rtol`` times its magnitude. Returns the
    end of the final bracket on the side of ``lo``'s sign (for a stability boundary: the last
    point known to be on the stable side when f(lo) < 0)."""
    flo, fhi = f(lo), f(hi)
    if flo == 0.0:
        return float(lo)
    if fhi == 0.0:
        return float(hi)
    if (flo < 0.0) == (fhi < 0.0):
        raise ValueError(f"f({lo!r}) and f({hi!r}) have the same sign: no bracket")
    for _ in range(maxiter):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi or abs(hi - lo) <= rtol * max(abs(lo), abs(hi)):
            break
        fm = f(mid)
        if fm == 0.0:
            return float(mid)
        if (fm < 0.0) == (flo < 0.0):
            lo, flo = mid, fm
        else:
            hi = mid
    return float(lo) if math.isfinite(lo) else float(hi)
