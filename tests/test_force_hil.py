"""The 8.2.6 PUMA force experiment in HIL (hil/force_hil.py, hil/scenarios.py): the contact
environment in the emulator, the wrist sensor's frame, the on-line k_e estimate (7.25)."""
from __future__ import annotations

import dataclasses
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
from hil.imperfections import sensor_rotation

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
    r = subprocess.run([sys.executable, "-m", "firmware_py.cli.main", "hil", "--scenario",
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
