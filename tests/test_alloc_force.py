"""Allocation-free force and Cartesian loops (the fused steps of force/fused.py, cartesian/fused.py).

Each force controller runs through the Executive on the contact plant, its wrench read from a
MemoryForceSensor that the ForceSensorModel fills after every period (lab/force_simulation.py's
ContactClock); each Cartesian scheme runs on the free plant as simulate_cartesian does. Counted
with firmware_py.rt.alloccount as in tests/test_alloc_loop.py (its helpers are imported).

What is asserted:
* the controller's own ``update`` makes no allocator call at all (any domain) per cycle;
* the whole loop (executive, drivers, safety, controller, physics, sensor model) makes no more
  Python objects per cycle than the simulated physics alone (hil.plant's contact update and the
  sensor model, measured on a twin) and does not grow;
* the fused step and the numpy reference give the same torques (tight tolerance: the fused
  step replaces LAPACK's solve/SVD by scalar code, see cartesian/kernels.py).
"""
from __future__ import annotations

import copy
import logging

import numpy as np
import pytest

from drivers.base import Hardware
from drivers.memory import MemoryAmplifier, MemoryEncoder, MemoryForceSensor
from firmware_py import force as force_pkg
from firmware_py.cartesian import fused as cfused
from firmware_py.cartesian.schemes import CartesianScheme
from firmware_py.cartesian.table import circle_table
from firmware_py.controllers.base import Gains, Measurement, Reference
from firmware_py.executive import Executive
from firmware_py.force import fused as ffused
from firmware_py.force.tasks import make_task
from firmware_py.model import RobotModel, nominal, true_robot
from firmware_py.rt import alloccount
import firmware_py.executive.cycle as C
from hil.environment import Environment
from hil.force_sensor_model import ForceSensorModel
from lab.force_simulation import ContactClock
from hil.plant import Plant
from lab.simulate import LockstepClock
from test_alloc_loop import N, pytestmark  # noqa: F401  (pytestmark: skip without numba)

T = 0.005
FORCE = sorted(force_pkg.FORCE_CONTROLLERS)
CART = [("none", {}), ("s1", {}), ("s2", {}), ("s3", {}), ("s3", {"inner": "tdc"}),
        ("s4", {"eta": 1e-5}), ("s4", {"eta": 1e-7, "filter": 3}), ("fel", {"eta": 1e-6}),
        ("rct", {"eta": 1e-6, "filter": 2})]


def contact_rig(name, noise=0.0, **opts):
    """(controller, hardware, table, clock, plant) of the tilted-plane circle task (contact)."""
    env = Environment("tilted", 1000.0, 0.0)
    table, start = make_task("circle", T, 4.0, 5.0, 0.0)
    model = RobotModel(nominal())
    plant = Plant(true_robot(10.0, 5.0, 8.0), T, q0=model.ik(start), contact=env)
    fs = MemoryForceSensor()
    hw = Hardware(MemoryEncoder(plant), MemoryAmplifier(plant), fs)
    clock = ContactClock(plant, ForceSensorModel(noise, 0.0, (0.0, 0.0, 0.0), 1), fs.source)
    clock.sample()
    c = force_pkg.make(name, model, T, table, **opts)
    return c, hw, table, clock, plant


def cart_rig(scheme, **opts):
    table = circle_table(T)
    plant = Plant(true_robot(10.0, 5.0, 8.0), T, q0=table.q[0], qd0=table.qd[0])
    g = Gains.of(1e4, 500.0) if scheme in ("fel", "rct") else Gains.of(100.0, 20.0)
    c = CartesianScheme(RobotModel(nominal()), g, T, task=table, scheme=scheme, **opts)
    return c, Hardware(MemoryEncoder(plant), MemoryAmplifier(plant)), table, \
        LockstepClock(plant), plant


@pytest.fixture(scope="module")
def physics_objects():
    """Python objects per period of the simulated physics alone (contact plant + sensor)."""
    _, _, _, clock, plant = contact_rig("tbic")
    r = alloccount.measure(lambda: clock.sleep_until(plant.t + T), 2000)
    assert r["blocks"] == 0
    return r["objects"] / r["n"]


def _measure_loop(c, hw, table, clock):
    logging.disable(logging.CRITICAL)
    try:
        ex = Executive(c, hw, table, clock)
        ex.start()
        r = alloccount.measure(ex.step, N)
        assert ex.stopped_reason is None, ex.stopped_reason
    finally:
        logging.disable(logging.NOTSET)
    return ex, r


@pytest.mark.parametrize("name", FORCE)
def test_force_loop_allocates_nothing_beyond_the_physics(name, physics_objects):
    c, hw, table, clock, _ = contact_rig(name)
    assert c._fast is not None
    if getattr(c, "net", None) is not None:
        c.eta = min(c.eta, 1e-4)          # keep the learning laws finite over 20 000 cycles
    ex, r = _measure_loop(c, hw, table, clock)
    assert r["blocks"] == 0, r
    assert r["objects"] == physics_objects * r["n"], (r, physics_objects)
    assert c.in_contact or name == "hybrid" or c.contact_time is not None
    # the controller alone, on the loop's last measurement: no allocator call in any domain
    rc = alloccount.measure(lambda: c.update(ex.ls.item(C.L_TNOW), T, ex.meas, ex.ref, ex.tau_raw),
                            N)
    assert rc["calls"] == 0 and rc["blocks"] == 0, rc


@pytest.mark.parametrize("name", FORCE)
def test_force_hold_cycles_allocate_nothing(name):
    c, hw, table, clock, _ = contact_rig(name)
    logging.disable(logging.CRITICAL)
    try:
        ex = Executive(c, hw, table, clock)
        ex.start()
        for _ in range(100):
            ex.step()
        c.enter_position_hold("test")
        r = alloccount.measure(lambda: (c.enter_position_hold("again"), ex.step()), 2000)
    finally:
        logging.disable(logging.NOTSET)
    assert ex.stopped_reason is None and c.position_hold
    assert r["blocks"] == 0
    rc = alloccount.measure(lambda: c.update(1.0, T, ex.meas, ex.ref, ex.tau_raw), 2000)
    assert rc["calls"] == 0, rc


@pytest.mark.parametrize("scheme,opts", CART, ids=[s + "-" + "-".join(f"{k}{v}" for k, v in
                                                                    o.items()) for s, o in CART])
def test_cartesian_loop_allocates_nothing(scheme, opts):
    c, hw, table, clock, _ = cart_rig(scheme, **opts)
    assert c._fast is not None
    ex, r = _measure_loop(c, hw, table, clock)
    assert r["blocks"] == 0 and r["objects"] == 0, r
    assert r["domains"]["raw"] % r["n"] == 0, r     # the plant's own compiled calls
    rc = alloccount.measure(lambda: c.update(0.0, T, ex.meas, ex.ref, ex.tau_raw), N)
    assert rc["calls"] == 0 and rc["blocks"] == 0, rc


# -- the fused step is the numpy reference -----------------------------------------------------------

def _closed_loop(c, plant, n, events=()):
    """Torques of ``n`` cycles of ``c`` on ``plant`` (force read from the contact plant);
    ``events``: {cycle: callable(controller)} (position hold in and out)."""
    m, r, tau = Measurement(), Reference(), np.zeros(3)
    np.copyto(m.q, plant.q)
    np.copyto(m.qd, plant.qd)
    c.reset(m, r)
    out = np.zeros((n, 3))
    ev = dict(events)
    for k in range(n):
        if k in ev:
            ev[k](c)
        np.copyto(m.q, plant.q)
        np.copyto(m.qd, plant.qd)
        if plant.contact is not None:
            m.wrench[:3] = plant.f_contact
        c.update(k * T, T, m, r, tau)
        out[k] = tau
        plant.command(tau)
        plant.advance()
    return out


HOLD_EVENTS = {300: lambda c: c.enter_position_hold("fault"), 420: lambda c: c.leave_position_hold()}


@pytest.mark.parametrize("name", FORCE)
def test_fused_force_step_matches_the_numpy_reference(name):
    """Through contact, a position hold and the blend out of it: same torques, same state."""
    a, _, _, _, pa = contact_rig(name)
    b, _, _, _, pb = contact_rig(name)
    ffused.detach(b)
    ta = _closed_loop(a, pa, 600, HOLD_EVENTS)
    tb = _closed_loop(b, pb, 600, HOLD_EVENTS)
    np.testing.assert_allclose(ta, tb, rtol=1e-9, atol=1e-9 * np.abs(tb).max())
    assert a.contact_time == b.contact_time
    da, db = a.diagnostics(), b.diagnostics()
    for k in ("contact_time", "position_hold", "singular_events"):
        assert da[k] == db[k], k
    if getattr(a, "net", None) is not None:
        np.testing.assert_allclose(a.net.state.theta, b.net.state.theta, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("scheme,opts", CART + [("s3", {"singular": "hold", "sigma0": 0.5}),
                                                ("s1", {"singular": "damp", "sigma0": 0.5})])
def test_fused_cartesian_step_matches_the_numpy_reference(scheme, opts):
    a, _, _, _, pa = cart_rig(scheme, **opts)
    b, _, _, _, pb = cart_rig(scheme, **opts)
    cfused.detach(b)
    ta, tb = _closed_loop(a, pa, 800), _closed_loop(b, pb, 800)
    np.testing.assert_allclose(ta, tb, rtol=1e-9, atol=1e-9 * np.abs(tb).max())
    assert a.singular_events == b.singular_events
    assert a.sigma_seen == pytest.approx(b.sigma_seen, rel=1e-12, abs=1e-15) or \
        not np.isfinite(b.sigma_seen)


def test_fused_and_reference_paths_alternate_cycle_by_cycle():
    """Both paths work on the controller's own arrays and scalar slots: switching between them
    mid-run changes nothing beyond rounding."""
    a, _, _, _, pa = contact_rig("pbnnic")
    b, _, _, _, pb = contact_rig("pbnnic")
    keep = b._fast
    ta = _closed_loop(a, pa, 400)
    flips = {k: (lambda c, k=k: setattr(c, "_fast", keep if k % 2 else None))
             for k in range(400)}
    tb = _closed_loop(b, pb, 400, flips)
    np.testing.assert_allclose(ta, tb, rtol=1e-9, atol=1e-9 * np.abs(ta).max())


def test_copies_rebind_their_own_arrays():
    """A deep copy runs on its own buffers (network included): the original is untouched and
    the copy of a fresh controller reproduces the original's run."""
    a, _, _, _, pa = contact_rig("tbnnic")
    fresh = copy.deepcopy(a)
    _, _, _, _, pf = contact_rig("tbnnic")
    ta = _closed_loop(a, pa, 300)
    theta = a.net.state.theta.copy()
    tf = _closed_loop(fresh, pf, 300)
    np.testing.assert_array_equal(ta, tf)
    np.testing.assert_array_equal(a.net.state.theta, theta)
    assert fresh._fast is not None and fresh._fast.c is fresh
