"""Allocation-free loop: the executive + controller + in-memory drivers + telemetry push make no
allocator call per cycle after warm-up.

Counted with firmware_py.rt.alloccount: hooks on CPython's allocator itself (PyMem_SetAllocator,
all three domains), so an object created and freed inside one cycle is seen (tracemalloc and
getallocatedblocks between cycles are not enough). "objects" = MEM + OBJ domains (every Python
object: ints beyond 256, floats beyond the free list, tuples, views, numpy scalars); "raw" =
PyMem_RawMalloc, which numba uses for the MemInfo of every ndarray argument of a compiled call
made from Python. Every controller runs a fused step (one compiled call on an address table:
controllers/fast_rct.py, controllers/fused_joint.py), so with the plant not stepped by the
loopback amplifier a cycle makes no allocator call in any domain, and with it stepped the raw
calls are exactly the plant's own.
"""
from __future__ import annotations

import math

import gc
import logging

import numpy as np
import pytest

from firmware_py import controllers as ctl
from firmware_py import trajectories
from firmware_py.controllers import fused_joint
from firmware_py.controllers.neural import NeuralScheme
from firmware_py.executive import Executive, Recorder
from firmware_py.rt.clock import DeadlineClock as StepClock   # each sleep jumps to its deadline
from firmware_py.model import RobotModel, nominal, true_robot
from firmware_py.rt import alloccount, ptr
from drivers.memory import memory_hardware as loopback_hardware
from firmware_py.safety import SafetyConfig
from firmware_py.telemetry import Telemetry
from hil.plant import Plant
from firmware_py.system.setup import default_gains

pytestmark = pytest.mark.skipif(not (alloccount.available() and ptr.AVAILABLE),
                                reason="needs numba (allocator hooks, compiled cycle kernels)")

N = 10_000      # cycles per measurement (the figure)

# Controllers whose own update() still creates Python objects per cycle (code outside the
# executive), with the measured count: strict xfail, so a fix shows up as a failure asking for
# the entry to go. Empty: craig and the Ch. 3 schemes were fixed (commit ac10f5a), every
# NeuralScheme spec runs the fused step (controllers/fast_rct.py).
ALLOCATING: dict = {}
# NeuralScheme specs without a fused step would run the generic numpy path (18-60 objects/cycle)
GENERIC_NN = "neural.py generic update: slices, x[a:b] = y, np.clip, Python-float operands"


def _expected_to_allocate(name):
    if name in ALLOCATING:
        return ALLOCATING[name]
    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset("ch4"), 0.005)
    if isinstance(c, NeuralScheme) and c._fast is None:
        return GENERIC_NN
    return None


def _params():
    out = []
    for name in sorted(ctl.CONTROLLERS):
        why = _expected_to_allocate(name)
        marks = [pytest.mark.xfail(strict=True, reason=why)] if why else []
        out.append(pytest.param(name, marks=marks, id=name))
    return out


def make_loop(name, recorder=False, nn_guard=True, step_plant=True):
    T = 0.005
    chapter = ctl.CONTROLLERS[name][1]
    tb = trajectories.make("circle", chapter=chapter).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    hw = loopback_hardware(plant, step_plant=step_plant)
    opts = {}
    c = ctl.make(name, RobotModel(nominal()), ctl.gains_preset(default_gains(chapter)), T)
    if getattr(c, "net", None) is not None and hasattr(c, "eta"):
        c.eta = min(c.eta, 1e-6)          # keep every scheme finite over 12 000 cycles
    tel = Telemetry.for_controller(c, capacity=512)   # fills up: drops are on the path too
    rec = Recorder(N + 2000) if recorder else None
    ex = Executive(c, hw, tb, StepClock(), rec, telemetry=tel,
                   safety=SafetyConfig(nn_guard=nn_guard, tau_max=(1e4,) * 3))
    return ex, opts


def _plant_raw_per_step():
    """Raw-domain allocator calls of one stepped-plant amplifier write alone (the plant's own
    compiled calls with array arguments)."""
    T = 0.005
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    amp = loopback_hardware(plant, step_plant=True).amplifier
    tau = np.zeros(3)
    r = alloccount.measure(lambda: amp.write(tau), 2000)
    assert r["domains"]["raw"] % r["n"] == 0, r
    return r["domains"]["raw"] // r["n"]


@pytest.mark.parametrize("name", _params())
def test_loop_makes_no_allocator_call_per_cycle(name):
    logging.disable(logging.CRITICAL)
    try:
        ex, _ = make_loop(name)
        ex.start()
        step = ex.step
        r = alloccount.measure(step, N if _expected_to_allocate(name) is None else 300)
        assert ex.stopped_reason is None, ex.stopped_reason
    finally:
        logging.disable(logging.NOTSET)
    assert r["blocks"] == 0, r                      # no growth
    assert r["objects"] == 0, r                     # no Python object, not even a transient one
    # numba's MemInfo per array argument of the plant's compiled calls (stepped by the loopback
    # amplifier): constant, freed on return - and the controller adds none
    assert r["domains"]["raw"] % r["n"] == 0, r
    if _expected_to_allocate(name) is None:
        assert r["domains"]["raw"] == _plant_raw_per_step() * r["n"], r


@pytest.mark.parametrize("name", _params())
def test_loop_makes_no_allocator_call_at_all_without_the_plant(name):
    """Plant not stepped by the amplifier (the robot's place): executive, controller (fused
    step), safety layer, timing ring and telemetry push make no allocator call in any domain."""
    logging.disable(logging.CRITICAL)
    try:
        ex, _ = make_loop(name, step_plant=False)
        assert getattr(ex.controller, "_fast", None) is not None
        ex.start()
        r = alloccount.measure(ex.step, N if _expected_to_allocate(name) is None else 300)
        assert ex.stopped_reason is None, ex.stopped_reason
        assert ex.active is ex.controller          # no fallback to a base controller either
    finally:
        logging.disable(logging.NOTSET)
    assert r["calls"] == 0 and r["blocks"] == 0, r


def test_executive_telemetry_safety_recorder_make_no_call_at_all():
    """With a controller whose step is fused (rct1) and the plant not stepped, the cycle makes
    no allocator call in any domain: executive, safety layer, timing ring, telemetry push and
    recorder included."""
    T = 0.005
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("rct1", RobotModel(nominal()), ctl.gains_preset("high"), T, eta=1e-6)
    assert c._fast is not None
    ex = Executive(c, loopback_hardware(plant), tb, StepClock(), Recorder(3 * N),
                   telemetry=Telemetry.for_controller(c, 64),
                   # the plant is not stepped: the encoder repeats one moving sample, which the
                   # plausibility checks rightly call frozen (and the reference runs away from
                   # it); they run, but may not stop the loop
                   safety=SafetyConfig.deployment(watchdog_timeout=None, encoder_frozen_frames=0,
                                                  encoder_consistency_margin=math.inf,
                                                  following_error_max=(math.inf,) * 3))
    ex.start()
    r = alloccount.measure(ex.step, N)
    assert ex.stopped_reason is None
    assert r["calls"] == 0 and r["blocks"] == 0, r
    assert ex.telemetry.dropped > 0     # the full ring drops without allocating either


class _TransportEncoder:
    """A memory encoder behind a transport that counts its errors in its own ``bus_errors``
    int (drivers.base.Encoder.bus_errors, as CanDriveSet does): the executive compares it each
    cycle (BUS_ERROR)."""

    def __init__(self, inner):
        self.inner = inner
        self.bus_errors = 0

    def read(self, q_out, qd_out):
        return self.inner.read(q_out, qd_out)

    def close(self):
        pass


def test_bus_error_check_with_rct1_makes_no_call_at_all():
    from drivers.base import Hardware
    from firmware_py.safety import bus_error_source

    T = 0.005
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    hw = loopback_hardware(plant)
    enc = _TransportEncoder(hw.encoder)
    c = ctl.make("rct1", RobotModel(nominal()), ctl.gains_preset("high"), T, eta=1e-6)
    ex = Executive(c, Hardware(enc, hw.amplifier), tb, StepClock(),
                   safety=SafetyConfig.deployment(watchdog_timeout=None, encoder_frozen_frames=0,
                                                  encoder_consistency_margin=math.inf,
                                                  following_error_max=(math.inf,) * 3))
    assert bus_error_source(enc) is enc and ex._be_src is enc
    ex.start()
    r = alloccount.measure(ex.step, N)
    assert ex.stopped_reason is None
    assert r["calls"] == 0 and r["blocks"] == 0, r
    enc.bus_errors += 1                       # the check is live: the next cycle stops
    assert not ex.step() and ex.stopped_reason.startswith("BUS_ERROR:")


def test_fused_rct1_step_is_allocation_free():
    T = 0.005
    c = ctl.make("rct1", RobotModel(nominal()), ctl.gains_preset("high"), T)
    m, ref, tau = ctl.Measurement(), ctl.Reference(), np.zeros(3)
    ref.q[:] = [0.1, 0.5, -1.0]
    m.q[:] = [0.12, 0.48, -1.01]
    c.reset(m, ref)
    r = alloccount.measure(lambda: c.update(0.0, T, m, ref, tau), N)
    assert r["calls"] == 0 and r["blocks"] == 0, r


def test_counter_sees_what_tracemalloc_and_blocks_miss():
    """A call that creates and frees a temporary: zero growth, but counted."""
    a, b = np.zeros(3), np.ones(3)
    r = alloccount.measure(lambda: np.add(a, b), 1000)
    assert r["blocks"] == 0
    assert r["objects"] >= 1000
    r = alloccount.measure(lambda: np.add(a, b, out=a), 1000)
    assert r["calls"] == 0


def test_counter_counts_each_domain():
    import ctypes

    ac = alloccount.AllocCounter()
    raw_malloc = ctypes.pythonapi.PyMem_RawMalloc
    raw_malloc.restype = ctypes.c_void_p
    raw_malloc.argtypes = [ctypes.c_size_t]
    raw_free = ctypes.pythonapi.PyMem_RawFree
    raw_free.argtypes = [ctypes.c_void_p]
    gc.disable()
    try:
        with ac:
            before = ac.by_domain()
            p = raw_malloc(64)
            raw_free(p)
            after = ac.by_domain()
    finally:
        gc.enable()
    assert after["raw"]["malloc"] - before["raw"]["malloc"] >= 1
    assert after["raw"]["free"] - before["raw"]["free"] >= 1


def test_counter_counts_only_the_measuring_thread():
    """A daemon thread that allocates all the time (a library's heartbeat sender, a progress
    monitor) must not count against the measured call; the measured thread's own calls still
    do."""
    import threading
    import time

    stop, keep = threading.Event(), []

    def noisy():
        while not stop.is_set():
            keep.append([0] * 10)
            time.sleep(0.0002)

    th = threading.Thread(target=noisy, daemon=True)
    th.start()
    try:
        a = np.zeros(3)
        before = len(keep)
        assert alloccount.measure(lambda: a.__setitem__(0, 1.0), 20_000)["calls"] == 0
        assert len(keep) > before            # the other thread did allocate meanwhile
        assert alloccount.measure(lambda: np.empty(1), 2000)["calls"] >= 2000
    finally:
        stop.set()
        th.join()


def test_memory_drivers_make_no_python_object_per_cycle():
    """drivers/memory.py: np.copyto and an 8-bit wrapping sequence, so a read/write cycle
    creates no Python object even after the counter has passed CPython's small-int cache."""
    from drivers.memory import MemoryAmplifier, MemoryEncoder

    plant = Plant(true_robot(), 0.005)
    enc, amp = MemoryEncoder(plant), MemoryAmplifier(plant)
    q, qd, tau = np.zeros(3), np.zeros(3), np.zeros(3)
    for _ in range(1000):        # past 256: a growing int counter would allocate from here on
        enc.read(q, qd)

    def cycle():
        enc.read(q, qd)
        amp.write(tau)

    r = alloccount.measure(cycle, 1000)
    assert r["objects"] == 0, r
    assert 0 <= enc.seq <= 255


def test_loop_counts_are_exact_with_the_reference_path_too():
    """The reference (array-kernel) path allocates no Python object either; it pays numba's
    MemInfo per array argument (raw domain) instead of the fused kernels' pointer table."""
    T = 0.005
    tb = trajectories.make("circle", chapter=5).table(T)
    plant = Plant(true_robot(), T, q0=tb.q[0], qd0=tb.qd[0])
    c = ctl.make("pd", RobotModel(nominal()), ctl.gains_preset("high"), T)
    fused_joint.detach(c)                   # the controller's reference path too
    ex = Executive(c, loopback_hardware(plant), tb, StepClock(), Recorder(20000),
                   telemetry=Telemetry.for_controller(c, 64), fast=False)
    ex.start()
    r = alloccount.measure(ex.step, 2000)
    assert r["objects"] == 0 and r["blocks"] == 0, r
    assert r["domains"]["raw"] > 0
