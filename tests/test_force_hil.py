"""The 8.2.6 PUMA force experiment in HIL (hil/force_hil.py, hil/scenarios.py): the contact
environment in the emulator, the wrist sensor's frame, the on-line k_e estimate (7.25)."""
from __future__ import annotations

import dataclasses
import functools
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.environment import OnlineStiffness, rls_update
from firmware_py.errors import ConfigError
from hil import scenarios as scn
from hil.environment import Environment
from hil.force_hil import ForceSetup, run_scenario_hil, wrist_to_base
from firmware_py.model.kinematics import sensor_rotation

angles = st.floats(-3.0, 3.0, allow_nan=False)
forces = st.floats(-100.0, 100.0, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.tuples(angles, angles, angles), st.lists(forces, min_size=6, max_size=6))
def test_wrist_to_base_is_the_sensor_rotation(q, w):
    q, w = np.array(q), np.array(w)
    out = np.zeros(6)
    wrist_to_base(q, w, out)
    R = sensor_rotation(q)
    assert out[0:3] == pytest.approx(R @ w[0:3], abs=1e-9)
    assert out[3:6] == pytest.approx(R @ w[3:6], abs=1e-9)
    ref = np.zeros(6)
    wrist_to_base.py_func(q, w, ref)
    assert out == pytest.approx(ref, abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.floats(0.3, 3.0), st.floats(-0.25, 0.25))
def test_curved_sheet_profile_and_slope(radius, u):
    env = Environment("curved", 1e4, radius=radius, centre=0.0, p0=(0.4, 0.1, 0.3),
                      normal=(0, 0, -1), tangent=(1, 0, 0))
    s = env.offset(u)
    assert s == pytest.approx(radius - math.sqrt(radius ** 2 - u ** 2), abs=1e-12)
    h = 1e-6
    from hil.environment import surface_offset

    slope = surface_offset(env.params, u)[1]
    assert slope == pytest.approx((env.offset(u + h) - env.offset(u - h)) / (2 * h), abs=1e-5)
    # 1 mm beyond the sheet along n: 10 N straight along n (frictionless)
    fe, F = env.force(env.surface_point(u) + 0.001 * env.normal)
    assert fe == pytest.approx(10.0, rel=1e-6)
    assert F == pytest.approx([0, 0, -10.0], abs=1e-9)


def test_rls_kernel_matches_reference():
    rng = np.random.default_rng(3)
    th1, th2 = np.zeros(4), np.zeros(4)
    P1, P2 = np.eye(4) * 1e6, np.eye(4) * 1e6
    s1, s2 = np.zeros(4), np.zeros(4)
    true = np.array([2.0, -1.0, 0.5, 3.0])
    for _ in range(50):
        phi = rng.normal(size=4)
        y = phi @ true
        rls_update(th1, P1, phi, y, 0.99, s1)
        rls_update.py_func(th2, P2, phi, y, 0.99, s2)
    assert th1 == pytest.approx(th2, rel=1e-9)
    assert th1 == pytest.approx(true, rel=1e-6)


def _synthetic_task(ke, noise_pct, seed, curved=True, bounce=True):
    """Contact transient at u = 0, then a slide over a curved sheet at constant force."""
    rng = np.random.default_rng(seed)
    T = 0.005
    t = np.arange(0, 8.0, T)
    u = np.where(t < 2.0, 0.0, 0.25 * np.clip((t - 2.0) / 6.0, 0, 1))
    xe = (1.0 - np.sqrt(1.0 - (u - 0.125) ** 2)) if curved else 0.0 * u
    d = 20.0 / ke * (1 - np.exp(-t / 0.1) * np.cos(30 * t))          # overshooting penetration
    if bounce:
        d[20:26] = -0.0005                                              # a lift-off: f = 0
    x = xe + d
    f = np.maximum(ke * d, 0.0)
    f = f * (1 + rng.uniform(-noise_pct, noise_pct, f.size)) + rng.normal(0, 0.05, f.size)
    v = np.gradient(x, T)
    return t, x, u, f, v


@pytest.mark.parametrize("ke, curved", [(1e4, True), (5e4, False)])   # as the two scenarios
def test_online_stiffness_recovers_ke_and_surface(ke, curved):
    t, x, u, f, v = _synthetic_task(ke, 0.01, seed=1, curved=curved)
    est = OnlineStiffness(noise=0.25)
    for k in range(t.size):
        est.update(t[k], x[k], u[k], f[k], v[k])
    assert est.k_hat == pytest.approx(ke, rel=0.02)
    xe_c = 1.0 - math.sqrt(1.0 - 0.125 ** 2) if curved else 0.0   # under the first contact
    # x_e(u) is modelled quadratic; the circle's quartic term over +-12.5 cm is ~30 um
    assert est.surface == pytest.approx(xe_c, abs=1e-4)
    assert est.contacts >= 1 and est.samples > 1000
    rep = est.report(ke, xe_c)
    assert abs(rep["ke_error_pct"]) < 2.0


def test_online_stiffness_needs_the_surface_shape_terms():
    """A model with a fixed surface (no u terms) reads the slide over the bump as a softer
    environment: the shape terms are what keeps the estimate right."""
    t, x, u, f, v = _synthetic_task(1e4, 0.01, seed=2)
    est = OnlineStiffness(noise=0.25)
    flat = OnlineStiffness(noise=0.25)
    for k in range(t.size):
        est.update(t[k], x[k], u[k], f[k], v[k])
        flat.update(t[k], x[k], 0.0, f[k], v[k])       # u frozen: the x_e(u) terms see nothing
    assert est.k_hat == pytest.approx(1e4, rel=0.02)
    assert abs(flat.k_hat - 1e4) > 0.2e4


def test_online_stiffness_no_contact_no_estimate():
    est = OnlineStiffness(noise=0.25)
    rng = np.random.default_rng(0)
    for k in range(500):
        est.update(k * 0.005, 0.3 + 1e-4 * k, 0.0, rng.normal(0, 0.05), 0.0)
    assert not est.in_contact and est.samples == 0 and math.isnan(est.k_hat)
    assert est.report()["ke"] is None


def test_scenarios_are_within_raic_stability_bound():
    for name, sc in scn.SCENARIOS.items():
        rep = scn.stability_report(sc)
        assert rep["design"]["stable"] and rep["hidden"]["stable"], name
        assert sc.eta < rep["design"]["eta_star"]
    # raic refuses an eta outside the exact bound at the design stiffness
    star = scn.stability_report(scn.SCENARIOS["fig-8.15"])["design"]["eta_star"]
    with pytest.raises(ConfigError) as e:
        ForceSetup("fig-8.15", eta=1.5 * star)
    assert e.value.field == "eta"


def test_scenario_table_and_geometry():
    s = ForceSetup("fig-8.16")
    sc = s.scenario
    assert s.table.n == int(round(sc.duration / s.T)) + 1
    x = s.table.x
    assert x[0, 0] == pytest.approx(scn.PATH_X0) and x[-1, 0] == pytest.approx(scn.PATH_X0 + 0.25)
    k_end = int(round((sc.approach_s + sc.move_s) / s.T))
    assert x[k_end, 0] == pytest.approx(scn.PATH_X0 + 0.25, abs=1e-9)
    # the controller is told a surface beyond the true one; it starts above the true one
    z_true = scn.contact_height(sc)
    assert s.ze_hat == pytest.approx(z_true - sc.location_error)
    assert s.start[2] == pytest.approx(z_true + sc.standoff)
    assert s.env.force(s.start)[0] == 0.0
    assert "--contact" in s.emulator_argv() and "curved" in s.emulator_argv()


def test_emulate_contact_options_build_the_hidden_environment():
    from hil.emulator import add_arguments, build
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--port", "0", "--contact", "curved", "--contact-p0", "0.3,0.1,0.3",
                         "--contact-normal", "0,0,-1", "--contact-tangent", "1,0,0",
                         "--contact-ke", "12000", "--contact-radius", "2", "--contact-centre",
                         "0.1", "--ft-noise-pct", "0.01"])
    emu, server, slcan, ft = build(args)
    try:
        assert emu.contact.surface == "curved" and emu.contact.ke(0.0) == 12000.0
        assert emu.contact.offset(0.1) == 0.0 and emu.contact.offset(0.3) > 0.0
        assert emu.ft_noise_pct == 0.01
        truth = emu.stats()["contact"]
        assert truth["radius"] == 2.0 and truth["ke_n_per_m"] == 12000.0
    finally:
        for dev in (server, slcan, ft):
            if dev is not None:
                dev.close()
    for argv, field in ((["--contact", "wall"], "contact"),
                        (["--contact", "flat", "--contact-ke", "-5"], "contact-ke"),
                        (["--contact", "flat", "--contact-normal", "0,0"], "contact-normal"),
                        (["--contact", "curved", "--contact-radius", "0"], "contact-radius"),
                        (["--ft-noise-pct", "2"], "ft-noise-pct")):
        with pytest.raises(ConfigError) as e:
            build(p.parse_args(["--port", "0", "--no-ft"] + argv))
        assert e.value.field == field


def test_cli_bad_scenario_is_exit_2():
    r = subprocess.run([sys.executable, "-m", "nnctl", "hil", "--scenario",
                        "fig-9.99"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "scenario" in r.stderr and "Traceback" not in r.stderr


def test_scenario_lockstep_hil_identifies_ke(monkeypatch):
    """fig-8.16 through the real drivers against the emulator process (lockstep, socketcand,
    1 % F/T noise), shortened to a 5 s approach + 3 s move (5 x the speed: the force band of the
    move is not the thesis's here): the force settles before the move, the arm travels the 25 cm,
    and the on-line k_e is within 5 % of the emulator's hidden one."""
    short = dataclasses.replace(scn.SCENARIOS["fig-8.16"], approach_s=5.0, move_s=3.0,
                                hold_s=0.5, blend_s=0.5)
    monkeypatch.setitem(scn.SCENARIOS, "fig-8.16", short)
    r = run_scenario_hil("fig-8.16", clock="lockstep")
    assert "safe_stop" not in r
    assert r["hidden"]["ke_n_per_m"] == short.ke               # from the emulator's report
    k = r["ke_online"]
    assert abs(k["ke"] - short.ke) / short.ke < 0.05
    assert abs(k["surface_error_mm"]) < 0.5
    f = r["force"]
    assert f["contact_s"] is not None and f["contact_s"] < 0.5
    assert abs(f["steady_error_n"]) < 0.05 * short.fd      # settled before the move
    assert abs(r["force_true"]["steady_error_n"]) < 0.05 * short.fd
    assert r["position_x"]["travel_m"] == pytest.approx(0.25, abs=0.002)
    assert r["loop"]["missed"] == 0 and r["bus"]["frames_lost"] == 0



def test_scenario_lockstep_hil_is_deterministic(monkeypatch):
    """Lockstep force HIL gives the same bits twice (fig-8.16 shortened to 2.5 s, the emulator
    process over socketcand, F/T noise on): the F/T frame of each cycle is the one sampled at
    that cycle's SYNC, whatever the wall clock did meanwhile (tare, warm-up, a slow cycle)."""
    from drivers.serial_ft import SerialForceSensor
    from hil import force_hil

    short = dataclasses.replace(scn.SCENARIOS["fig-8.16"], approach_s=1.0, move_s=1.0,
                                hold_s=0.5, blend_s=0.3)
    monkeypatch.setitem(scn.SCENARIOS, "fig-8.16", short)
    logs, seqs = [], []
    score_run = force_hil.score_run

    def keep_log(setup, t, f, x, estimator, **kw):
        logs.append((t.copy(), f.copy(), x.copy(), kw["fe_true"].copy(),
                     setup.sensor.log_k[:setup.sensor.n].copy()))
        return score_run(setup, t, f, x, estimator, **kw)

    read = SerialForceSensor.read

    def keep_seq(self, w):
        seq = read(self, w)
        seqs[-1].append(seq)
        return seq

    monkeypatch.setattr(force_hil, "score_run", keep_log)
    monkeypatch.setattr(SerialForceSensor, "read", keep_seq)
    runs = []
    for _ in range(2):
        seqs.append([])
        runs.append(run_scenario_hil("fig-8.16", clock="lockstep", seed=17))
    a, b = runs
    for r in runs:
        assert "safe_stop" not in r and r["force"]["contact_s"] is not None
        ft = r["ft"]
        assert ft["follows_sync"] and ft["stale_reads"] == 0 and ft["resyncs"] == 0
    for x, y in zip(*logs):
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True)
    assert len(logs[0][1]) == 500 and np.std(logs[0][1]) > 1.0      # a real force trace
    for key in ("force", "force_true", "ke_online", "position_x", "cycles_logged"):
        assert a[key] == b[key], key
    # one sensor frame per SYNC: start() and cycle 0 share SYNC 0's, then +1 per cycle
    for s in seqs:
        d = np.diff(np.array(s) & 0xFFFF) & 0xFFFF
        assert d[0] == 0 and np.all(d[1:] == 1)

# -- a tool on the wrist sensor: tare only vs tool-gravity compensation --------------------------
DEMO_TOOL = (1.5, (0.0, 0.0, 0.05))          # 1.5 kg, CoG 5 cm out along the sensor's z


def _tool_file(path, mass, cog, bias=None):
    from firmware_py import calibration_file as cf

    cal = cf.CalibrationFile(robot_id="emulator-default-seed-0")   # the emulator of seed 0
    cal.set("tool", "mass", mass, 1e-4, "kg", "tool")
    cal.set("tool", "cog", list(cog), [1e-5] * 3, "m (sensor frame)", "tool")
    if bias is not None:
        cal.set("force_sensor", "bias", list(bias), [1e-3] * 6, "N, N m", "tool")
    cf.save(cal, str(path))
    return cf.load(str(path))


def test_parse_tool():
    from hil.force_hil import parse_tool
    from hil.imperfections import draw_tool

    assert parse_tool(None) is None and parse_tool("none") is None
    assert parse_tool("1.5,0,0,0.05") == (1.5, (0.0, 0.0, 0.05))
    d = draw_tool(17)
    assert parse_tool("seed", 17) == (d["tool_mass"], d["tool_cog"])
    for bad in ("1,2", "0,0,0,0", "-1,0,0,0", "51,0,0,0", "1,0,0,3", "1,nan,0,0", "a,b,c,d"):
        with pytest.raises(ConfigError) as e:
            parse_tool(bad)
        assert e.value.field == "tool"
    s = ForceSetup("fig-8.16", tool=DEMO_TOOL)
    argv = s.emulator_argv()
    assert argv[argv.index("--tool") + 1] == "1.5,0.0,0.0,0.05"
    assert "--tool" not in ForceSetup("fig-8.16").emulator_argv()


@settings(max_examples=20, deadline=None)
@given(st.floats(0.2, 5.0), st.tuples(*[st.floats(-0.1, 0.1)] * 3))
def test_tare_only_error_is_the_rotated_weight(mass, cog):
    """What a tare at q0 leaves: g_base m - R(q) R(q0)^T g_base m (the weight is fixed in the
    base frame, the tared part turns with the sensor); along the scenario path, whose
    q2 + q3 turns by ~33 deg, that is mg (1 - cos 33 deg) along n at the end."""
    from hil.force_hil import tare_only_error

    s = ForceSetup("fig-8.16")
    gb = np.array([0.0, 0.0, -mass * 9.81])
    q_end = s.model.ik(s.table.x[-1])
    err = gb - sensor_rotation(q_end) @ sensor_rotation(s.q0).T @ gb
    r = tare_only_error(s, mass, cog)
    assert r["normal_end_n"] == pytest.approx(s.table.frame[0] @ err, rel=1e-9, abs=1e-9)
    assert r["tangent_end_n"] == pytest.approx(s.table.frame[1] @ err, rel=1e-9, abs=1e-9)
    dq = (q_end[1] + q_end[2]) - (s.q0[1] + s.q0[2])
    assert r["normal_end_n"] == pytest.approx(mass * 9.81 * (1 - math.cos(dq)), rel=1e-9)
    assert r["normal_max_abs_n"] > 0.15 * mass * 9.81      # it matters: 12 % of f_d at 1.5 kg


class _TaredToolSensor:
    """A sensor-frame F/T sensor carrying a tool, tared at q0: R^T f_contact + W_g(q) - W_g(q0)."""

    def __init__(self, drives, mass, cog, q0):
        from firmware_py.tool_compensation import tool_gravity_wrench

        self.drives, self.tool = drives, np.array([mass, *cog, 9.81])
        self.w0 = np.zeros(6)
        tool_gravity_wrench(self.tool, np.asarray(q0, float), self.w0)
        self.f_base = np.zeros(3)
        self.seq = 0

    def read(self, w):
        from firmware_py.tool_compensation import tool_gravity_wrench

        q = self.drives.q
        tool_gravity_wrench(self.tool, q, w)
        w -= self.w0
        w[0:3] += sensor_rotation(q).T @ self.f_base
        self.seq += 1
        return self.seq


def _wrapped(setup):
    from types import SimpleNamespace

    drives = SimpleNamespace(q=setup.q0.copy(), qd=np.zeros(3), time_fn=lambda: 0.0)
    raw = _TaredToolSensor(drives, *DEMO_TOOL, setup.q0)
    return drives, raw, setup.wrap_force_sensor(raw, drives)


@functools.lru_cache(maxsize=1)
def _demo_setups():
    """(compensated, tare-only) setups of fig-8.16 with the demo tool; the file's bias is set
    and must not be used (the start-up tare replaces it)."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        cal = _tool_file(f"{d}/t.toml", *DEMO_TOOL, bias=[5.0] * 6)
    return (ForceSetup("fig-8.16", tool=DEMO_TOOL, calibration=cal),
            ForceSetup("fig-8.16", tool=DEMO_TOOL))


@settings(max_examples=30, deadline=None)
@given(st.floats(-0.4, 0.4), st.floats(-0.6, 0.6), st.lists(st.floats(-30, 30), min_size=3,
                                                             max_size=3))
def test_compensation_acts_in_the_sensor_frame_before_the_rotation(d2, d3, f):
    """WristForceSensor over the calibrated ToolCompensation: at any pose the base-frame
    reading is the contact force alone; tare only, it is off by the rotated weight change."""
    comp, bare = _demo_setups()
    w = np.zeros(6)
    for setup, compensated in ((comp, True), (bare, False)):
        drives, raw, sensor = _wrapped(setup)
        drives.q[:] = setup.q0 + np.array([0.0, d2, d3])
        raw.f_base[:] = f
        sensor.read(w)
        if compensated:
            assert w[0:3] == pytest.approx(f, abs=1e-9)
            assert setup.compensation.q is drives.q          # the pose of this very cycle
        else:
            gb = np.array([0.0, 0.0, -DEMO_TOOL[0] * 9.81])
            err = gb - sensor_rotation(drives.q) @ sensor_rotation(setup.q0).T @ gb
            assert w[0:3] == pytest.approx(np.array(f) + err, abs=1e-9)


def test_compensated_wrist_read_allocates_nothing(tmp_path):
    from test_ring import _growth

    cal = _tool_file(tmp_path / "t.toml", *DEMO_TOOL)
    setup = ForceSetup("fig-8.16", tool=DEMO_TOOL, calibration=cal)
    drives, raw, sensor = _wrapped(setup)
    raw.read = lambda w: 1                   # the fake's own arithmetic allocates; the path not
    w = np.zeros(6)
    _growth(lambda: sensor.read(w), 1000)   # one-time growth of the first window (without the
    # compensation too: the log / estimator, not this path); per read there must be none
    assert _growth(lambda: sensor.read(w), 2000) == _growth(lambda: sensor.read(w), 0)
    assert sensor.n > 3000                   # every read went through the logging path


def test_cli_tool_option_errors_are_exit_2():
    for argv, field in ((["--scenario", "fig-8.16", "--tool", "1,2"], "tool"),
                        (["--controller", "pd", "--trajectory", "circle", "--tool", "1,0,0,0"],
                         "tool"),
                        (["--scenario", "fig-8.16", "--calibration", "/nonexistent/c.toml"],
                         "calibration")):
        r = subprocess.run([sys.executable, "-m", "nnctl", "hil", *argv],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and field in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("compensated", [False, True])
def test_scenario_lockstep_hil_tool_compensation(monkeypatch, tmp_path, compensated):
    """fig-8.16 shortened (1 s approach, the 25 cm in 3 s, 1.5 s hold) through the real drivers
    against the emulator process carrying a 1.5 kg tool (--tool): the sensor is tared at the
    start pose. Tare only, the measured force (what raic holds at f_d) is off the emulator's true
    contact force by the weight's change at the end of the path, ~2.4 N along n; with the
    calibration file's tool the two agree (noise only)."""
    short = dataclasses.replace(scn.SCENARIOS["fig-8.16"], approach_s=1.0, move_s=3.0,
                                hold_s=1.5, blend_s=0.5)
    monkeypatch.setitem(scn.SCENARIOS, "fig-8.16", short)
    cal = str(tmp_path / "t.toml")
    _tool_file(cal, *DEMO_TOOL)
    r = run_scenario_hil("fig-8.16", clock="lockstep", tool="1.5,0,0,0.05",
                         calibration=cal if compensated else None)
    assert "safe_stop" not in r
    tl = r["tool"]
    assert tl["emulator"]["mass_kg"] == 1.5
    assert (tl["compensation"] is not None) == compensated
    expected = tl["tare_only_error"]["normal_end_n"]          # along n at the path's end
    assert 2.0 < expected < 3.0
    # measured - true during the hold after the move: the sensor's error along n
    sensor_err = r["force_true"]["final_error_n"] - r["force"]["final_error_n"]
    if compensated:
        assert abs(sensor_err) < 0.1
    else:
        assert sensor_err == pytest.approx(expected, abs=0.15)
    # before the move (the pose of the tare) both read the contact force alike
    assert abs(r["force_true"]["steady_error_n"] - r["force"]["steady_error_n"]) < 0.15
