"""Reference trajectory from the sensed force (7.22-7.29) and its sensitivities (7.51-7.59).

x_r = x_e + Delta x_r with Delta x_r = f_d / k_eff, k_eff = k k_e / (k + k_e) (7.22-7.23).
Without k_e, identify it from the sensed force, k_e = f_e / (x - x_e) (7.25), which gives
(7.27)-(7.28): Delta x_r = f_d (k (x - x_e) + f_e) / (k f_e), indefinite at f_e = 0 where
L'Hopital gives f_d / k (7.29). ``f_min`` is where "f_e = 0" starts: below it (no contact, or
a contact too light to identify k_e from a noisy sensor) the f_e = 0 branch is used.
"""
from __future__ import annotations

import math

from firmware_py.errors import ConfigError, check_positive


def k_eff(k: float, ke: float) -> float:
    """(7.23) the series stiffness of the impedance k and the environment k_e."""
    k = check_positive("k", k)
    ke = check_positive("ke", ke)
    return k * ke / (k + ke)


def offset_known(fd: float, k: float, ke: float) -> float:
    """(7.22) Delta x_r = f_d / k_eff with a known environment stiffness."""
    return fd / k_eff(k, ke)


def offset_sensed(fd: float, fe: float, x: float, xe: float, k: float, f_min: float = 0.0) -> float:
    """(7.28)-(7.29) Delta x_r from the sensed force; f_e <= f_min takes the L'Hopital branch."""
    if fe <= f_min or fe == 0.0:
        return fd / k
    return fd * (k * (x - xe) + fe) / (k * fe)


def noise_ratio(ke: float, k: float, noise_frac: float) -> float:
    """(7.54) Delta x_r / Delta x_r' under a relative force-sensor noise n_f / f_e = f'.

    With k' = k / k_e: ratio = k' f' / (k' + f' + 1) + 1. The thesis's example
    (k_e = 1000, k = 100, f' = +-0.1) gives 1.00833 and 0.99.
    """
    ke = check_positive("ke", ke)
    k = check_positive("k", k)
    if not math.isfinite(noise_frac) or noise_frac <= -1.0:
        raise ConfigError("noise_frac", noise_frac, "a finite number > -1 (n_f / f_e)")
    kp = k / ke
    return kp * noise_frac / (kp + noise_frac + 1.0) + 1.0


def noise_ratio_direct(fd, fe, x, xe, k, nf) -> float:
    """(7.52) evaluated directly from (7.28) and (7.51) (the check of (7.54))."""
    return offset_sensed(fd, fe, x, xe, k) / (fd * (k * (x - xe) + fe + nf) / (k * (fe + nf)))


def position_error_ratio(k: float, ke: float, dxe: float, fe: float, stiff: bool = False) -> float:
    """(7.58) Delta x_r / Delta x_r' = 1 / (1 + k_eff dx_e / f_e) for an environment-position
    error dx_e; ``stiff=True`` uses k_eff ~ k (7.59): the thesis's dx_e = 0.5 mm, f_d = 5 N,
    k = 500 gives 0.9524."""
    fe = check_positive("fe", fe)
    ke_ = k if stiff else k_eff(k, ke)
    return 1.0 / (1.0 + ke_ * dxe / fe)


def position_error_ratio_direct(fd, fe, x, xe, k, dxe) -> float:
    """(7.56) from (7.28) and (7.55)."""
    return (k * (x - xe) + fe) / (k * (x + dxe - xe) + fe)


def nonlinear_impedance_bound(fd: float, k: float, ke: float) -> tuple:
    """(7.83) the environment-position errors for which the nonlinear impedance tracks f_d:
    -f_d / k < dx_e < f_d / k_eff. Beyond the upper bound the force settles at k_eff dx_e."""
    return -fd / k, fd / k_eff(k, ke)
