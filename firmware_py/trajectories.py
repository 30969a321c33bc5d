"""The thesis's test trajectories, fixed once published (docs/trajectories.md).

The thesis's figures are lost, so the exact paths are ours; they are periodic (the "second
cycle" is well defined), inside the workspace and away from the singularities (r = 0, where
D11 vanishes, and q3 = 0, where J is singular). A trajectory is sampled once into a table at the
control period (``table(T)``): the executive then reads row ``k mod N`` and computes nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import RobotModel, nominal
from firmware_py.model.kinematics import ELBOW_UP


@dataclass(frozen=True)
class TrajectoryTable:
    """q_d, qd_d, qdd_d (N x 3 each) at t_k = k T, k = 0..N-1, for one cycle of length N T."""

    name: str
    T: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    hold: str            # "zoh": piecewise-constant steps (Rectangular), "foh": smooth

    @property
    def n(self) -> int:
        return self.q.shape[0]

    @property
    def cycle(self) -> float:
        return self.n * self.T


class Trajectory:
    name = "base"
    cycle = 1.0
    hold = "foh"

    def sample(self, t: np.ndarray):
        """(q, qd, qdd), each (len(t), 3), at times t (periodic)."""
        raise NotImplementedError

    def table(self, T: float) -> TrajectoryTable:
        T = check_positive("T", T)
        n = self.cycle / T
        if abs(n - round(n)) > 1e-6 or round(n) < 4:
            raise ConfigError("T", T, f"a period that divides the {self.cycle:g} s cycle of "
                              f"'{self.name}' into at least 4 samples (e.g. 0.005, 0.001)")
        t = np.arange(int(round(n))) * T
        q, qd, qdd = self.sample(t)
        for a in (q, qd, qdd):
            a.flags.writeable = False
        return TrajectoryTable(self.name, T, q, qd, qdd, self.hold)


class Rectangular(Trajectory):
    """Step sequence, 8 s cycle: q_c, q_c + a, q_c, q_c - a, each held 2 s (all joints together).

    q_c = (0, 0.6, -0.6) rad, a = (0.3, 0.3, 0.3) rad (published; ``amplitude`` selects another
    step size, e.g. the thesis-condition guess). qd_d = qdd_d = 0: the steps are set-point
    changes, so the ideal response q_f of (4.30) is the critically damped step response.
    """

    name = "rectangular"
    cycle = 8.0
    hold = "zoh"
    centre = np.array([0.0, 0.6, -0.6])
    amplitude = np.array([0.3, 0.3, 0.3])

    def __init__(self, amplitude=None, centre=None):
        if amplitude is not None:
            a = np.broadcast_to(np.asarray(amplitude, float), (3,)).copy()
            if not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > 1.0):
                raise ConfigError("rectangular amplitude", amplitude, "0..1 rad per joint")
            self.amplitude = a
        if centre is not None:
            self.centre = np.asarray(centre, float).reshape(3).copy()

    def sample(self, t):
        phase = np.floor(np.mod(t, self.cycle) / 2.0).astype(int) % 4
        sign = np.array([0.0, 1.0, 0.0, -1.0])[phase]
        q = self.centre + sign[:, None] * self.amplitude
        z = np.zeros_like(q)
        return q, z, z.copy()


def circle_path(t, centre, radius, u, v, cycle, start: float = 0.0):
    """Tip position, velocity and acceleration (rows per time in ``t``) on the circle of
    ``radius`` about ``centre`` in the plane of unit vectors ``u``, ``v``, once per ``cycle`` s,
    starting at angle ``start`` (rad, from ``u`` towards ``v``)."""
    w = 2.0 * math.pi / cycle
    c, s = np.cos(w * t + start)[:, None], np.sin(w * t + start)[:, None]
    x = centre + radius * (c * u + s * v)
    xd = radius * w * (-s * u + c * v)
    xdd = -radius * w * w * (c * u + s * v)
    return x, xd, xdd


class Circle(Trajectory):
    """Tip circle of radius 0.30 m tilted 45 degrees, 4 s cycle, constant speed (Ch. 4, 8.1).

    X_d(t) = c + r (cos w t  u + sin w t  v), c = (0.50, 0, 0.60) m, u = (1, 0, 1)/sqrt 2,
    v = (0, 1, 0), w = 2 pi / 4 s: the circle's plane contains the y axis and rises 45 degrees
    outward. Joint values by inverse kinematics (elbow up), qd_d = J^-1 Xd_d,
    qdd_d = J^-1 (Xdd_d - Jdot qd_d). The arm starts on the circle at speed (no transient).

    ``start_deg``: where on the circle a cycle starts, degrees from ``u`` towards ``v`` (the
    published 0: the top of the circle, c + r u, where joints 2 and 3 reverse, so a cycle
    boundary falls on a Coulomb-friction reversal; the thesis condition's guess is 270,
    docs/trajectories.md). The path is the same for every start; only its phase moves.
    """

    name = "circle"
    cycle = 4.0
    centre = np.array([0.50, 0.0, 0.60])
    radius = 0.30
    u = np.array([1.0, 0.0, 1.0]) / math.sqrt(2.0)
    v = np.array([0.0, 1.0, 0.0])

    def __init__(self, model: RobotModel | None = None, elbow: int = ELBOW_UP,
                 start_deg: float = 0.0):
        self.model = model or RobotModel(nominal())
        self.elbow = elbow
        start_deg = float(start_deg)
        if not (math.isfinite(start_deg) and 0.0 <= start_deg < 360.0):
            raise ConfigError("start_deg", start_deg, "a start angle in [0, 360) degrees")
        self.start_deg = start_deg

    def cartesian(self, t):
        return circle_path(t, self.centre, self.radius, self.u, self.v, self.cycle,
                           math.radians(self.start_deg))

    def sample(self, t):
        x, xd, xdd = self.cartesian(np.asarray(t, float))
        n = len(t)
        q, qd, qdd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        J, Jd = np.empty((3, 3)), np.empty((3, 3))
        m = self.model
        for k in range(n):
            m.ik(x[k], self.elbow, out=q[k], margin=0.02)
            m.jacobian(q[k], out=J)
            qd[k] = np.linalg.solve(J, xd[k])
            m.jacobian_dot(q[k], qd[k], out=Jd)
            qdd[k] = np.linalg.solve(J, xdd[k] - Jd @ qd[k])
        return q, qd, qdd


def _quintic(q0, q1, tau, duration):
    """Rest-to-rest quintic blend from q0 to q1; tau in [0, duration]."""
    s = np.clip(tau / duration, 0.0, 1.0)[:, None]
    d = (q1 - q0)[None, :]
    pos = 10 * s**3 - 15 * s**4 + 6 * s**5
    vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    acc = (60 * s - 180 * s**2 + 120 * s**3) / duration**2
    return q0 + d * pos, d * vel, d * acc


# Via points of the composite (rad). "bent" is the published path since issue 17: the elbow
# stays bent (q3 <= -1.2) so that every printed gain set, up to K_D = 200, runs as a stable
# sampled loop along the whole path (K_D T / lambda_min(D) < 2, :func:`sampled_loop_ratio`).
# "stretched" is the first published path (A and C nearly stretched: 2.7 at K_D = 200 with the
# tip payload), kept by name for the record.
COMPOSITE_POSES = {
    "bent": {"A": (0.0, 0.2, -1.4), "B": (1.0, 0.8, -2.2), "C": (-0.8, 0.6, -1.2),
             "osc": (0.4, -0.3, 0.4)},
    "stretched": {"A": (0.0, 0.2, -0.4), "B": (1.0, 0.8, -1.2), "C": (-0.8, 0.6, -0.2),
                  "osc": (0.4, -0.3, 0.4)},
}
# How the 12 s Ch. 5 composite relates to the 16 s Ch. 4 one: "drop" (published: the C segment
# is left out) or "scaled" (the same four segments, time-scaled to 3 s each).
COMPOSITE_CH5 = ("drop", "scaled")
# The oscillation segment: "smooth" (published) B + a (1 - cos w tau) / 2, q and qd continuous;
# "sine" B + a sin w tau, a sinusoid simply concatenated with the point-to-point moves (q
# continuous, qd jumps by a w at both ends of the segment).
COMPOSITE_OSC = ("smooth", "sine")


class Composite(Trajectory):
    """Joint-space segments, periodic (Ch. 4: 16 s; Ch. 5: 12 s).

    Via points A, B, C and oscillation amplitude a from :data:`COMPOSITE_POSES` (``pose``,
    default "bent": A = (0, 0.2, -1.4), B = (1.0, 0.8, -2.2), C = (-0.8, 0.6, -1.2) rad,
    a = (0.4, -0.3, 0.4) rad).
    Ch. 4 (16 s, four 4 s segments): quintic A->B, oscillation about B, quintic B->C, quintic C->A.
    Ch. 5 (12 s): ``ch5="drop"`` quintic A->B, oscillation about B, quintic B->A (4 s each);
    ``ch5="scaled"`` the Ch. 4 path with 3 s segments.
    Oscillation (``osc``): "smooth" q = B + a (1 - cos(w tau)) / 2 (q and qd continuous; qdd
    steps at the segment ends) or "sine" q = B + a sin(w tau) (qd steps by a w at both ends),
    w = 2 pi / (segment / 2): two periods per segment.
    """

    name = "composite"

    def __init__(self, variant: str = "ch4", pose: str = "bent", ch5: str = "drop",
                 osc: str = "smooth"):
        if variant not in ("ch4", "ch5"):
            raise ConfigError("composite variant", variant, "ch4 (16 s) or ch5 (12 s)")
        if pose not in COMPOSITE_POSES:
            raise ConfigError("composite pose", pose, "one of " + ", ".join(COMPOSITE_POSES))
        if ch5 not in COMPOSITE_CH5:
            raise ConfigError("composite ch5", ch5, "one of " + ", ".join(COMPOSITE_CH5))
        if osc not in COMPOSITE_OSC:
            raise ConfigError("composite osc", osc, "one of " + ", ".join(COMPOSITE_OSC))
        self.variant, self.pose, self.ch5, self.osc_shape = variant, pose, ch5, osc
        p = COMPOSITE_POSES[pose]
        self.A, self.B, self.C = (np.array(p[k], float) for k in ("A", "B", "C"))
        self.osc = np.array(p["osc"], float)
        self.cycle = 16.0 if variant == "ch4" else 12.0
        four = variant == "ch4" or ch5 == "scaled"
        self.segment = self.cycle / (4 if four else 3)
        self.moves = ([(self.A, self.B), None, (self.B, self.C), (self.C, self.A)] if four
                      else [(self.A, self.B), None, (self.B, self.A)])

    def sample(self, t):
        t = np.mod(np.asarray(t, float), self.cycle)
        n = len(t)
        q, qd, qdd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        seg = np.minimum((t // self.segment).astype(int), len(self.moves) - 1)
        tau = t - seg * self.segment
        for i, mv in enumerate(self.moves):
            sel = seg == i
            if not sel.any():
                continue
            if mv is None:
                w = 2.0 * math.pi / (self.segment / 2.0)
                ts = tau[sel][:, None]
                if self.osc_shape == "sine":
                    q[sel] = self.B + self.osc * np.sin(w * ts)
                    qd[sel] = self.osc * w * np.cos(w * ts)
                    qdd[sel] = -self.osc * w * w * np.sin(w * ts)
                else:
                    q[sel] = self.B + 0.5 * self.osc * (1 - np.cos(w * ts))
                    qd[sel] = 0.5 * self.osc * w * np.sin(w * ts)
                    qdd[sel] = 0.5 * self.osc * w * w * np.cos(w * ts)
            else:
                q[sel], qd[sel], qdd[sel] = _quintic(mv[0], mv[1], tau[sel], self.segment)
        return q, qd, qdd


def sampled_loop_ratio(table: TrajectoryTable, kd, params, nominal_params=None) -> tuple:
    """(max over the path of K_D T lambda_max(D^-1 M), sample index): the sampled velocity loop
    qd(k+1) = qd(k) - T D^-1 M K_D qd(k) is stable only below 2 (issue 17).

    ``params``: the plant (true robot) whose inertia D(q) the loop drives. ``nominal_params``:
    None for a PD loop (M = I: K_D T / lambda_min(D)); the controller's model for computed
    torque (M = D^(q), the nominal inertia the law multiplies K_D by).
    """
    kd = float(np.max(kd))
    plant = RobotModel(params)
    nom = None if nominal_params is None else RobotModel(nominal_params)
    worst, at = 0.0, 0
    for k, q in enumerate(table.q):
        D = plant.inertia(q)
        if nom is None:
            r = kd * table.T / float(np.linalg.eigvalsh(D).min())
        else:
            r = kd * table.T * float(np.max(np.abs(np.linalg.eigvals(
                np.linalg.solve(D, nom.inertia(q))))))
        if r > worst:
            worst, at = r, k
    return worst, at


TRAJECTORIES = {
    "rectangular": Rectangular,
    "circle": Circle,
    "composite": Composite,
}


def make(name: str, chapter: int = 4, **details) -> Trajectory:
    """The published trajectory ``name`` (Ch. 5 variant of the composite for chapter 5);
    ``details`` select documented variants (Rectangular: amplitude; Composite: pose, ch5;
    Circle: start_deg)."""
    if name not in TRAJECTORIES:
        raise ConfigError("trajectory", name, "one of " + ", ".join(TRAJECTORIES))
    if name == "composite":
        return Composite("ch5" if chapter == 5 else "ch4", **details)
    return TRAJECTORIES[name](**details)
