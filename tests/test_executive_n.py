"""The executive, safety layer, recorder and telemetry sized from the model: an n-joint arm
from a URDF (issue 19, item 4) runs the same loop as the 3-link arm.

* the 7-DoF Panda's RCT I through the executive with in-memory drivers gives the E_p of the
  offline n-joint simulation (lab/simulate_n.py: the same controller, plant and table);
* with the plant not stepped, a cycle makes no allocator call in any domain (the proof of
  tests/test_alloc_loop.py, on 7 joints);
* the safety layer's limits, reactions and reports are per joint (a limit on joint 7 stops the
  run and names it); vectors of the wrong length are refused by name;
* telemetry has n columns per joint group, and a CSV of it reads back.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

pytest.importorskip("pinocchio")

from drivers.memory import memory_hardware  # noqa: E402
from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.executive import Executive, Recorder  # noqa: E402
from firmware_py.limits import arm_limits  # noqa: E402
from firmware_py.metrics import cycle_errors  # noqa: E402
from firmware_py.rt import alloccount, ptr  # noqa: E402
from firmware_py.rt.clock import DeadlineClock  # noqa: E402
from firmware_py.safety import JOINTS_MAX, SafetyConfig, run_safety  # noqa: E402
from firmware_py.telemetry import Telemetry, columns, read_log, sinks_for  # noqa: E402

pytestmark = pytest.mark.skipif(not ptr.AVAILABLE, reason="needs numba (n-joint controllers)")


@pytest.fixture(scope="module")
def panda():
    from lab.simulate_n import ArmSetup

    return ArmSetup("panda", "rct1", cycles=1)


def _executive(setup, *, step_plant=True, safety=None, telemetry=None, recorder=True):
    plant = setup.plant()
    c = setup.controller
    rec = Recorder(setup.n_steps + 1, setup.arm.n) if recorder else None
    ex = Executive(c, memory_hardware(plant, step_plant=step_plant), setup.table,
                   DeadlineClock(), rec, telemetry=telemetry,
                   safety=safety if safety is not None else run_safety(arm_limits(setup.arm)))
    return ex, rec


def test_panda_rct1_through_the_executive_equals_the_offline_simulation():
    from lab.simulate_n import ArmSetup, run

    ref = run(ArmSetup("panda", "rct1", cycles=1))
    s = ArmSetup("panda", "rct1", cycles=1)
    tel = Telemetry.for_controller(s.controller, 1 << 13)
    ex, rec = _executive(s, telemetry=tel)
    assert ex.n == 7 and ex.meas.q.shape == (7,) and ex.safety.lim.shape == (5, 7)
    ex.run(s.n_steps + 1)
    assert ex.stopped_reason is None, ex.stopped_reason
    n = rec.n
    assert n == s.n_steps + 1 and rec.q.shape[1] == 7
    errs = cycle_errors(rec.q[:n], rec.qd[:n], rec.q_d[:n], rec.qd_d[:n], s.table.n, s.model,
                        None)
    assert errs[0]["E_p"] == pytest.approx(ref["cycles"][0]["E_p"], rel=1e-9)
    peak = ex.safety.peak_torque()
    assert len(peak["value"]) == 7 and peak["max"] == [87.0] * 4 + [12.0] * 3
    assert tel.pushed == n and tel.width == len(columns(tel.n_nn, 7))


@pytest.mark.skipif(not alloccount.available(), reason="needs the allocator hooks")
def test_n_joint_cycle_makes_no_allocator_call(panda):
    """Plant not stepped (the robot's place): executive, 7-joint rct1 step, safety layer,
    timing ring, telemetry push and recorder make no allocator call in any domain."""
    cfg = run_safety(arm_limits(panda.arm), encoder_frozen_frames=0,
                     encoder_consistency_margin=math.inf, following_error_max=math.inf)
    tel = Telemetry.for_controller(panda.controller, 64)      # fills up: drops on the path
    ex, _ = _executive(panda, step_plant=False, safety=cfg, telemetry=tel)
    logging.disable(logging.CRITICAL)
    try:
        ex.start()
        r = alloccount.measure(ex.step, 3000)
    finally:
        logging.disable(logging.NOTSET)
    assert ex.stopped_reason is None, ex.stopped_reason
    assert r["calls"] == 0 and r["blocks"] == 0, r
    assert tel.dropped > 0


def test_a_limit_on_the_last_joint_stops_and_names_it(panda):
    lim = arm_limits(panda.arm)
    q0 = panda.table.q[0]
    q_max = list(lim.q_max)
    q_max[6] = float(q0[6]) - 0.01          # joint 7 starts beyond its upper limit
    cfg = run_safety(lim, q_max=tuple(q_max))
    ex, _ = _executive(panda, safety=cfg)
    logging.disable(logging.CRITICAL)
    try:
        ex.run(5)
    finally:
        logging.disable(logging.NOTSET)
    assert ex.stopped_reason.startswith("POSITION_LIMIT"), ex.stopped_reason
    assert len(ex.safety.margins()["following_error"]) == 7
    assert len(ex.safety.state()["tau_peak"]) == 7


def test_vectors_of_the_wrong_length_are_refused_by_name(panda):
    with pytest.raises(ConfigError, match="q_min"):
        SafetyConfig(joints=7, q_min=(-1.0,) * 3, q_max=(1.0,) * 7)
    with pytest.raises(ConfigError, match="joints"):
        SafetyConfig(joints=JOINTS_MAX + 1)
    with pytest.raises(ConfigError, match="limits"):      # 3-joint limits, 7-joint arm
        _executive(panda, safety=SafetyConfig())
    cfg = SafetyConfig(joints=7)       # the 3-joint "no limit" defaults cover every joint
    assert cfg.q_min == (-math.inf,) * 7 and cfg.tau_max == (math.inf,) * 7


def test_telemetry_has_n_columns_and_reads_back(tmp_path):
    cols = columns(2, joints=7)
    assert "q_7" in cols and "tau_raw_7" in cols and "q_8" not in cols
    assert len(cols) == 16 + 6 * 7 + 2
    assert columns(0) == columns(0, joints=3)          # the 3-link record is unchanged
    tel = Telemetry(0, 16, joints=7)
    path = tmp_path / "log.csv"
    tel.start_writer(sinks_for(path, tel.columns), period=0.01)
    from firmware_py.controllers import Measurement, Reference

    m, r = Measurement(7), Reference(7)
    m.q[:] = np.arange(7) + 1.0
    tau = np.arange(7) * 2.0
    assert tel.record(0.001, 1.0, m, r, tau, tau, None, np.zeros(5), 0.0, 0.0, 1)
    tel.stop_writer()
    log = read_log(path)
    assert log["q_7"][0] == 7.0 and log["tau_6"][0] == 10.0 and log["seq"][0] == 1


def test_warm_up_of_an_n_joint_executive_runs_on_n_joint_copies(panda):
    """The real-time warm-up (executive/warmup.py, one function for every joint count) runs
    the controller, blend and safety calls on 7-joint copies and leaves the run untouched."""
    ex, rec = _executive(panda)
    q0 = ex.meas.q.copy()
    ex.warmup()
    assert ex.n == 7 and np.array_equal(ex.meas.q, q0) and rec.n == 0
    ex.run(5)
    assert ex.stopped_reason is None and rec.n == 5
