"""lab.reproduce.percycle: the per-cycle figures docs/reproduction.md quotes as measured reasons."""
from __future__ import annotations

import json

import pytest

from lab.reproduce import percycle
from lab.reproduce.conditions import THESIS
from lab.reproduce.tables import TABLES


def test_set_items_become_one_override_each():
    assert percycle.parse_set(None) == [{}]
    assert percycle.parse_set(["eta=0.05", "init=uniform,seed=1"]) == [
        {"eta": 0.05}, {"init": "uniform", "seed": 1}]
    with pytest.raises(SystemExit, match="key=value"):
        percycle.parse_set(["eta"])


def test_unknown_table_or_cell_names_the_choices():
    with pytest.raises(SystemExit, match="unknown"):
        percycle._cell("table-9.9", "x")
    with pytest.raises(SystemExit, match="nn-ff circ"):
        percycle._cell("table-4.1", "no such cell")


def test_cycles_out_of_range_is_exit_2(capsys):
    assert percycle.main(["table-4.1", "nn-ff circ", "--cycles", "0"]) == 2
    assert "1..50" in capsys.readouterr().err
    assert percycle.main(["table-4.1", "nn-ff circ", "--circle-start", "360"]) == 2
    assert "[0, 360)" in capsys.readouterr().err
    for bad in ("0", "0.003", "0.01"):     # not a whole divisor of the tables' 5 ms
        assert percycle.main(["table-4.1", "nn-ff circ", "--period", bad]) == 2
        assert "(0, 0.005]" in capsys.readouterr().err


def test_period_runs_faster_and_reports_5ms_sums():
    """--period 0.001: five samples per table sample, so the raw sums are ~5x the 5 ms ones;
    the report divides by 5. PD on the circle (no learning) barely depends on the rate, so the
    scaled 1 ms figure lands near the 5 ms one, and the unscaled one would be ~5x off."""
    cell = percycle._cell("table-5.1", "PD")
    at5 = percycle.run(cell, THESIS, 1, {})["cycles"][0]["E_p"]
    at1 = percycle.run(cell, THESIS, 1, {}, period=0.001)
    assert at1["period"] == 0.001
    assert at1["cycles"][0]["E_p"] == pytest.approx(at5, rel=0.15)


def test_circle_start_overrides_the_worlds_start(capsys):
    """--circle-start 0 runs the thesis world on the published start: a different first cycle
    (0.00707 there, 0.0131 at the thesis condition's 270 deg)."""
    assert percycle.main(["table-4.1", "nn-ff circ", "--cycles", "1", "--json"]) == 0
    at_270 = json.loads(capsys.readouterr().out)[0]["cycles"][0]["E_p"]
    assert percycle.main(["table-4.1", "nn-ff circ", "--cycles", "1", "--json",
                          "--circle-start", "0"]) == 0
    at_0 = json.loads(capsys.readouterr().out)[0]["cycles"][0]["E_p"]
    assert at_0 == pytest.approx(0.00707, rel=0.01) and at_270 == pytest.approx(0.0131, rel=0.01)


def test_first_cycle_of_the_table_cell_and_its_hidden_layer():
    """One cycle of nn-ff on the circle: the same first-cycle errors as the table's own run
    (cells.run_cell), and the hidden layer of w(0) = 0: six identical units (spread 0)."""
    from lab.reproduce.cells import run_cell

    cell = percycle._cell("table-4.1", "nn-ff circ")
    r = percycle.run(cell, THESIS, 1, {}, hidden=True)
    ref = run_cell(cell, cycles=1, conditions=THESIS)
    assert r["cycles"][0]["E_p"] == ref["E_p_cycle1"]
    h = r["hidden"][0]
    assert h["y_spread"] == 0.0 and 0.0 < h["y_min"] < 1.0
    assert cell in TABLES["table-4.1"].cells


def test_trace_follows_the_first_hidden_unit_sample_by_sample():
    """--trace: at t = 0 the zero start (s = 0, y = 0.5, no error yet); the window and the step
    are kept; the class-level hook is removed after the run (the fused path is back)."""
    from firmware_py.controllers import fast_rct, neural

    cell = percycle._cell("table-4.1", "nn-ff circ")
    before = (neural.NeuralScheme.update, fast_rct.attach)
    rows = percycle.trace(cell, THESIS, 1, {}, 0.0, 0.5, 0.1)
    assert (neural.NeuralScheme.update, fast_rct.attach) == before
    assert [round(r["t"], 3) for r in rows] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert rows[0]["s"] == 0.0 and rows[0]["y"] == 0.5 and rows[0]["v_norm"] == 0.0
    assert rows[-1]["v_norm"] > 0.0 and rows[-1]["y"] != 0.5     # it learned
    with pytest.raises(SystemExit, match="T0,T1"):
        percycle._parse_trace("2,1")
