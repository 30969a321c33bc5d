"""The 8.2.6 force experiment in HIL: ``nnctl hil --scenario fig-8.15|fig-8.16``.

One control path: :func:`hil.runner.run_hil` runs it with a :class:`ForceSetup` in place of the
joint-space :class:`lab.simulate.RunSetup` (the same Executive, the real drivers: CanDriveSet
over socketcand / SLCAN and the SerialForceSensor over the emulator's pty, the same ``raic``
controller class as :func:`lab.force_simulation.simulate_force`). What the setup adds:

* ``emulator_argv``: the hidden contact environment and the relative F/T noise
  (``nnctl emulate --contact ...``);
* ``q0``/``qd0``: the start pose above the surface (the table itself starts at z'_e);
* ``wrap_force_sensor``: a :class:`WristForceSensor` between the serial sensor and the
  executive: it rotates the sensor-frame wrench into the base frame with the measured joint
  angles (what the controllers expect in ``meas.wrench``), and feeds the on-line k_e
  estimator (:class:`calibration.environment.OnlineStiffness`, (7.25)) and a preallocated log;
* ``score``: the force metrics, the x tracking and the estimate vs the emulator's hidden truth.

A tool on the sensor (``tool``: emulator side, ``--tool KG,X,Y,Z``) adds its weight to the
sensed wrench; the runner's start-up tare takes out the weight at the start pose only, and as
q2 + q3 turn by ~33 deg along the path the rest shows as a force (:func:`tare_only_error`). A
calibration file with the tool's mass and CoG (``calibration``, from ``nnctl calibrate tool``)
puts a :class:`firmware_py.tool_compensation.ToolCompensation` *inside* the WristForceSensor: it
subtracts the change of the tool's weight in the sensor frame, before the rotation.

:func:`lab.force_scenarios.simulate_scenario` runs the same scenario offline (plant + memory
drivers), for quick checks.
"""
from __future__ import annotations

import math

import numpy as np

from calibration.environment import OnlineStiffness
from drivers.base import ForceSensor
from firmware_py._jit import jit
from firmware_py.errors import ConfigError
from firmware_py.metrics import force_metrics
from firmware_py.model import RobotModel, nominal
from firmware_py.model.kinematics import forward_kinematics, jacobian
from firmware_py.tool_compensation import ToolCompensation, tool_gravity_wrench
from hil import scenarios as scn

SCENARIO_NAMES = tuple(scn.SCENARIOS)
BAND_FRAC = 0.05            # settling band: +-5 % of f_d (1 N at 20 N)
#: the thesis's stated figures (8.2.6) read as bands (ours: "approximately" = +-25 % of 60 %
#: overshoot, +-30 % of 2 s settling to +-5 %; "within +-20 %" during the motion as printed)
THESIS_BANDS = {"overshoot_pct": (45.0, 75.0), "settling_s": (1.4, 2.6),
                "motion_max_dev_pct": (0.0, 20.0)}


def thesis_bands(force: dict) -> dict:
    """Each banded figure of a force block: value, band, inside; and ``all`` inside."""
    out = {}
    for k, (lo, hi) in THESIS_BANDS.items():
        v = force.get(k)
        out[k] = {"value": v, "band": [lo, hi], "inside": v is not None and lo <= v <= hi}
    out["all"] = all(b["inside"] for b in out.values())
    return out


# -- the wrist sensor, in the base frame ---------------------------------------------------------
@jit
def wrist_to_base(q, w_sensor, w_out):
    """w_out <- the sensor-frame wrench rotated into the base frame (R(q) of
    :func:`firmware_py.model.kinematics.sensor_rotation`: x along link 3, y along the joint-2/3 axis)."""
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    for o in (0, 3):
        a, b, c = w_sensor[o], w_sensor[o + 1], w_sensor[o + 2]
        w_out[o] = c1 * c23 * a - s1 * b - c1 * s23 * c
        w_out[o + 1] = s1 * c23 * a + c1 * b - s1 * s23 * c
        w_out[o + 2] = s23 * a + c23 * c


class WristForceSensor(ForceSensor):
    """A wrist F/T sensor seen in the base frame, with the on-line k_e estimate and a log.

    ``inner``: the sensor driver (sensor frame unless ``sensor_frame=False``); ``q``/``qd``: the
    arrays the encoder driver keeps its latest measurement in (read before the sensor in every
    cycle); ``frame``: the task frame rows [n, t1, t2]; ``time_fn``: the loop clock.
    Allocation-free per read.
    """

    def __init__(self, inner, q, qd, frame, time_fn, *, model: RobotModel | None = None,
                 estimator: OnlineStiffness | None = None, capacity: int = 1 << 15,
                 sensor_frame: bool = True):
        self.inner = inner
        self.q, self.qd = q, qd
        self.R = np.ascontiguousarray(frame, float)
        self.time_fn = time_fn
        self.model = model or RobotModel(nominal())
        self.estimator = estimator or OnlineStiffness()
        self.sensor_frame = bool(sensor_frame)
        self._ws = np.zeros(6)
        self._x = np.zeros(3)
        self._J = np.zeros((3, 3))
        self.log_t = np.zeros(capacity)
        self.log_f = np.zeros(capacity)        # measured force along n, N
        self.log_x = np.zeros((capacity, 3))   # tip position from the measured q, m
        self.log_v = np.zeros(capacity)        # normal velocity, m/s
        self.log_k = np.zeros(capacity)        # k_e estimate so far, N/m (NaN: none yet)
        self.n = 0

    def read(self, wrench_out) -> int:
        seq = self.inner.read(self._ws)
        if self.sensor_frame:
            wrist_to_base(self.q, self._ws, wrench_out)
        else:
            wrench_out[:] = self._ws
        R, x, J, qd = self.R, self._x, self._J, self.qd
        forward_kinematics(self.model.p, self.q, x)
        jacobian(self.model.p, self.q, J)
        f = R[0, 0] * wrench_out[0] + R[0, 1] * wrench_out[1] + R[0, 2] * wrench_out[2]
        xn = R[0, 0] * x[0] + R[0, 1] * x[1] + R[0, 2] * x[2]
        u = R[1, 0] * x[0] + R[1, 1] * x[1] + R[1, 2] * x[2]
        vn = 0.0
        for i in range(3):
            vn += R[0, i] * (J[i, 0] * qd[0] + J[i, 1] * qd[1] + J[i, 2] * qd[2])
        t = self.time_fn()
        k = self.estimator.update(t, xn, u, f, vn)
        i = self.n
        if i < self.log_t.shape[0]:
            self.log_t[i] = t
            self.log_f[i] = f
            self.log_x[i] = x
            self.log_v[i] = vn
            self.log_k[i] = k
            self.n = i + 1
        return seq

    def cycles(self):
        """(t from the first cycle, f, x) of the loop's reads (the executive's start() read,
        entry 0, is dropped)."""
        n = self.n
        if n < 2:
            return np.zeros(0), np.zeros(0), np.zeros((0, 3))
        return self.log_t[1:n] - self.log_t[1], self.log_f[1:n], self.log_x[1:n]

    def tare(self, *a, **kw):
        return self.inner.tare(*a, **kw)

    def close(self):
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()

    def __getattr__(self, name):
        return getattr(self.inner, name)


def warm_up_kernels() -> None:
    """Compile / load the sensor wrapper's and the estimator's kernels (scratch buffers)."""
    from calibration.environment import rls_update

    q, w, o = np.zeros(3), np.zeros(6), np.zeros(6)
    wrist_to_base(q, w, o)
    p = nominal().vec
    forward_kinematics(p, q, np.zeros(3))
    jacobian(p, q, np.zeros((3, 3)))
    rls_update(np.zeros(4), np.eye(4), np.ones(4), 1.0, 1.0, np.zeros(4))
    from firmware_py.tool_compensation import subtract_tool_wrench

    subtract_tool_wrench(np.array([1.0, 0.0, 0.0, 0.0, 9.81]), np.zeros(6), q, np.zeros(6))


# -- a tool on the sensor ------------------------------------------------------------------------
TOOL_MASS_MAX = 50.0        # kg, as the emulator's --tool


def parse_tool(text, seed: int = 0):
    """``--tool``: None / "none" (no tool), "seed" (the tool ``nnctl calibrate tool
    --emulator-seed SEED`` identifies: :func:`hil.imperfections.draw_tool`) or "KG,X,Y,Z"
    (mass, CoG in the sensor frame, m) -> None or (mass, (x, y, z))."""
    if text is None or (isinstance(text, str) and text.strip().lower() == "none"):
        return None
    allowed = "none, seed, or KG,X,Y,Z: a mass in (0, 50] kg and a CoG within 2 m (sensor frame)"
    if isinstance(text, str) and text.strip().lower() == "seed":
        from hil.imperfections import draw_tool

        d = draw_tool(seed)
        return float(d["tool_mass"]), tuple(float(c) for c in d["tool_cog"])
    try:
        v = [float(x) for x in (text.split(",") if isinstance(text, str) else
                                (text[0], *text[1]))]
    except (TypeError, ValueError, IndexError):
        v = []
    if len(v) != 4 or not all(math.isfinite(x) for x in v) or not 0 < v[0] <= TOOL_MASS_MAX \
            or not all(abs(c) < 2.0 for c in v[1:]):
        raise ConfigError("tool", text, allowed)
    return v[0], tuple(v[1:])


def tare_only_error(setup, mass: float, cog, q_tare=None, every: int = 10) -> dict:
    """What a tare at ``q_tare`` (default: the start pose) leaves of a tool's weight along the
    scenario's path: R(q) (W_g(q) - W_g(q_tare)) in the base frame at the table's poses,
    along n and along the move (N)."""
    tool = np.array([float(mass), *map(float, cog), setup.model.params.g])
    q_t = setup.q0 if q_tare is None else np.asarray(q_tare, float)
    w0, w, b = np.zeros(6), np.zeros(6), np.zeros(6)
    tool_gravity_wrench(tool, q_t, w0)
    R = setup.table.frame
    rows = list(range(0, setup.table.n, every)) + [setup.table.n - 1]
    fn, ft = np.zeros(len(rows)), np.zeros(len(rows))
    for i, k in enumerate(rows):
        q = setup.model.ik(setup.table.x[k])
        tool_gravity_wrench(tool, q, w)
        w -= w0
        wrist_to_base(q, w, b)
        fn[i] = R[0] @ b[0:3]
        ft[i] = R[1] @ b[0:3]
    return {"normal_max_abs_n": float(np.max(np.abs(fn))), "normal_end_n": float(fn[-1]),
            "tangent_max_abs_n": float(np.max(np.abs(ft))), "tangent_end_n": float(ft[-1])}


# -- the setup run_hil takes ---------------------------------------------------------------------
class ForceSetup:
    """Everything a HIL force run needs before any hardware exists (the extension point of
    :func:`hil.runner.run_hil`: controller, table, n_steps, T, q0/qd0, final_reference, score,
    emulator_argv, wrap_force_sensor)."""

    controller_name = "raic"

    def __init__(self, scenario: str, *, T: float = 0.005, eta: float | None = None,
                 noise_pct: float | None = None, force_unstable: bool = False,
                 tool=None, calibration=None, calibration_path: str | None = None,
                 conditions: str = scn.DEFAULT_CONDITIONS):
        """``tool``: None or (mass kg, CoG m) of a tool on the emulator's sensor (its hidden
        truth); ``calibration``: a :class:`firmware_py.calibration_file.CalibrationFile` whose tool values
        the controller side compensates (None: tare only); ``conditions``: the world
        (:data:`hil.scenarios.CONDITIONS`: the hidden surface and the approach)."""
        self.scenario = scn.get(scenario, conditions)
        sc = self.scenario
        self.T = T
        self.noise_pct = sc.noise_pct if noise_pct is None else float(noise_pct)
        if not (math.isfinite(self.noise_pct) and 0.0 <= self.noise_pct <= 0.5):
            raise ConfigError("noise-pct", noise_pct, "a fraction in [0, 0.5] (0.01 = 1 %)")
        self.model = RobotModel(nominal())
        self.table, self.start, self.ze_hat = scn.task_table(sc, T)
        self.n_steps = self.table.n - 1
        self.controller = scn.make_controller(sc, self.model, T, self.table, eta=eta,
                                              force_unstable=force_unstable)
        self.eta = self.controller.eta
        self.q0 = self.model.ik(self.start)
        self.qd0 = np.zeros(3)
        self.env = scn.environment(sc)
        self.sensor = None
        self.tool = None if tool is None else parse_tool((tool[0], tuple(tool[1])))
        self.calibration = calibration
        self.calibration_path = calibration_path
        self.tool_cal = None if calibration is None else calibration.tool()
        self.compensation = None        # the ToolCompensation, once the sensor exists

    # run_hil hooks --------------------------------------------------------------------------------
    def final_reference(self):
        from firmware_py.system.setup import reference_at

        return reference_at(self.table, self.n_steps)

    def emulator_argv(self) -> list:
        env = self.env
        v3 = lambda a: ",".join(repr(float(x)) for x in a)   # noqa: E731
        argv = ["--contact", env.surface, "--contact-p0", v3(env.p0),
                "--contact-normal", v3(env.normal), "--contact-tangent", v3(env.tangent),
                "--contact-ke", repr(float(self.scenario.ke)),
                "--contact-be", repr(float(self.scenario.be)),
                "--ft-noise-pct", repr(self.noise_pct)]
        if env.surface == "curved":
            argv += ["--contact-radius", repr(float(self.scenario.radius)),
                     "--contact-centre", repr(float(scn.TRAVEL / 2))]
        if self.tool is not None:
            argv += ["--tool", ",".join(repr(float(v)) for v in (self.tool[0], *self.tool[1]))]
        return argv

    def make_estimator(self) -> OnlineStiffness:
        # threshold from the sensor's noise at the task force: 1 % of 20 N plus the white noise
        return OnlineStiffness(noise=self.noise_pct * self.scenario.fd + 0.05, f_min=1.0)

    def wrap_force_sensor(self, sensor, drives):
        """``sensor``: the serial driver, already tared by the runner in free space at the start
        pose q0 (the emulator holds the arm there until enable). With tool values the wrist
        sensor reads through a ToolCompensation (sensor frame, before the rotation) that takes
        the pose from the drives' own q array; the tare wins over the file's
        ``force_sensor.bias``: it removed the bias as it is now plus the weight at q0, so the
        compensation subtracts W_g(q) - W_g(q0)."""
        if self.tool_cal is not None:
            m, cog = self.tool_cal
            self.compensation = ToolCompensation(drives, sensor, m, cog, g=self.model.params.g,
                                                 q=drives.q)
            self.compensation.tared_at(self.q0)
            sensor = self.compensation.force_sensor
        self.sensor = WristForceSensor(sensor, drives.q, drives.qd, self.table.frame,
                                       drives.time_fn, model=self.model,
                                       estimator=self.make_estimator(),
                                       capacity=self.n_steps + 64)
        warm_up_kernels()       # before enable(): a first call compiling in-loop faults the drives
        return self.sensor

    def score(self, rec, *, truth=None, emu_report=None, stopped_reason=None, **_) -> dict:
        s = self.sensor
        t, f, x = s.cycles()
        hidden = (emu_report or {}).get("contact")
        fe_true = t_true = None
        if truth is not None and "f_contact" in truth:
            t_true = truth["t"]
            fe_true = truth["f_contact"] @ self.table.frame[0]
        out = score_run(self, t, f, x, s.estimator, hidden=hidden,
                        t_true=t_true, fe_true=fe_true, stopped_reason=stopped_reason)
        out["tool"] = self.tool_report()
        return out

    def tool_report(self) -> dict:
        """The ``tool`` block: the emulator's tool, the compensation, what tare alone leaves."""
        em = None if self.tool is None else {"mass_kg": self.tool[0], "cog_m": list(self.tool[1])}
        comp = None
        if self.tool_cal is not None:
            comp = {"mass_kg": float(self.tool_cal[0]), "cog_m": list(self.tool_cal[1]),
                    "source": self.calibration_path,
                    "offset": "tare at the start pose (the file's force_sensor.bias unused)",
                    "q_tare": self.q0.tolist()}
        out = {"emulator": em, "compensation": comp, "tare_only_error": None}
        if self.tool is not None:
            out["tare_only_error"] = tare_only_error(self, *self.tool)
        return out


# -- scoring ---------------------------------------------------------------------------------------
def _window(t, lo, hi):
    return (t >= lo) & (t <= hi)


def force_block(t, f, sc, table_T):
    """Overshoot, settling, motion band and steady error of one force trace."""
    fd = np.full(len(t), float(sc.fd))
    m = force_metrics(t, f, fd, None, band_frac=BAND_FRAC, band_min=0.0, hold=0.5,
                      contact_level=1.0)
    m10 = force_metrics(t, f, fd, None, band_frac=0.10, band_min=0.0, hold=0.5,
                        contact_level=1.0)
    mv = _window(t, sc.approach_s, sc.approach_s + sc.move_s)
    hold = _window(t, sc.approach_s - 1.0, sc.approach_s)
    end = t >= sc.approach_s + sc.move_s
    dev = (f[mv] - sc.fd) / sc.fd if mv.any() else np.zeros(0)
    return {
        "contact_s": m["contact_s"],
        "overshoot_pct": m["overshoot_pct"],
        "peak_n": float(np.max(f)) if len(f) else None,
        "settling_s": m["settling_s"],
        "settling_band_pct": 100 * BAND_FRAC,
        "settling_10pct_s": m10["settling_s"],
        "motion_max_dev_pct": float(100 * np.max(np.abs(dev))) if dev.size else None,
        "motion_min_n": float(np.min(f[mv])) if mv.any() else None,
        "motion_max_n": float(np.max(f[mv])) if mv.any() else None,
        "motion_rms_error_n": float(np.sqrt(np.mean((f[mv] - sc.fd) ** 2))) if mv.any() else None,
        "steady_error_n": float(np.mean(sc.fd - f[hold])) if hold.any() else None,
        "final_error_n": float(np.mean(sc.fd - f[end])) if end.any() else None,
    }


def score_run(setup: ForceSetup, t, f, x, estimator, *, hidden=None, t_true=None, fe_true=None,
              stopped_reason=None) -> dict:
    sc, table = setup.scenario, setup.table
    k = np.minimum(np.rint(t / setup.T).astype(np.int64), table.n - 1)
    ex = table.x[k, 0] - x[:, 0]
    ey = table.x[k, 1] - x[:, 1]
    mv = _window(t, sc.approach_s, sc.approach_s + sc.move_s)
    fin = t >= sc.approach_s + sc.move_s
    travel = (float(x[fin, 0].mean() - x[t <= sc.approach_s, 0].mean())
              if fin.any() and (t <= sc.approach_s).any() else None)
    out = {
        "scenario": sc.name, "title": sc.title,
        "controller": "raic", "controller_title": "robust adaptive impedance (8.11-8.18, "
                                                  "8.35-8.42), time-delay inner loop",
        "impedance": {"M": scn.IMPEDANCE_M, "B_xyz": list(scn.IMPEDANCE_B),
                      "K_xyz": list(scn.IMPEDANCE_K), "K_contact_n": 0.0},
        "gains": {"kp": setup.controller.gains.kp.tolist(), "kd": setup.controller.gains.kd.tolist(),
                  "frame": "[n = -z, x, y]"},
        "eta": setup.eta, "T": setup.T, "fd_n": sc.fd,
        "conditions": sc.conditions,
        "world": {"ke_n_per_m": sc.ke, "be_n_s_per_m": sc.be, "standoff_m": sc.standoff,
                  "location_error_m": sc.location_error, "note": sc.world or None},
        "stability": dict(scn.stability_report(sc, setup.T, setup.eta),
                          loop_modes=scn.loop_modes(sc, setup.T, setup.eta)),
        "task": {"surface_z_told_m": setup.ze_hat, "location_error_m": sc.location_error,
                 "standoff_m": sc.standoff, "approach_s": sc.approach_s, "move_s": sc.move_s,
                 "travel_m": scn.TRAVEL, "noise_pct": setup.noise_pct},
        "force": force_block(t, f, sc, setup.T),
        "position_x": {
            "rms_error_mm": float(1e3 * np.sqrt(np.mean(ex[mv] ** 2))) if mv.any() else None,
            "max_error_mm": float(1e3 * np.max(np.abs(ex[mv]))) if mv.any() else None,
            "final_error_mm": float(1e3 * np.mean(ex[fin])) if fin.any() else None,
            "travel_m": travel,
            "y_max_error_mm": float(1e3 * np.max(np.abs(ey[mv]))) if mv.any() else None},
        "thesis": {"overshoot_pct": 60.0, "settling_s": 2.0, "motion_band_pct": 20.0,
                   "note": sc.thesis},
        "thesis_bands": None,
        "cycles_logged": int(len(t)),
    }
    hk = hs = None
    if hidden is not None:
        hk = hidden.get("ke_n_per_m")
        if math.isfinite(estimator.u_c):
            from hil.environment import Environment

            kw = {"p0": hidden["p0"], "normal": hidden["normal"], "tangent": hidden["tangent"]}
            if hidden["surface"] == "curved":
                kw.update(radius=hidden["radius"], centre=hidden["centre"])
            env = Environment(hidden["surface"], float(hk), **kw)
            n = np.array(hidden["normal"])
            uu = estimator.u_c - float(np.array(hidden["tangent"]) @ env.p0)
            hs = float(n @ env.p0 + env.offset(uu))
        out["hidden"] = {"ke_n_per_m": hk, "surface": hidden.get("surface"),
                         "p0": hidden.get("p0"), "ft_noise_pct": hidden.get("ft_noise_pct")}
    out["thesis_bands"] = thesis_bands(out["force"])
    out["ke_online"] = estimator.report(hk, hs)
    if fe_true is not None and len(fe_true):
        out["force_true"] = force_block(t_true - t_true[0], fe_true, sc, setup.T)
    if stopped_reason:
        out["safe_stop"] = stopped_reason
    diag = setup.controller.diagnostics()
    if diag:
        out["diagnostics"] = diag
    return out


# -- entry points --------------------------------------------------------------------------------
def run_scenario_hil(scenario: str, *, clock: str = "realtime", transport: str = "socketcand",
                     rate: float = 200.0, eta: float | None = None,
                     noise_pct: float | None = None, seed: int = 0,
                     tool=None, calibration: str | None = None,
                     conditions: str = scn.DEFAULT_CONDITIONS, **kw) -> dict:
    """``nnctl hil --scenario``: the scenario through :func:`hil.runner.run_hil`.

    ``tool``: a tool on the emulator's sensor (``--tool``: None, "seed", "KG,X,Y,Z" or
    (mass, cog)); ``calibration``: a calibration file (``nnctl calibrate``): its tool values
    compensate the sensor, its encoder / amplifier values (if any) go to the drivers as in a
    joint-space ``nnctl hil --calibration``; ``conditions``: the world (``--conditions``:
    firmware, the default, or thesis; :func:`hil.scenarios.get`)."""
    from hil.runner import run_hil

    if scenario not in scn.SCENARIOS:
        raise ConfigError("scenario", scenario, "one of " + ", ".join(scn.SCENARIOS))
    scn.check_conditions(conditions)
    if transport not in ("socketcand", "slcan"):
        raise ConfigError("transport", transport, "socketcand or slcan (the contact environment "
                          "lives in the emulator process)")
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ConfigError("rate", rate, "a control rate in Hz")
    tool = tool if tool is None or isinstance(tool, str) else (tool[0], tuple(tool[1]))
    tool = parse_tool(tool, seed)
    cal = None
    if calibration is not None:
        from firmware_py import calibration_file as cf

        from hil.calibration_campaign import robot_id

        # a bad file, or one of another robot than this emulator: ConfigError naming the field
        cal = cf.load(calibration, robot_id=robot_id(seed, kw.get("imperfections", "default")))
        kw.setdefault("calibration", cal.drive_calibration())
        kw.setdefault("torque_offset", cal.torque_offset())
    setup = ForceSetup(scenario, T=1.0 / rate, eta=eta, noise_pct=noise_pct, tool=tool,
                       calibration=cal, calibration_path=calibration, conditions=conditions)
    r = run_hil("raic", scenario, rate=rate, transport=transport, clock=clock, seed=seed,
                ft=True, setup=setup, **kw)
    r["_setup"] = setup             # for the caller's figure (lab.force_scenarios.figure)
    return r
