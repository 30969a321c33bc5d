"""Contact environments of the force-control chapters (7, 8.2): surfaces, stiffness, contact force.

A surface is a nominal plane (a point ``p0`` and the unit normal ``n`` pointing *into* the
environment, i.e. the direction the tool pushes) with an optional profile ``s(u)`` along ``n``
as a function of the tangential coordinate ``u = (x - p0) . t``:

* ``flat``   : s = 0 (a wall; by default the plane x = 0.55 m, pushed along +x)
* ``tilted`` : s = 0, the plane of the thesis's circle (45 degrees about y, through (0.5, 0, 0.6))
* ``crack``  : a triangular crack, s = depth * max(0, 1 - |u - c| / w) (depth 0.02 m, w = 0.1 m)
* ``sine``   : s = A sin(2 pi (u - c) / wavelength) (A = 0.01 m, wavelength 0.2 m)
* ``curved`` : a cylindrical sheet of radius R bulging towards the tool, apex at u = c:
  s = R - sqrt(R^2 - (u - c)^2) (|u - c| < R; default R = 1 m: 7.8 mm drop 12.5 cm off the apex)

Penetration d = (x - p0) . n - s(u); in contact (d > 0) the tool exerts on the environment
F_e = f_e n with f_e = k_e d + b_e d' (clamped at >= 0: a surface pushes, never pulls), and 0
otherwise. This is the thesis's scalar f_e = k_e (x - x_e) along the force-controlled axis; the
force acts along the nominal normal (frictionless), which for the profiles here (slopes <= 0.31)
differs from the local normal by <= 17 degrees. The robot feels -F_e: tau_contact = -J^T F_e.

Everything the kernel needs is packed in one float64 vector (layout ``E_*``) so the plant can
evaluate contact inside its RK4 sub-steps (:func:`hil.plant.rk4_advance_contact`): a stiff
contact (k_e up to 1e5 N/m) sampled once per 5 ms control period would not be integrable.
The stiffness may change with time (profiles (7.43), (7.85), (7.93), (8.45)): ``prepare(t)``
writes k_e(t) into the vector before each integration interval.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError, check_positive
from firmware_py.force.tasks import WALL_X, WALL_Z  # the task geometry the world is built to
from firmware_py.model import RobotModel, nominal

# packed layout
E_KIND, E_P0, E_N, E_T, E_KE, E_BE, E_A1, E_A2, E_A3, E_SIZE = 0, 1, 4, 7, 10, 11, 12, 13, 14, 15
KIND_PLANE, KIND_CRACK, KIND_SINE, KIND_CURVED = 0, 1, 2, 3
SURFACES = ("flat", "tilted", "crack", "sine")      # the Ch. 7 / 8.2.5 simulation surfaces
#: every kind an Environment accepts: + the 8.2.6 experiment's curved steel sheet (hil/scenarios.py)
ALL_SURFACES = SURFACES + ("curved",)

# geometry defaults (docs/force.md; fixed once published)
TILT_CENTRE = (0.50, 0.0, 0.60)     # the circle centre of trajectories.Circle
CRACK_DEPTH, CRACK_HALF_WIDTH = 0.02, 0.10
SINE_AMPLITUDE, SINE_WAVELENGTH = 0.01, 0.20
CURVED_RADIUS = 1.0                 # m: the curved sheet's radius of curvature


@jit
def surface_offset(env, u):
    """s(u) and ds/du of the profile along the normal."""
    kind = int(env[0])
    if kind == 1:
        depth, w, c = env[12], env[13], env[14]
        a = abs(u - c)
        if a >= w:
            return 0.0, 0.0
        sg = 1.0 if u > c else -1.0
        return depth * (1.0 - a / w), -depth * sg / w
    if kind == 2:
        amp, lam, c = env[12], env[13], env[14]
        k = 2.0 * math.pi / lam
        return amp * math.sin(k * (u - c)), amp * k * math.cos(k * (u - c))
    if kind == 3:
        r, c = env[12], env[14]
        a = u - c
        if abs(a) >= 0.999 * r:          # past the sheet's edge: keep the edge's height
            a = 0.999 * r if a > 0 else -0.999 * r
        root = math.sqrt(r * r - a * a)
        return r - root, a / root
    return 0.0, 0.0


@jit
def contact_force(env, x, xd, F):
    """F <- force the tool exerts on the environment (3,); returns f_e (>= 0) and penetration."""
    dn = 0.0
    u = 0.0
    vn = 0.0
    vu = 0.0
    for i in range(3):
        r = x[i] - env[1 + i]
        dn += r * env[4 + i]
        u += r * env[7 + i]
        vn += xd[i] * env[4 + i]
        vu += xd[i] * env[7 + i]
    s, ds = surface_offset(env, u)
    d = dn - s
    fe = 0.0
    if d > 0.0:
        fe = env[10] * d + env[11] * (vn - ds * vu)
        if fe < 0.0:
            fe = 0.0
    for i in range(3):
        F[i] = fe * env[4 + i]
    return fe, d


# -- stiffness profiles -------------------------------------------------------------------------
def profile_7_43(t: float) -> float:
    """(7.43): 1000 N/m, then exponential growth to 10000 at t = 4 s, then 10000 + 1000 sin(pi t)."""
    if t < 2.0:
        return 1000.0
    if t < 4.0:
        return 1000.0 * math.exp(1.1513 * (t - 2.0))
    return 10000.0 + 1000.0 * math.sin(math.pi * t)


def profile_7_85(t: float) -> float:
    """(7.85): 50000 / 100000 N/m alternating every 2 s (periodic beyond 8 s)."""
    return 50000.0 if int(t // 2.0) % 2 == 0 else 100000.0


def profile_7_93(t: float) -> float:
    """(7.93): 50000 N/m for t < 6 s, 100000 N/m after."""
    return 50000.0 if t < 6.0 else 100000.0


def profile_8_45(t: float) -> float:
    """(8.45): 40000 N/m for t < 3 s, 80000 N/m after."""
    return 40000.0 if t < 3.0 else 80000.0


PROFILES = {"7.43": profile_7_43, "7.85": profile_7_85, "7.93": profile_7_93,
            "8.45": profile_8_45}


class Environment:
    """One surface with its stiffness (constant or a profile of time) and optional damping.

    ``ke``: a number > 0 (N/m) or a profile name of :data:`PROFILES` or a callable t -> k_e.
    ``be``: contact damping (N s/m, default 0). ``origin_shift``: moves the surface along its
    normal (m). Geometry overrides: ``p0``, ``normal``, ``tangent``, ``depth``, ``half_width``,
    ``centre`` (tangential coordinate of the crack / sine phase / curved apex), ``amplitude``,
    ``wavelength``, ``radius`` (curved sheet).
    """

    def __init__(self, surface: str = "flat", ke=1000.0, be: float = 0.0, *, p0=None,
                 normal=None, tangent=None, depth=CRACK_DEPTH, half_width=CRACK_HALF_WIDTH,
                 centre=0.0, amplitude=SINE_AMPLITUDE, wavelength=SINE_WAVELENGTH,
                 radius=CURVED_RADIUS):
        if surface not in ALL_SURFACES:
            raise ConfigError("environment", surface, "one of " + ", ".join(ALL_SURFACES))
        self.surface = surface
        if callable(ke):
            self.profile = ke
            self.ke_name = getattr(ke, "__name__", "profile")
        elif isinstance(ke, str):
            if ke not in PROFILES:
                raise ConfigError("ke", ke, "a stiffness > 0 N/m or a profile: "
                                  + ", ".join(PROFILES))
            self.profile = PROFILES[ke]
            self.ke_name = f"({ke})"
        else:
            k = check_positive("ke", ke)
            self.profile = lambda t, k=k: k
            self.ke_name = f"{k:g} N/m"
        self.be = check_positive("be", be, allow_zero=True)
        if surface == "tilted":
            dp0 = np.array(TILT_CENTRE)
            dn = np.array([1.0, 0.0, -1.0]) / math.sqrt(2.0)   # push down and outward
            dt = np.array([0.0, 1.0, 0.0])
        else:
            dp0 = np.array([WALL_X, 0.0, WALL_Z])
            dn = np.array([1.0, 0.0, 0.0])
            dt = np.array([0.0, 1.0, 0.0])
        p0 = dp0 if p0 is None else np.asarray(p0, float)
        n = dn if normal is None else np.asarray(normal, float)
        t_ = dt if tangent is None else np.asarray(tangent, float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
            raise ConfigError("normal", normal, "a finite non-zero 3-vector")
        n = n / np.linalg.norm(n)
        t_ = t_ - (t_ @ n) * n
        if np.linalg.norm(t_) < 1e-9:
            raise ConfigError("tangent", tangent, "a 3-vector not parallel to the normal")
        t_ = t_ / np.linalg.norm(t_)
        env = np.zeros(E_SIZE)
        env[E_KIND] = {"crack": KIND_CRACK, "sine": KIND_SINE,
                       "curved": KIND_CURVED}.get(surface, KIND_PLANE)
        env[E_P0:E_P0 + 3] = p0
        env[E_N:E_N + 3] = n
        env[E_T:E_T + 3] = t_
        env[E_BE] = self.be
        if surface == "crack":
            env[E_A1] = check_positive("depth", depth)
            env[E_A2] = check_positive("half_width", half_width)
            env[E_A3] = float(centre)
        elif surface == "sine":
            env[E_A1] = check_positive("amplitude", amplitude)
            env[E_A2] = check_positive("wavelength", wavelength)
            env[E_A3] = float(centre)
        elif surface == "curved":
            env[E_A1] = check_positive("radius", radius)
            env[E_A3] = float(centre)
        self.params = env
        self.prepare(0.0)
        self._F = np.zeros(3)

    # geometry ----------------------------------------------------------------------------------
    @property
    def p0(self):
        return self.params[E_P0:E_P0 + 3]

    @property
    def normal(self):
        return self.params[E_N:E_N + 3]

    @property
    def tangent(self):
        return self.params[E_T:E_T + 3]

    def ke(self, t: float) -> float:
        return float(self.profile(t))

    def prepare(self, t: float) -> None:
        """Set k_e for the interval starting at t (called by the plant before integrating)."""
        k = float(self.profile(t))
        if not (math.isfinite(k) and k > 0):
            raise ConfigError("ke", k, f"a stiffness > 0 N/m (profile at t = {t:g} s)")
        self.params[E_KE] = k

    def offset(self, u: float) -> float:
        """s(u): where the surface is along the normal, relative to the nominal plane (m)."""
        return surface_offset(self.params, float(u))[0]

    def surface_point(self, u: float, w: float = 0.0):
        """The surface point at tangential coordinate u (and w along n x t)."""
        b = np.cross(self.normal, self.tangent)
        return self.p0 + u * self.tangent + w * b + self.offset(u) * self.normal

    def force(self, x, xd=None, out=None):
        """(f_e, F_e) at tip position x (velocity xd) with the stiffness last prepared."""
        out = self._F if out is None else out
        xd = np.zeros(3) if xd is None else np.asarray(xd, float)
        fe, _ = contact_force(self.params, np.asarray(x, float), xd, out)
        return fe, out

    def check_reachable(self, model: RobotModel | None = None, points=None, margin=0.02):
        """Raise ConfigError('environment', ...) if the surface points the task uses are out of
        the arm's reach (default: the surface point at u = 0)."""
        model = model or RobotModel(nominal())
        pts = [self.surface_point(0.0)] if points is None else points
        for p in pts:
            try:
                model.ik(p, margin=margin)
            except ConfigError:
                raise ConfigError("environment", f"{self.surface} surface through "
                                  f"{tuple(round(float(v), 3) for v in p)}",
                                  "a surface the arm can reach (0.0-0.864 m from the shoulder "
                                  "(0, 0, 0.673), off axis 1)") from None

    def describe(self) -> dict:
        d = {"surface": self.surface, "p0": self.p0.tolist(), "normal": self.normal.tolist(),
             "tangent": self.tangent.tolist(), "ke": self.ke_name, "be": self.be}
        if self.surface == "crack":
            d.update(depth=self.params[E_A1], half_width=self.params[E_A2],
                     centre=self.params[E_A3])
        if self.surface == "sine":
            d.update(amplitude=self.params[E_A1], wavelength=self.params[E_A2],
                     centre=self.params[E_A3])
        if self.surface == "curved":
            d.update(radius=self.params[E_A1], centre=self.params[E_A3])
        return d
