"""nnctl reproduce: layout, cache and search rule (issue: Neural compensators)."""
import json
import math
import subprocess
import sys

import pytest

from lab.reproduce import providers
from lab.reproduce.joint import load_cache, save_cache
from lab.reproduce.search import log_grid, search
from lab.reproduce.tables import TABLES

REQUIRED = ["table-4.1", "table-4.2", "table-4.3", "table-4.4", "table-4.5", "table-4.6",
            "table-4.7", "table-5.1", "table-5.2", "table-5.3", "table-5.5", "table-5.6",
            "table-5.7", "fig-4.12", "fig-4.13", "fig-5.10"]


def test_every_required_id_is_provided():
    ids = providers()
    for i in REQUIRED:
        assert i in ids


def test_log_grid_is_log_spaced_and_inclusive():
    g = log_grid(1e-6, 1e-3, 3)
    assert len(g) == 10 and g[0] == pytest.approx(1e-6) and g[-1] == pytest.approx(1e-3)
    r = [b / a for a, b in zip(g, g[1:])]
    assert max(r) == pytest.approx(min(r))


def test_cached_eta_is_what_the_search_finds_on_a_small_grid():
    cache = load_cache()
    cell = next(c for c in TABLES["table-5.1"].cells if c.controller == "rct1")
    entry = cache.get(cell.key, {}).get("eta")
    if entry is None:
        pytest.skip("no cached search for table-5.1 yet")
    c = entry["value"]
    res = search(cell, "eta", grid=[c / 3.0, c, c * 3.0], refine=False, workers=1,
                 check_cycles=4)
    assert res["best"] == pytest.approx(c)


def test_search_rejects_unstable_candidates():
    cell = next(c for c in TABLES["table-5.1"].cells if c.controller == "fel1")
    res = search(cell, "eta", grid=[1e-4, 0.5], refine=False, workers=1, check_cycles=3)
    by = {round(p["value"], 8): p for p in res["points"]}
    assert not by[0.5]["stable"]
    assert res["best"] == pytest.approx(1e-4)


def test_cache_write_is_atomic_and_versioned(tmp_path):
    p = tmp_path / "tuned.json"
    save_cache({"k": {"eta": {"value": 1.0}}}, str(p))
    assert json.loads(p.read_text())["version"] == 1
    assert load_cache(str(p)) == {"k": {"eta": {"value": 1.0}}}
    p.write_text('{"version": 99}')
    assert load_cache(str(p)) == {}
    assert list(tmp_path.iterdir()) == [p]       # no temp file left behind


def test_reproduce_json_rows_have_the_issue_keys(tmp_path):
    out = subprocess.run([sys.executable, "-m", "nnctl", "reproduce", "table-4.6",
                          "--json", "--no-write", "--plot-dir", str(tmp_path)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["id"] == "table-4.6"
    assert len(d["rows"]) == 3
    for r in d["rows"]:
        assert {"scheme", "eta", "E_p", "E_v", "E_c"} <= set(r)
    assert d["conditions"] == "thesis"
    assert [r["eta"] for r in d["rows"]] == [0.0045, 0.0045, 0.00001]     # printed, no search
    assert len(d["compare"]) == 9
    for c in d["compare"]:
        assert {"thesis", "ours", "ratio", "rank_ok", "search"} <= set(c)
    assert {"ordering_matches", "max_ratio", "search"} <= set(d["summary"])
    assert (tmp_path / "table-4.6.png").exists()


def test_unknown_id_is_a_named_error():
    out = subprocess.run([sys.executable, "-m", "nnctl", "reproduce", "table-9.9"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "error: id:" in out.stderr


def test_every_printed_gain_set_runs_a_stable_sampled_loop_in_both_conditions():
    """Issue 17: K_D T / lambda_min(D) < 2 at every sample of every table cell's path (PD loops
    with the true inertia; computed torque with D^-1 D^), under thesis and firmware."""
    from firmware_py.controllers import CONTROLLERS
    from lab.reproduce.cells import sampled_loop
    from lab.reproduce.conditions import CONDITIONS
    from lab.reproduce.joint import FAMILIES
    from lab.reproduce.tables import Cell

    cells = [(tid, c) for tid, t in TABLES.items() for c in t.cells]
    cells += [("fig-5.10", Cell(f"{fam} A={a}", "rct1", "circle", g))    # gain families
              for fam, pts in FAMILIES.items() for a, g in pts]
    seen = {}
    for cond in CONDITIONS.values():
        for tid, cell in cells:
            key = (cond.name, cell.trajectory, repr(cell.gains), CONTROLLERS[cell.controller][1])
            if key not in seen:
                seen[key] = sampled_loop(cell, cond)
            r, k, loop = seen[key]
            assert r < 2.0, (cond.name, tid, cell.label, r, k, loop)
    assert max(r for r, _, _ in seen.values()) > 0.5     # the check measures something


def test_the_stretched_composite_fails_the_sampled_loop_check():
    """The first published composite (elbow nearly stretched) is unstable at K_D = 200."""
    from firmware_py import trajectories
    from firmware_py.model import true_robot

    tb = trajectories.make("composite", 5, pose="stretched").table(0.005)
    r, k = trajectories.sampled_loop_ratio(tb, 200.0, true_robot())
    assert r > 2.0
    tb = trajectories.make("composite", 5).table(0.005)
    assert trajectories.sampled_loop_ratio(tb, 200.0, true_robot())[0] < 2.0


def test_compare_ratio_ties_and_reversed_ranks():
    from lab.reproduce.compare import Compared, summary

    vals = [Compared("g", "a", "E_p", 1.0, 1.0), Compared("g", "b", "E_p", 2.0, 30.0),
            Compared("g", "c", "E_p", 10.0, 20.0), Compared("g", "d", "E_p", 10.5, 5.0),
            Compared("g", "w", "E_p", "withheld", 3.0), Compared("h", "x", "E_p", 1.0, math.inf)]
    s = summary(vals)
    by = {c.scheme: c for c in vals}
    assert by["b"].ratio == pytest.approx(15.0) and by["w"].ratio is None
    assert by["x"].ratio == math.inf and s["max_ratio"] == "inf"
    # b (2) < c (10) and b < d (10.5) are reversed in ours; c ~ d is a tie (not checked)
    assert by["b"].rank_ok is False and by["c"].rank_ok is False and by["a"].rank_ok is True
    assert by["w"].rank_ok is None and by["x"].rank_ok is None
    assert s["ordering_matches"] is False and s["within_10x"] == 3 and s["withheld"] == 1
    ok = [Compared("g", "a", "E_p", 1.0, 2.0), Compared("g", "b", "E_p", 3.0, 9.0)]
    assert summary(ok)["ordering_matches"] is True and summary(ok)["max_ratio"] == 3.0


def test_the_two_conditions_differ_only_in_the_world():
    from lab.reproduce.conditions import FIRMWARE, THESIS

    assert THESIS.scheme == FIRMWARE.scheme == {} and THESIS.rename == FIRMWARE.rename == {}
    assert THESIS.payload_model == "rod" and FIRMWARE.payload_model == "tip"
    assert FIRMWARE.composite_osc == "smooth" and FIRMWARE.composite_ch5 == "drop"
    assert FIRMWARE.circle_start_deg == 0.0 and THESIS.circle_start_deg == 270.0


def test_the_circle_start_moves_the_phase_not_the_path():
    """Circle(start_deg=90) is the published circle a quarter cycle on: same samples, shifted
    by N/4 rows; the thesis condition's circle is that one, the firmware's the published."""
    import numpy as np

    from firmware_py import trajectories
    from firmware_py.errors import ConfigError
    from lab.reproduce.conditions import FIRMWARE, THESIS

    a = trajectories.make("circle").table(0.005)
    b = trajectories.make("circle", start_deg=90.0).table(0.005)
    n = a.n // 4
    for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
        np.testing.assert_allclose(y, np.roll(x, -n, axis=0), atol=1e-9)
    assert THESIS.trajectory("circle", 4).start_deg == 270.0
    assert FIRMWARE.trajectory("circle", 4).start_deg == 0.0
    assert THESIS.signature("circle") != THESIS.replace(circle_start_deg=0.0).signature("circle")
    for bad in (-1.0, 360.0, float("nan")):
        with pytest.raises(ConfigError, match="start_deg"):
            trajectories.make("circle", start_deg=bad)


def test_a_circle_cycle_starting_at_the_joint_reversal_kills_the_hidden_layer():
    """The measured reason for the thesis condition's start (docs/trajectories.md): nn-ff on
    the circle at the printed eta. Starting at the top (0 deg), where joints 2 and 3 reverse, the
    second cycle is ~44x the thesis's E_p 0.0036 (0.158) and the hidden layer is dead by the
    third (0.249 from then on); starting 270 deg on, between the reversals, every cycle from the
    second is within 2x (0.00533 through cycle 8 here; 30 cycles in the docs)."""
    from lab.reproduce.conditions import THESIS
    from lab.reproduce.percycle import _cell, run

    cell = _cell("table-4.1", "nn-ff circ")
    between = [c["E_p"] for c in run(cell, THESIS, 8, {})["cycles"]]
    at_top = [c["E_p"] for c in run(cell, THESIS.replace(circle_start_deg=0.0), 3, {})["cycles"]]
    assert all(0.0036 / 2 < e < 0.0036 * 2 for e in between[1:])
    assert at_top[1] > 10 * 0.0036 and at_top[2] > 50 * 0.0036


def test_reproduce_all_json_summarises_the_given_tables(monkeypatch, capsys):
    import nnctl.reproduce as cli
    from nnctl.main import build_parser

    monkeypatch.setattr(cli, "given_ids", lambda: ["table-4.6"])
    args = build_parser().parse_args(["reproduce", "all", "--json", "--no-write",
                                      "--conditions", "firmware"])
    assert cli.run(args) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["conditions"] == "firmware"
    t = d["tables"]["table-4.6"]
    assert isinstance(t["ordering_matches"], bool) and t["max_ratio"] is not None
    assert "search" in t


def test_ties_are_judged_by_magnitude_for_negative_values():
    from lab.reproduce.compare import ordered

    assert ordered(1.0, 2.0) and not ordered(1.0, 1.2) and not ordered(2.0, 1.0)
    assert ordered(-0.025, -0.019) and not ordered(-0.020, -0.019)     # x 1.32, x 1.05
    assert ordered(-0.1, 0.1) and ordered(0.0, 0.1)
