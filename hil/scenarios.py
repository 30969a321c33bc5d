"""The PUMA force experiments of thesis 8.2.6 (Figs. 8.15, 8.16) as HIL scenarios.

The experiment (thesis 8.2.6): PUMA 560 with a JR3 wrist sensor at 200 Hz, impedance
M = 50, B = diag(3142, 3142, 1571), K = diag(31583, 31583, 11844) (x, y, z); move in -z onto a
surface whose location and stiffness the controller does not know (it is commanded to a point
beyond the surface), then 25 cm along x in 15 s at f_d = -20 N in z (the force on the robot;
here f_d = +20 N, the force the tool exerts along n = -z). Fig. 8.15: a flat hard surface,
eta = 0.001; Fig. 8.16: a stiff curved sheet of galvanized steel, more compliant, eta = 0.02.
The thesis reports ~60 % initial overshoot, settling to -20 N in ~2 s, +-20 % during the motion.

Ours (the figures are lost; fixed once published, docs/hil.md "PUMA force experiment"):

* geometry: the true surface is the plane z = 0.30 m (flat) or a cylindrical sheet of radius 1 m
  with its apex at z = 0.30 m halfway along the path (curved: 7.8 mm lower at both ends); the
  path is x = 0.30 -> 0.55 m at y = 0.10 m (in reach, off the axis-1 singularity);
* the controller is told the surface is 2 mm beyond the true contact point under the start
  (the "point beyond the surface"; 2 mm is also its error about the real surface), and starts
  at rest 2 mm above that point: the free-space law (8.13), a critically damped step toward
  z'_e (omega_n = sqrt(K_z / M) = 15.4 rad/s) plus the f_d / M push, touches down after
  ~0.07 s at ~3 cm/s. (From 10 mm up, ~10 cm/s, the hard surface's impact peak is 3-7 x f_d:
  slower approaches are how the thesis's 60 % is possible at all);
* stiffness (hidden): flat hard surface 5e4 N/m (a rigid bench seen through the JR3, the tool
  and the PUMA's drive-train compliance in series - our plant is rigid, so k_e stands for all
  of it; inside the thesis's own "stiff" 8.2.5 range 4e4-8e4), curved sheet 1e4 N/m (a
  galvanized sheet spanning its supports, 5 x softer: 2 mm at 20 N); contact damping 0 (the
  worst case for the overshoot);
* timeline: 3 s approach and settle at x = 0.30 m, 15 s move (raised-cosine velocity blends of
  1.5 s: 25 cm exactly), 1 s hold; the motion window scored is the 15 s move.

World conditions (issue 17): the above is the ``firmware`` world (the default); ``get(name,
"thesis")`` is the reading of 8.2.6 argued in docs/hil.md "The thesis condition" (flat k_e 4e4 N/m,
the low end of the thesis's "stiff" range; the sheet approached from its sag + 2 mm), selected by
``nnctl hil --scenario NAME --conditions thesis``. Only the world differs.

Stability: raic's exact sampled-loop bound (firmware_py.stability) is checked at the
controller's design stiffness ``ke_design`` (an upper guess, not the hidden value):
m = 50, b = 1571, lambda = 5 ms -> see :func:`stability_report`.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from firmware_py.cartesian.table import make_table
from firmware_py.errors import ConfigError
from hil.environment import Environment

# thesis 8.2.6 impedance, translational part (x, y, z)
IMPEDANCE_M = 50.0
IMPEDANCE_B = (3142.0, 3142.0, 1571.0)
IMPEDANCE_K = (31583.0, 31583.0, 11844.0)

# geometry (base frame, m)
SURFACE_Z = 0.30
PATH_X0, PATH_Y = 0.30, 0.10
TRAVEL = 0.25
NORMAL = (0.0, 0.0, -1.0)          # pushed along -z
TANGENT = (1.0, 0.0, 0.0)          # the 25 cm move along +x


@dataclass(frozen=True)
class Scenario:
    name: str
    title: str
    surface: str                    # Environment kind
    ke: float                       # hidden stiffness, N/m
    eta: float                      # raic adaptation rate (8.18)
    ke_design: float                # the stiffness the eta was checked against (not the truth)
    location_error: float           # m: z'_e is this far beyond the true contact point
    standoff: float = 0.002         # m: start above the true contact point
    be: float = 0.0                 # contact damping, N s/m
    radius: float = 1.0             # curved sheet's radius, m
    fd: float = 20.0                # N along n
    approach_s: float = 3.0
    move_s: float = 15.0
    hold_s: float = 1.0
    blend_s: float = 1.5
    noise_pct: float = 0.01         # relative F/T noise (uniform +-), on top of the white noise
    thesis: str = ""
    conditions: str = "firmware"    # the world reading (CONDITIONS)
    world: str = ""                 # why this world (the thesis condition's argument)

    @property
    def duration(self) -> float:
        return self.approach_s + self.move_s + self.hold_s

    def describe(self) -> dict:
        return asdict(self)


SCENARIOS = {
    "fig-8.15": Scenario("fig-8.15", "flat hard surface (thesis Fig. 8.15)", "flat", ke=5.0e4,
                         eta=0.001, ke_design=1.5e5, location_error=0.002,
                         thesis="~60 % overshoot, -20 N in ~2 s, +-20 % during the motion"),
    "fig-8.16": Scenario("fig-8.16", "curved sheet of galvanized steel (thesis Fig. 8.16)",
                         "curved", ke=1.0e4, eta=0.02, ke_design=3.0e4, location_error=0.002,
                         thesis="~60 % overshoot, -20 N in ~2 s, +-20 % during the motion"),
}


# -- world conditions (issue 17): which reading of the thesis's unstated world runs ---------------
#: ``firmware``: the world above (published with the scenarios, the default); ``thesis``: the
#: reading of 8.2.6 argued in docs/hil.md "The thesis's bands" (only the world differs: the hidden
#: surface and the approach; the controller, impedance, eta and rate are the thesis's in both)
CONDITIONS = ("firmware", "thesis")
DEFAULT_CONDITIONS = "firmware"
JOG_ERROR = 0.002           # m: how well a surface's height is found by jogging the arm to it


def sheet_sag(radius: float = 1.0, half_travel: float = TRAVEL / 2) -> float:
    """Height the curved sheet drops from its apex to the path's ends (m): 7.84 mm at R = 1 m."""
    return radius - math.sqrt(radius * radius - half_travel * half_travel)


def _thesis_world() -> dict:
    """Per scenario: the fields the thesis condition changes, and why (one line each)."""
    d_sheet = JOG_ERROR + sheet_sag()
    return {
        "fig-8.15": ({"ke": 4.0e4},
                     "k_e 4e4 N/m: the bench seen through the JR3, the tool and the drive train "
                     "in series (every series compliance lowers it), the low end of the thesis's "
                     "own 'stiff' 8.2.5 range 4e4-8e4; approach as firmware (2 mm: the jog error)"),
        "fig-8.16": ({"standoff": d_sheet, "location_error": d_sheet},
                     f"start {d_sheet * 1e3:.2f} mm above and told {d_sheet * 1e3:.2f} mm beyond: "
                     "the jog error (2 mm) plus the sheet's own sag along the path "
                     f"({sheet_sag() * 1e3:.2f} mm), the clearance an operator needs over a "
                     "surface whose height along the path is unknown; k_e as firmware (1e4 N/m)"),
    }


def check_conditions(conditions: str) -> str:
    if conditions not in CONDITIONS:
        raise ConfigError("conditions", conditions, "thesis or firmware (the scenario's world)")
    return conditions


def get(name: str, conditions: str = DEFAULT_CONDITIONS) -> Scenario:
    """The scenario ``name`` in the world ``conditions`` (``firmware``: SCENARIOS as published;
    ``thesis``: the same with the thesis reading's world fields replaced)."""
    if name not in SCENARIOS:
        raise ConfigError("scenario", name, "one of " + ", ".join(SCENARIOS))
    sc = SCENARIOS[name]
    if check_conditions(conditions) == "firmware":
        return sc
    fields, note = _thesis_world()[name]
    return replace(sc, conditions="thesis", world=note, **fields)


# -- pieces ---------------------------------------------------------------------------------------
def frame() -> np.ndarray:
    """Task frame rows [n, t1, t2]: n = -z (into the surface), t1 = +x (the move), t2 = n x t1."""
    n, t1 = np.array(NORMAL), np.array(TANGENT)
    return np.array([n, t1, np.cross(n, t1)])


def environment(sc: Scenario) -> Environment:
    """The true surface (hidden from the controller)."""
    p0 = (PATH_X0, PATH_Y, SURFACE_Z)
    kw = dict(p0=p0, normal=NORMAL, tangent=TANGENT)
    if sc.surface == "curved":
        kw.update(radius=sc.radius, centre=TRAVEL / 2)
        # apex at the path's middle: p0 is the apex's foot, the sheet falls away to both ends
        kw["p0"] = (PATH_X0, PATH_Y, SURFACE_Z)
    return Environment(sc.surface, sc.ke, sc.be, **kw)


def contact_height(sc: Scenario, env: Environment | None = None) -> float:
    """z of the true surface under the start point (m)."""
    env = env or environment(sc)
    return float(env.surface_point(0.0)[2])


def gains():
    """(kp, kd) per task-frame axis [n = -z, x, y]: K = M kp, B = M kd (7.19)."""
    bx, by, bz = IMPEDANCE_B
    kx, ky, kz = IMPEDANCE_K
    m = IMPEDANCE_M
    return (kz / m, kx / m, ky / m), (bz / m, bx / m, by / m)


def path_x(t: np.ndarray, sc: Scenario):
    """x, x', x'' of the move: 25 cm in move_s with raised-cosine velocity blends."""
    t = np.asarray(t, float)
    tm = np.clip(t - sc.approach_s, 0.0, sc.move_s)
    tb, tf = sc.blend_s, sc.move_s
    v = TRAVEL / (tf - tb)
    x = np.empty_like(tm)
    xd = np.empty_like(tm)
    xdd = np.empty_like(tm)
    a = tm < tb
    c = (tm >= tb) & (tm <= tf - tb)
    d = tm > tf - tb
    x[a] = v * (tm[a] / 2 - tb / (2 * math.pi) * np.sin(math.pi * tm[a] / tb))
    xd[a] = v * (1 - np.cos(math.pi * tm[a] / tb)) / 2
    xdd[a] = v * math.pi / tb * np.sin(math.pi * tm[a] / tb) / 2
    x[c] = v * (tb / 2 + tm[c] - tb)
    xd[c] = v
    xdd[c] = 0.0
    r = tf - tm[d]
    x[d] = TRAVEL - v * (r / 2 - tb / (2 * math.pi) * np.sin(math.pi * r / tb))
    xd[d] = v * (1 - np.cos(math.pi * r / tb)) / 2
    xdd[d] = -v * math.pi / tb * np.sin(math.pi * r / tb) / 2
    moving = (t > sc.approach_s) & (t < sc.approach_s + sc.move_s)
    xd = np.where(moving, xd, 0.0)
    xdd = np.where(moving, xdd, 0.0)
    return PATH_X0 + x, xd, xdd


def task_table(sc: Scenario, T: float):
    """(table, start point, z'_e): the Cartesian table the controller follows.

    Along n the table holds the controller's estimate z'_e (the point beyond the surface it is
    commanded to); along x the move; y fixed. ``table.xe`` = n . (0, 0, z'_e)."""
    env = environment(sc)
    z_contact = contact_height(sc, env)
    ze_hat = z_contact - sc.location_error
    n = int(round(sc.duration / T)) + 1
    t = np.arange(n) * T
    x = np.zeros((n, 3))
    xd = np.zeros((n, 3))
    xdd = np.zeros((n, 3))
    x[:, 0], xd[:, 0], xdd[:, 0] = path_x(t, sc)
    x[:, 1] = PATH_Y
    x[:, 2] = ze_hat
    R = frame()
    f = np.full(n, float(sc.fd))
    table = make_table(sc.name, T, x, xd, xdd, f, R, float(R[0] @ np.array([0, 0, ze_hat])),
                       field="scenario")
    start = np.array([PATH_X0, PATH_Y, z_contact + sc.standoff])
    return table, start, ze_hat


def make_controller(sc: Scenario, model, T: float, table, *, eta: float | None = None,
                    force_unstable: bool = False, plant=None):
    """raic with the 8.2.6 impedance; eta checked against ``ke_design`` (raic refuses it outside
    the exact stable interval, and outside the stable interval of the loop that runs with the
    arm ``plant`` in it (default: the emulator's, firmware_py.model.true_robot), unless
    ``force_unstable``)."""
    from firmware_py import force as force_pkg
    from firmware_py.controllers.base import Gains
    from firmware_py.model import true_robot

    kp, kd = gains()
    e = sc.eta if eta is None else eta
    return force_pkg.make("raic", model, T, table, Gains.of(kp, kd), m=IMPEDANCE_M, eta=e,
                          ke_estimate=sc.ke_design, force_unstable=force_unstable,
                          plant=true_robot() if plant is None else plant)


def stability_report(sc: Scenario, T: float = 0.005, eta: float | None = None) -> dict:
    """raic's exact sampled-loop verdict at the design stiffness and at the hidden one."""
    from firmware_py.stability.impedance import check_impedance_eta

    e = sc.eta if eta is None else eta
    b = IMPEDANCE_B[2]
    out = {}
    for label, ke in (("design", sc.ke_design), ("hidden", sc.ke)):
        v = check_impedance_eta(IMPEDANCE_M, b, ke, T, e)
        out[label] = {"ke": ke, "stable": bool(v.stable), "eta_star": _f(v.eta_star),
                      "rho": _f(v.rho), "reason": v.reason}
    out["thesis_expression_b_over_ke_lambda"] = b / (sc.ke_design * T)
    return out


def loop_modes(sc: Scenario, T: float = 0.005, eta: float | None = None, n: int = 4) -> dict:
    """The ``n`` slowest modes (s = ln z / T, 1/s) of the loop that runs at the start pose, in
    contact (firmware_py.stability.loop: impedance law + time-delay inner loop + the emulator's
    arm along n, exact for the sampled linear model; Coulomb friction and loss of contact are
    outside it), at the hidden k_e and the contact damping b_e (added to the joints' viscous
    friction along n: both are forces ~ x')."""
    from firmware_py.model import RobotModel, nominal, true_robot
    from firmware_py.stability.loop import TdcImpedanceLoop, contact_dynamics

    e = sc.eta if eta is None else eta
    q = RobotModel(nominal()).ik(np.array([PATH_X0, PATH_Y, contact_height(sc)]))
    M, g, c = contact_dynamics(nominal(), true_robot(), q, NORMAL)
    L = TdcImpedanceLoop(IMPEDANCE_M, IMPEDANCE_B[2], sc.ke, T, T, M, g, c + sc.be)
    z = np.linalg.eigvals(L.matrix(max(e, 1e-12))).astype(complex)
    s = np.log(z) / T
    s = s[s.imag >= -1e-9]                      # one of each conjugate pair
    s = s[np.argsort(-s.real)][:n]
    return {"modes_per_s": [[float(v.real), float(v.imag)] for v in s],
            "arm_M_kg": float(M), "model_fraction_g": float(g), "c_n_s_per_m": float(c),
            "omega_integrator_per_s": -e / T}


def _f(v):
    v = float(v)
    return v if math.isfinite(v) else None
