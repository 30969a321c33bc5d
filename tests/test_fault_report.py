"""Honest fault-episode reports (issue 16 item 10): an episode is detected only if the reason
fired at or after the injection, and recovered only if the run resumed and finished."""
from hil.faults import DETECT_SLACK, Fault, episode_report


def _result(counts, last, *, safe_stop=None, recoveries=(), completed=True):
    r = {"loop": {"executive": {"safety": {"counts": counts, "last_cycle": last},
                                "recoveries": list(recoveries)}},
         "completed": completed}
    if safe_stop:
        r["safe_stop"] = safe_stop
    return r


def test_a_reason_that_fired_only_before_the_injection_is_not_a_detection():
    f = Fault("can_replay", at=300, duration=20, params={"age_cycles": 10})
    before = _result({"ENCODER_INCONSISTENT": 1}, {"ENCODER_INCONSISTENT": 120},
                     safe_stop="ENCODER_INCONSISTENT: joint 3", completed=False)
    assert episode_report(f, before, 6)["detected"] is False
    after = _result({"ENCODER_INCONSISTENT": 1}, {"ENCODER_INCONSISTENT": 301},
                    safe_stop="ENCODER_INCONSISTENT: joint 3", completed=False)
    line = episode_report(f, after, 6)
    assert line["detected"] is True and line["as_documented"] is True
    edge = _result({"ENCODER_INCONSISTENT": 1}, {"ENCODER_INCONSISTENT": 300 - DETECT_SLACK},
                   safe_stop="ENCODER_INCONSISTENT: joint 3", completed=False)
    assert episode_report(f, edge, 6)["detected"] is True


def test_recovered_means_resumed_and_finished():
    f = Fault("can_bus_off", at=60, duration=20, params={})
    rec = {"reason": "SENSOR_STALE", "stop_cycle": 63, "stop": "SENSOR_STALE", "recovered": True,
           "resume_cycle": 90}
    stop = "SENSOR_STALE: 3 cycles"
    done = _result({"SENSOR_STALE": 4}, {"SENSOR_STALE": 79}, recoveries=[rec], completed=True)
    done["loop"]["executive"]["recoveries"][0]["stop"] = stop
    assert episode_report(f, done, 20)["recovered"] is True
    # re-armed by the runner after the run ended for good: not recovered
    ended = _result({"SENSOR_STALE": 4}, {"SENSOR_STALE": 79}, safe_stop=stop, completed=False)
    line = episode_report(f, ended, 20, rearmed=True)
    assert line["recovered"] is False and line["rearmed"] is True
    # resumed, but stopped again before the end
    again = _result({"SENSOR_STALE": 9}, {"SENSOR_STALE": 500}, safe_stop=stop,
                    recoveries=[rec], completed=False)
    assert episode_report(f, again, 20)["recovered"] is False
