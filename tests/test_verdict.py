"""The run verdict (firmware_py.system.verdict): 'tracked' only from the measured error against
the stated threshold, the thesis figure beside ours, honest torque and loop lines."""
from __future__ import annotations

import math

from hypothesis import given, strategies as st

from firmware_py.system import verdict as v

N = 800          # circle (4 s) at T = 5 ms


def result(ep_last, *, true=None, safe_stop=None, eta=0.0008):
    r = {"controller": "rct1", "trajectory": "circle", "T": 0.005, "uncertainty": True,
         "gains": {"kp": [625.0] * 3, "kd": [50.0] * 3},
         "cycles": [{"E_p": 1.0, "E_v": 1.0, "E_c": 1.0},
                    {"E_p": ep_last, "E_v": 0.1, "E_c": 0.1}],
         "diagnostics": {"eta": eta, "alpha": 0.9}}
    if true is not None:
        r["cycles_true"] = [{"E_p": 1.0}, {"E_p": true}]
    if safe_stop:
        r["safe_stop"] = safe_stop
    return r


def test_samples_per_cycle_from_the_trajectory():
    assert v.samples_per_cycle(result(0.0)) == N


@given(st.floats(0.0, 1e3, allow_nan=False))
def test_tracked_exactly_when_rms_is_under_the_threshold(ep):
    line = v.tracking_line(result(ep))
    tracked = math.sqrt(ep / N) <= v.TRACK_RMS_RAD
    assert ("tracking: tracked" in line) == tracked
    assert ("did NOT track" in line) == (not tracked)
    assert f"threshold {v.TRACK_RMS_RAD * 1e3:g} mrad" in line


def test_hil_is_judged_on_the_true_states_not_the_encoders():
    thr = v.TRACK_RMS_RAD ** 2 * N
    line = v.tracking_line(result(1e-9, true=4 * thr))     # encoders fine, the arm is not
    assert "did NOT track" in line and "true joint states" in line


def test_non_finite_error_or_safe_stop_never_tracks():
    assert "did NOT track" in v.tracking_line(result(float("nan")))
    assert "did NOT track" in v.tracking_line(result(1e-9, safe_stop="VELOCITY_LIMIT: qd"))


def test_thesis_figure_is_printed_as_a_ratio():
    th = {"id": "table-5.1", "label": "RCT I", "E_p": 2e-6, "eta": 0.0008,
          "which": "second iteration"}
    line = v.tracking_line(result(6e-6), th)
    assert "table-5.1" in line and "3x the thesis" in line
    assert "no published figure" in v.tracking_line(result(6e-6), None)


def test_ran_line_names_gains_and_eta():
    line = v.ran_line(result(0.0), "HIL socketcand lockstep 200 Hz")
    assert "K_P 625" in line and "K_D 50" in line and "eta 0.0008" in line
    assert "no learning" in v.ran_line(result(0.0, eta=None), "offline")


def test_torque_line_against_the_max():
    t = v.torque_summary([[10.0, -450.0, 30.0], [-20.0, 100.0, 5.0]], [300.0, 600.0, 300.0],
                         "drive 0x6072", saturated=[0, 2, 0])
    assert t["peak_nm"] == [20.0, 450.0, 30.0]
    line = v.torque_line(t)
    assert "20.0/450.0/30.0 N m" in line and "300/600/300 N m" in line and "7/75/10 %" in line
    assert "clamped 2 updates" in line
    line = v.torque_line(v.torque_summary([[1.0, 2.0, 3.0]], [math.inf] * 3, "offline"))
    assert "max: none (offline)" in line


def test_loop_line_separates_latency_from_misses():
    r = {"hil": {"clock": "lockstep", "rate_hz": 200.0, "cycles_run": 1600},
         "loop": {"missed": 0, "latency_us": {"p50": 800.0, "max": 150000.0}, "over_period": 12}}
    line = v.loop_line(r)
    assert "missed 0 of 1600" in line and "max 150000 us" in line
    assert "12 cycles longer than the 5000 us period" in line and "not misses" in line
    assert "no misses possible" in v.loop_line({})


def _scenario(steady, settling=1.63):
    f = {"contact_s": 0.07, "overshoot_pct": 55.4, "settling_s": settling,
         "motion_max_dev_pct": 12.0, "steady_error_n": steady}
    return {"scenario": "fig-8.15", "eta": 0.3, "fd_n": 20.0, "force": f, "force_true": f,
            "hil": {"transport": "socketcand", "clock": "realtime", "rate_hz": 200.0,
                    "cycles_run": 4000},
            "loop": {"missed": 2, "latency_us": {"p50": 300.0, "max": 6000.0},
                     "over_period": 1}}


def test_scenario_holds_the_force_only_within_the_band():
    held = v.force_verdict(_scenario(0.5))
    assert any("force: held" in ln and "true contact force" in ln for ln in held)
    assert any("thesis 8.2.6" in ln and "ours 55 %, 1.63 s, 12 %" in ln for ln in held)
    assert any("force: did NOT hold" in ln for ln in v.force_verdict(_scenario(5.0)))
    assert any("did NOT hold" in ln for ln in v.force_verdict(_scenario(0.5, settling=None)))
    loop = next(ln for ln in held if "loop:" in ln)
    assert "missed 2 of 4000" in loop and "overrun or ran late" in loop
