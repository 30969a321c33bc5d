"""nnctl sweep: point identity, uncertainty seeds, engines agree exactly, resumable output."""
import io
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from nnctl.main import main
from firmware_py.errors import ConfigError
from lab.sweep import (COLUMNS, HEADER, Journal, Point, Progress, SweepSpec,
                               encode_row, evaluate_point, preset, read_results, run_sweep,
                               uncertainty)

SMALL = ["--schemes", "rct1", "--gain-family", "fig5.10", "--factors", "1,2", "--eta", "1e-4"]


def _same(rows):
    """Rows as text without the wall time: equal text = equal numbers, NaN included."""
    return sorted(encode_row(dict(r, wall_time=0.0)) for r in rows)


# -- identity and the grid ----------------------------------------------------------------------
def test_point_id_is_a_stable_hash_of_the_parameters():
    p = Point("rct1", "circle", 1e-4, 25.0, 10.0, seed=0, cycles=2, T=0.005, gains="low")
    assert p.id == Point("rct1", "circle", 0.0001, 25, 10, gains="fig5.10 A=1").id
    assert p.id == "4d66c261852826ac"            # pinned: resuming must survive releases
    others = [Point("fel1", "circle", 1e-4, 25.0, 10.0), Point("rct1", "composite", 1e-4, 25, 10),
              Point("rct1", "circle", 2e-4, 25, 10), Point("rct1", "circle", None, 25, 10),
              Point("rct1", "circle", 1e-4, 26, 10), Point("rct1", "circle", 1e-4, 25, 11),
              Point("rct1", "circle", 1e-4, 25, 10, seed=1),
              Point("rct1", "circle", 1e-4, 25, 10, cycles=3),
              Point("rct1", "circle", 1e-4, 25, 10, T=0.004),
              Point("rct1", "circle", 1e-4, 25, 10, options=(("hidden", 3),))]
    ids = {o.id for o in others}
    assert len(ids) == len(others) and p.id not in ids


def test_uncertainty_seed_zero_is_the_thesis_plant_and_others_are_within_20_percent():
    assert uncertainty(0) == (10.0, 5.0, 8.0)
    draws = [uncertainty(s) for s in range(1, 200)]
    assert uncertainty(1) == draws[0]                            # deterministic
    for d in draws:
        for v, nominal in zip(d, (10.0, 5.0, 8.0)):
            assert 0.8 * nominal <= v <= 1.2 * nominal
    assert len(set(draws)) == len(draws)
    payloads = [d[0] for d in draws]
    assert min(payloads) < 8.5 and max(payloads) > 11.5          # spread over the whole range
    assert uncertainty(1) == pytest.approx((8.72665, 4.02154, 7.99389), abs=1e-5)   # pinned
    with pytest.raises(ConfigError):
        uncertainty(-1)


def test_presets_expand_to_the_figures_grids():
    counts = {"fig-4.12": 2 * 3 * 10 * 2, "fig-4.13": 2 * 3 * 8, "fig-5.10": 2 * 5 * 16,
              "fig-5.16": 2 * 10 * 16}
    for name, n in counts.items():
        spec = SweepSpec(**preset(name))
        assert len(spec.points()) == n, name
    kp = sorted({p.kp for p in SweepSpec(**preset("fig-5.10")).points()})
    assert kp == [25.0, 100.0, 225.0, 400.0, 625.0]
    etas = sorted({p.eta for p in SweepSpec(**preset("fig-5.10")).points()})
    assert etas[0] == 1e-6 and etas[-1] == 0.1 and etas[3] == 1e-5


def test_repeated_settings_count_once_and_default_gains_follow_the_chapter():
    spec = SweepSpec(["rct1", "nn-ff"], etas=[1e-3, 0.001], seeds=[0, 0])
    pts = spec.points()
    assert len(pts) == 2
    assert {(p.scheme, p.kp, p.kd, p.gains) for p in pts} == {
        ("rct1", 625.0, 50.0, "high"), ("nn-ff", 100.0, 20.0, "ch4")}


def test_seed_changes_the_plant_and_the_numbers():
    a = evaluate_point(Point("pd", "circle", None, 625.0, 50.0, seed=0))
    b = evaluate_point(Point("pd", "circle", None, 625.0, 50.0, seed=3))
    assert (a["payload"], a["coulomb"], a["viscous"]) == (10.0, 5.0, 8.0)
    assert b["payload"] == uncertainty(3)[0]
    assert a["E_p2"] != b["E_p2"] and a["stable"] and b["stable"]
    assert a["eta"] is None and list(a) == COLUMNS


def test_one_point_matches_nnctl_simulate():
    from firmware_py.controllers import Gains
    from lab.simulate import simulate

    row = evaluate_point(Point("rct1", "circle", 1e-4, 100.0, 20.0))
    r = simulate("rct1", "circle", gains=Gains.of(100.0, 20.0), cycles=2,
                 options={"eta": 1e-4})
    assert row["E_p1"] == r["cycles"][0]["E_p"] and row["E_p2"] == r["cycles"][1]["E_p"]
    assert row["E_c2"] == r["cycles"][1]["E_c"] and row["stable"] and not row["safe_stop"]


def test_unstable_point_is_flagged_not_raised():
    row = evaluate_point(Point("fel1", "circle", 0.5, 25.0, 10.0, cycles=3))
    assert row["stable"] is False and row["error"] == ""


# -- engines ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_local():
    # loopback only (Ray reads this at import), no usage reporting
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install ray)")
    try:
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    except Exception as exc:  # pragma: no cover - depends on the sandbox
        pytest.skip(f"a local Ray instance cannot start here: {type(exc).__name__}: {exc}")
    yield ray
    ray.shutdown()


def test_fig_5_10_grid_same_numbers_on_local_pool_and_ray(tmp_path, ray_local, capsys):
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "local.csv"), "--workers", "2"]) == 0
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "ray.csv"), "--engine", "ray"]) == 0
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "inproc.csv"), "--workers", "1"]) == 0
    local = read_results(str(tmp_path / "local.csv"))
    ray_rows = read_results(str(tmp_path / "ray.csv"))
    inproc = read_results(str(tmp_path / "inproc.csv"))
    assert len(local) == 2 and {r["kp"] for r in local} == {25.0, 100.0}
    assert all(math.isfinite(r["E_p2"]) and r["wall_time"] > 0 for r in local)
    assert _same(local) == _same(ray_rows) == _same(inproc)


# -- resumable output ---------------------------------------------------------------------------
def _spec():
    return SweepSpec(["rct1"], etas=[1e-5, 1e-4, 1e-3], gains=[("low", 25.0, 10.0)])


def test_rerun_computes_only_missing_points_and_ignores_a_torn_line(tmp_path):
    out = str(tmp_path / "s.csv")
    full = run_sweep(_spec(), out, workers=1)
    assert full.computed == 3 and full.reused == 0
    text = open(out).read()
    lines = text.splitlines(keepends=True)
    assert lines[0] == HEADER and len(lines) == 4
    # as if killed while writing the third row: two rows and half of the third
    with open(out, "w") as f:
        f.write("".join(lines[:3]) + lines[3][:40])
    seen = []
    again = run_sweep(_spec(), out, workers=1, progress=seen.append)
    assert again.computed == 1 and again.reused == 2 and len(seen) == 1
    assert any("torn" in n for n in again.notes)
    assert seen[0]["point_id"] == lines[3].split(",")[0]
    assert _same(again.rows) == _same(full.rows)
    after = open(out).read().splitlines()
    assert len(after) == 4 and all(len(a.split(",")) >= len(COLUMNS) for a in after)
    third = run_sweep(_spec(), out, workers=1)
    assert third.computed == 0 and third.reused == 3 and open(out).read().count("\n") == 4


def test_killed_sweep_resumes_where_it_stopped(tmp_path):
    out = tmp_path / "k.csv"
    cmd = [sys.executable, "-m", "nnctl", "sweep", "--schemes", "pd",
           "--seeds", "0..11", "--gains", "low", "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    try:
        while time.monotonic() < deadline:
            if out.exists() and out.read_text().count("\n") >= 3:    # header + 2 rows
                break
            if proc.poll() is not None:
                pytest.fail("sweep ended early: " + proc.stderr.read().decode())
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(10)
    done_before = {r["point_id"] for r in read_results(str(out))}
    assert 2 <= len(done_before) < 12
    spec = SweepSpec(["pd"], gains=[("low", 25.0, 10.0)], seeds=list(range(12)))
    computed = []
    res = run_sweep(spec, str(out), workers=1, progress=computed.append)
    assert res.computed == 12 - len(done_before) == len(computed)
    assert not done_before & {r["point_id"] for r in computed}
    assert len(read_results(str(out))) == 12


def test_journal_lines_are_whole_rows_and_header_is_checked(tmp_path):
    out = tmp_path / "h.csv"
    out.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(ConfigError) as e:
        run_sweep(_spec(), str(out), workers=1)
    assert e.value.field == "out"
    row = evaluate_point(Point("rct1", "circle", 1e-4, 25.0, 10.0,
                               options=(("hidden", 3), ("init", "zero"))))
    line = encode_row(row)
    assert line.endswith("\n") and line.count("\n") == 1
    j = Journal(str(tmp_path / "j.csv"))
    assert j.open() == []
    j.append(row)
    j.close()
    back = read_results(str(tmp_path / "j.csv"))
    assert _same(back) == _same([row]) and json.loads(back[0]["options"])["hidden"] == 3


def test_a_second_sweep_on_the_same_file_is_refused(tmp_path):
    j = Journal(str(tmp_path / "x.csv"))
    j.open()
    try:
        with pytest.raises(ConfigError, match="locked"):
            run_sweep(_spec(), str(tmp_path / "x.csv"), workers=1)
    finally:
        j.close()


def test_parquet_output_resumes_from_its_journal(tmp_path):
    pytest.importorskip("pyarrow")
    out = str(tmp_path / "s.parquet")
    csv_rows = run_sweep(_spec(), str(tmp_path / "ref.csv"), workers=1).rows
    # a journal left by a killed parquet sweep: one finished row
    j = Journal(out + ".partial.csv")
    j.open()
    j.append(csv_rows[0])
    j.close()
    res = run_sweep(_spec(), out, workers=1)
    assert res.computed == 2 and res.reused == 1
    assert not os.path.exists(out + ".partial.csv")
    back = read_results(out)
    assert _same(back) == _same(csv_rows)
    assert run_sweep(_spec(), out, workers=1).computed == 0


def test_parquet_without_pyarrow_is_a_named_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "s.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out" in err[0] and ".csv" in err[0] and "pyarrow" in err[0]
    assert not os.path.exists(tmp_path / "s.parquet.partial.csv")


# -- command line -------------------------------------------------------------------------------
def test_cli_plot_json_and_dry_run(tmp_path, capsys):
    out, png = str(tmp_path / "c.csv"), str(tmp_path / "c.png")
    argv = ["sweep", "--schemes", "rct1,fel1", "--eta-grid", "1e-5:1e-4:1", "--gains", "low",
            "--out", out]
    assert main([*argv, "--dry-run"]) == 0
    assert capsys.readouterr().out.startswith("4 points, 4 to run")
    assert main([*argv, "--plot", png, "--json", "--workers", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["points"] == summary["computed"] == 4 and summary["errors"] == 0
    assert {b["scheme"] for b in summary["best"]} == {"rct1", "fel1"}
    assert os.path.getsize(png) > 10_000
    assert main([*argv, "--dry-run"]) == 0
    assert "0 to run" in capsys.readouterr().out
    assert main(argv) == 0
    assert "0 computed, 4 already" in capsys.readouterr().out


@pytest.mark.parametrize("extra, field", [
    (["--schemes", "nope"], "schemes"),
    (["--schemes", "pd", "--eta", "1e-3"], "option"),
    (["--schemes", "rct1", "--gain-family", "fig5.10", "--factors", "7"], "factors"),
    (["--schemes", "rct1", "--factors", "1"], "factors"),
    (["--schemes", "rct1", "--cycles", "1"], "cycles"),
    (["--schemes", "rct1", "--eta", "0"], "eta"),
    (["--schemes", "rct1", "--eta-grid", "1e-3:1e-5:3"], "eta-grid"),
    (["--schemes", "rct1", "--seeds", "-1"], "seeds"),
    (["--schemes", "rct1", "--trajectory", "square"], "trajectory"),
    (["--schemes", "rct1", "--option", "hidden"], "option"),
    (["--schemes", "rct1", "--option", "wings=2"], "option"),
    (["--schemes", "rct1", "--kp-kd", "625"], "kp-kd"),
    (["--schemes", "rct1", "--workers", "0"], "workers"),
    ([], "schemes"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, field):
    assert main(["sweep", *extra, "--out", str(tmp_path / "e.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"nnctl sweep: error: {field}:"), err


def test_bad_out_suffix(tmp_path, capsys):
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "e.txt")]) == 2
    assert "csv or .parquet" in capsys.readouterr().err


def test_progress_bar_only_on_a_tty():
    quiet = io.StringIO()
    p = Progress(3, stream=quiet)
    for _ in range(3):
        p()
    p.close()
    assert quiet.getvalue() == ""

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    p = Progress(stream=tty)
    p.start(2, reused=5)
    p()
    p()
    p.close()
    out = tty.getvalue()
    assert "5 points already" in out and "2/2 points" in out and out.endswith("\n")


def test_ray_engine_without_ray_is_a_named_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["sweep", *SMALL, "--out", str(tmp_path / "r.csv"), "--engine", "ray"]) == 2
    assert "pip install ray" in capsys.readouterr().err
