"""Fault injection: one lockstep HIL episode per fault kind (virtual transport; the emulator
kill over socketcand, a real process), asserting the documented reaction and reason code, no
crash, complete telemetry. Plus scenario validation."""
import os

import pytest

from firmware_py.errors import ConfigError
from firmware_py.safety import REARMABLE, Reason
from hil.fault_campaign import run_campaign
from hil.faults import KINDS, STALE_KINDS, Fault, Scenario, load_scenario, parse_scenario

HERE = os.path.dirname(os.path.abspath(__file__))
ALL = os.path.join(HERE, "..", "examples", "faults", "all.toml")


@pytest.fixture(scope="module")
def all_scenario():
    return load_scenario(ALL, 0.005)


def test_all_toml_covers_every_kind(all_scenario):
    assert sorted({f.kind for f in all_scenario.faults}) == sorted(KINDS)


@pytest.mark.parametrize("kind", list(KINDS))
def test_fault_reaction(kind, all_scenario, tmp_path):
    fault = next(f for f in all_scenario.faults if f.kind == kind)
    r = run_campaign(Scenario([fault], 1), controller="pd", trajectory="circle", cycles=1,
                     transport="virtual", telemetry_dir=str(tmp_path))
    assert r["crashes"] == 0 and r["hangs"] == 0
    line = r["faults"][0]
    spec = KINDS[kind]
    assert line["injected"] > 0
    assert line["detected"], line
    assert line["reaction"] == line["expected_reaction"], line
    assert line["expected_reaction"] == spec.reaction or kind in STALE_KINDS
    assert line["reason"] == spec.reason, line
    assert line["recovered"] == (spec.rearm or line["reaction"] != "safe stop"), line
    assert line["telemetry_cycles_lost"] == 0 and line["telemetry_rows"] == line["cycles_run"]
    if line["reaction"] != "safe stop" or spec.rearm:
        assert line["cycles_run"] == 800            # the whole circle ran (resumed if stopped)
    if line["reaction"] == "safe stop":
        assert (line["resume_cycle"] is not None) == spec.rearm, line
        assert spec.rearm == (Reason[spec.reason] in REARMABLE)    # table == executive
    tel = os.path.join(tmp_path, os.listdir(tmp_path)[0])
    assert not os.stat(tel).st_mode & 0o022          # not group/world-writable


@pytest.mark.parametrize("doc, field", [
    ({"fault": [{"kind": "nope", "at": 1}]}, "fault[0].kind"),
    ({"fault": [{"kind": "can_drop"}]}, "fault[0].at"),
    ({"fault": [{"kind": "can_drop", "at": 1, "rate": 2.0}]}, "fault[0].rate"),
    ({"fault": [{"kind": "can_drop", "at": 1, "bogus": 1}]}, "fault[0].bogus"),
    ({"fault": [{"kind": "nan", "at": 1, "value": "x"}]}, "fault[0].value"),
    ({"fault": [{"kind": "can_drop", "at": 1.5}]}, "fault[0].at"),
    ({"fault": []}, "faults.fault"),
    ({"x": 1}, "faults.x"),
])
def test_scenario_errors(doc, field):
    with pytest.raises(ConfigError) as e:
        parse_scenario(doc, 0.005)
    assert e.value.field == field


def test_scenario_time_and_json_round_trip():
    sc = parse_scenario({"seed": 3, "fault": [{"kind": "can_bus_off", "at_s": 0.5,
                                               "duration_s": 0.05}]}, 0.005)
    assert sc.faults[0].at == 100 and sc.faults[0].duration == 10
    assert Scenario.from_json(sc.to_json()).faults == sc.faults
    assert isinstance(sc.faults[0], Fault)


def test_stale_rule_long_drop_is_safe_stop(tmp_path):
    r = run_campaign(Scenario([Fault("can_drop", 60, 3, {"rate": 1.0})], 1), controller="pd",
                     trajectory="circle", cycles=1, transport="virtual", telemetry_dir=str(tmp_path))
    line = r["faults"][0]
    assert line["reaction"] == "safe stop" == line["expected_reaction"] and line["recovered"]


def test_reaction_table_doc_is_generated_from_kinds():
    from hil.faults import reaction_table_md

    doc = open(os.path.join(HERE, "..", "docs", "reliability.md")).read()
    assert reaction_table_md() in doc


# -- honest report definitions (item 10), on synthetic runs ---------------------------------------
def _run(recoveries=(), final_stop=None, k_end=800, n_steps=800):
    return {"loop": {"executive": {"recoveries": list(recoveries)}},
            "safe_stop": final_stop,
            "fault_run": {"recoveries": list(recoveries), "final_stop": final_stop,
                          "k_end": k_end, "n_steps": n_steps}}


def _flags(*cycle_reasons):
    return [(k, 1 << int(Reason[r])) for k, r in cycle_reasons]


def test_a_reason_before_the_injection_or_of_another_kind_is_not_a_detection():
    from hil.faults import episode_report, fault_events

    f = Fault("can_drop", 60, 1, {"rate": 1.0})
    early = fault_events(_flags((5, "SENSOR_STALE"), (6, "SENSOR_STALE")))
    line = episode_report(f, _run(), 1, events=early)
    assert not line["detected"] and line["reaction"] == "ignore" and not line["as_documented"]
    other = fault_events(_flags((60, "FORCE_STALE")))
    assert not episode_report(f, _run(), 1, events=other)["detected"]
    late = fault_events(_flags((5, "SENSOR_STALE"), (60, "SENSOR_STALE")))
    line = episode_report(f, _run(), 1, events=late)
    assert line["detected"] and line["reaction"] == "hold" and line["as_documented"]
    assert line["reaction_cycle"] == 60
    # long after the fault (beyond the detection window): scheduling, not this fault
    assert not episode_report(f, _run(), 1, events=fault_events(_flags((300, "SENSOR_STALE"))))[
        "detected"]
    # never injected: nothing to detect
    assert not episode_report(f, _run(), 0, events=late)["detected"]


def test_a_stop_before_the_fault_is_not_its_reaction():
    from hil.faults import episode_report, fault_events

    f = Fault("nan", 60, 1, {"joint": 0, "value": "nan"})
    rec = {"reason": "SENSOR_STALE", "stop_cycle": 5, "stop": "SENSOR_STALE: x",
           "resume_cycle": 20, "recovered": True}
    ev = fault_events(None, [(5, "SENSOR_STALE")])
    line = episode_report(f, _run([rec]), 1, events=ev)
    assert not line["detected"] and line["reaction"] == "ignore" and not line["as_documented"]


def test_recovered_only_if_resumed_and_finished():
    from hil.faults import episode_report, fault_events

    f = Fault("amp_fault", 60, 1, {"joint": 0, "code": 0x2310})
    ev = fault_events(None, [(60, "DRIVE_FAULT")])
    ok = {"reason": "DRIVE_FAULT", "stop_cycle": 60, "stop": "DRIVE_FAULT: x",
          "resume_cycle": 70, "recovered": True}
    line = episode_report(f, _run([ok]), 1, events=ev)
    assert line["detected"] and line["recovered"] and line["resume_cycle"] == 70
    # the stop stood (the executive gave up): not recovered, even if the runner re-armed later
    gave_up = dict(ok, resume_cycle=None, recovered=False, gave_up="no fresh data")
    line = episode_report(f, _run([gave_up], final_stop="DRIVE_FAULT: x", k_end=60), 1,
                          events=ev, rearmed=True)
    assert line["detected"] and not line["recovered"]
    line = episode_report(f, _run([], final_stop="DRIVE_FAULT: x", k_end=60), 1, events=ev,
                          rearmed=True)
    assert not line["recovered"] and line["rearmed_after_run"]
    # resumed but the run did not finish its cycles
    assert not episode_report(f, _run([ok], k_end=500), 1, events=ev)["recovered"]


@pytest.mark.parametrize("kind, params", [("can_delay", {"delay_cycles": 1}), ("can_reorder", {})])
def test_delayed_tpdo_sets_are_never_fresh(kind, params, tmp_path):
    """A TPDO set delivered a cycle late arrives inside the next cycle's SYNC window but
    carries the bus timestamp of its own: it is discarded (tpdo_late), so 3 such cycles are 3
    stale samples and a safe stop, as the table says (before the SYNC window: a hold, the
    old set taken as the next cycle's data). The real-time case of the same rule, with the
    arrival inside the window: tests/test_drivers_can.py (a scheduled bus, deterministic)."""
    r = run_campaign(Scenario([Fault(kind, 60, 3, dict(params))], 1), controller="pd",
                     trajectory="circle", cycles=1, transport="virtual",
                     telemetry_dir=str(tmp_path))
    line = r["faults"][0]
    assert line["expected_reaction"] == "safe stop"
    assert line["reaction"] == "safe stop" and line["reason"] == "SENSOR_STALE", line
    assert line["recovered"], line
