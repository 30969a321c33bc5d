"""lab.reproduce.hypotheses: each switch is one named scheme option on top of the thesis
condition, and it changes the run it is about (issue 17)."""
from __future__ import annotations

from lab.reproduce import hypotheses
from lab.reproduce.cells import run_cell
from lab.reproduce.conditions import THESIS
from lab.reproduce.percycle import _cell


def _switch(key):
    return {k: cond for k, _, cond in hypotheses.SWITCHES}[key]


def test_bp_order_switches_name_the_option_and_change_the_circle_run():
    """(k): nn-ff on the circle with the update after the forward pass: a different first cycle
    than the thesis condition's (on the published start, 0 deg: measured 0.0181 against
    0.00707); (m) names its order too."""
    k, m = _switch("k"), _switch("m")
    assert k.scheme["nn-ff"] == {"bp_order": "forward_first"}
    assert m.scheme["nn-fb"] == {"bp_order": "current_then_forward"}
    assert "ct" not in k.scheme and "craig" not in k.scheme     # not network schemes
    assert _switch("l").scheme["rct1"] == {"bp_order": "forward_first"}
    cell = _cell("table-4.1", "nn-ff circ")
    top = {"circle_start_deg": 0.0}
    base = run_cell(cell, cycles=1, conditions=THESIS.replace(**top))["E_p_cycle1"]
    alt = run_cell(cell, cycles=1, conditions=k.replace(**top))["E_p_cycle1"]
    assert alt > 1.5 * base
