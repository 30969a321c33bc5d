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
    assert (tmp_path / "table-4.6.png").exists()


def test_unknown_id_is_a_named_error():
    out = subprocess.run([sys.executable, "-m", "nnctl", "reproduce", "table-9.9"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "error: id:" in out.stderr
