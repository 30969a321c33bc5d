"""Controller.restart: a resume after a safe stop keeps what the controller learned on line
(network weights, Craig's estimates, both networks of the indirect inverse) while reset()
would throw it away."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers import Measurement, Reference
from firmware_py.model import RobotModel, nominal, true_robot
from hil.plant import Plant
from firmware_py.system.setup import default_gains


def _learn(name, cycles=200):
    T = 0.005
    chapter = ctl.CONTROLLERS[name][1]
    tb = trajectories.make("circle", chapter=chapter).table(T)
    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset(default_gains(chapter)), T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    m, r, tau = Measurement(), Reference(), np.zeros(3)
    for k in range(cycles):
        m.q[:], m.qd[:] = plant.q, plant.qd
        r.q[:], r.qd[:], r.qdd[:] = tb.q[k], tb.qd[k], tb.qdd[k]
        if k == 0:
            c.reset(m, r)
        c.update(k * T, T, m, r, tau)
        plant.command(tau)
        plant.advance()
    return c, m, r


@pytest.mark.parametrize("name", ["craig", "indirect-inverse", "rct1", "nn-fb"])
def test_restart_keeps_what_was_learned_and_reset_does_not(name):
    c, m, r = _learn(name)
    learned = [a.copy() for a in c.learned()]
    assert learned and all(np.all(np.isfinite(a)) for a in learned)
    c.restart(m, r)
    for a, k in zip(c.learned(), learned):
        np.testing.assert_array_equal(a, k)
    c.reset(m, r)                         # the contrast: reset starts learning from scratch
    assert any(not np.array_equal(a, k) for a, k in zip(c.learned(), learned)), name


def test_controllers_without_learned_state_restart_like_reset():
    c, m, r = _learn("pd", 20)
    assert c.learned() == ()
    c.restart(m, r)                       # no error, nothing to keep
