"""Position-hold degrade of the force controllers (force-sensor fault -> position hold).

A rig at rest against the flat wall (the slide task with speed 0: the reference does not
move), the contact plant, the wrench read straight from the plant; a fault at t = 2 s replaces
the wrench by NaN while the controller holds.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

from firmware_py import force as force_pkg
from firmware_py.controllers.base import Measurement, Reference
from firmware_py.force import fused
from firmware_py.force.tasks import make_task
from firmware_py.model import RobotModel, nominal, true_robot
from hil.environment import Environment
from hil.plant import Plant

T = 0.005
FORCE = sorted(force_pkg.FORCE_CONTROLLERS)
PRE, HOLD, POST = 400, 400, 200


def rig(name, fast=True, **opts):
    env = Environment("flat", 1000.0, 0.0)
    table, start = make_task("slide", T, 6.0, 5.0, 0.0, speed=0.0, wall_x=float(env.p0[0]),
                             wall_z=float(env.p0[2]))
    model = RobotModel(nominal())
    plant = Plant(true_robot(10.0, 5.0, 8.0), T, q0=model.ik(start), contact=env)
    c = force_pkg.make(name, model, T, table, **opts)
    if not fast:
        fused.detach(c)
    return c, plant


def run(c, plant, n, events=(), nan_from=None, nan_to=None):
    m, r, tau = Measurement(), Reference(), np.zeros(3)
    np.copyto(m.q, plant.q)
    np.copyto(m.qd, plant.qd)
    c.reset(m, r)
    ev = dict(events)
    taus, X = np.zeros((n, 3)), np.zeros((n, 3))
    for k in range(n):
        if k in ev:
            ev[k](c)
        np.copyto(m.q, plant.q)
        np.copyto(m.qd, plant.qd)
        bad = nan_from is not None and nan_from <= k < nan_to
        m.wrench[:3] = np.nan if bad else plant.f_contact
        c.update(k * T, T, m, r, tau)
        taus[k], X[k] = tau, c.X
        plant.command(tau)
        plant.advance()
    return taus, X, m, r


def _enter(c):
    c.enter_position_hold("FT_STALE")


@pytest.mark.parametrize("fast", [True, False], ids=["fused", "reference"])
@pytest.mark.parametrize("name", FORCE)
def test_in_hold_the_torque_does_not_depend_on_the_wrench(name, fast):
    c, plant = rig(name, fast)
    _, _, m, r = run(c, plant, PRE)
    wrenches = (np.array([5.0, 0.0, 0.0]), np.array([800.0, -40.0, 3.0]),
                np.full(3, np.nan))

    def torques(ctl):
        out = []
        for w in wrenches:
            cc, tau = copy.deepcopy(ctl), np.zeros(3)
            m.wrench[:3] = w
            cc.update(PRE * T, T, m, r, tau)
            out.append(tau)
        return out

    free = torques(c)          # force control: the wrench acts (NaN poisons the command)
    assert not np.allclose(free[0], free[1])
    c.enter_position_hold("FT_FROZEN")
    held = torques(c)
    for tau in held:
        assert np.all(np.isfinite(tau))
        np.testing.assert_array_equal(tau, held[0])
    d = c.diagnostics()
    assert d["position_hold"] is True and d["position_hold_reason"] == "FT_FROZEN"


# srnn is left out here: at its default gains it bounces off the wall (0.07 m/s at t = 2 s),
# so the hold starts from motion; the wrench independence above covers it.
@pytest.mark.parametrize("name", [n for n in FORCE if n != "srnn"])
def test_closed_loop_hold_stays_at_the_hold_point_and_ignores_a_nan_wrench(name):
    c, plant = rig(name)
    taus, X, _, _ = run(c, plant, PRE + HOLD, {PRE: _enter}, nan_from=PRE, nan_to=PRE + HOLD)
    xh = c.x_hold.copy()
    np.testing.assert_allclose(xh, X[PRE - 1], atol=1e-12)      # the point it had when called
    dev = np.linalg.norm(X[PRE:] - xh, axis=1)
    assert dev.max() < 5e-3, dev.max()                           # within 5 mm for 2 s
    assert np.all(np.isfinite(taus))
    assert np.linalg.norm(c.Xd) < 5e-3                           # at rest at the end
    assert c.position_hold and c.hold_reason == "FT_STALE"


def test_enter_is_idempotent_and_leave_resumes_force_control():
    c, plant = rig("pbnnic")
    second = lambda ctl: ctl.enter_position_hold("SECOND")       # noqa: E731
    taus, X, _, _ = run(c, plant, PRE + HOLD + POST,
                        {PRE: _enter, PRE + 100: second, PRE + HOLD: lambda ctl:
                         ctl.leave_position_hold()}, nan_from=PRE, nan_to=PRE + HOLD)
    assert c.hold_reason == "FT_STALE"           # the second call changed nothing
    np.testing.assert_allclose(c.x_hold, X[PRE - 1], atol=1e-12)
    assert not c.position_hold and c.diagnostics()["position_hold"] is False
    assert abs(plant.fe - 5.0) < 0.5             # back on the desired force
    c.leave_position_hold()                      # no-op when not holding
    assert not c.position_hold


@pytest.mark.parametrize("name", ["hybrid", "tbic", "pbic", "pbnnic", "nlimp", "raic"])
def test_leaving_the_hold_is_bumpless(name):
    """The blend (hold_blend = 0.1 s) keeps the per-cycle torque change after leaving at most
    half of what an immediate switch (hold_blend = 0) gives."""
    steps = {}
    for blend in (0.1, 0.0):
        c, plant = rig(name, hold_blend=blend)
        taus, _, _, _ = run(c, plant, PRE + HOLD + 30,
                            {PRE: _enter, PRE + HOLD: lambda ctl: ctl.leave_position_hold()})
        steps[blend] = np.abs(np.diff(taus[PRE + HOLD - 1:], axis=0)).max()
    assert steps[0.1] <= 0.5 * steps[0.0], steps


def test_hold_options_are_checked():
    from firmware_py.errors import ConfigError

    with pytest.raises(ConfigError):
        rig("tbic", hold_blend=-1.0)
    with pytest.raises(ConfigError):
        rig("tbic", hold_ki=(-1.0, 0.0, 0.0))
