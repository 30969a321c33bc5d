"""The documented parameter search behind "eta is optimized" (and BR, gamma where a table
optimises those).

Rule: over a log-spaced grid (3 points per decade, then 4 more between the best point's
neighbours), run ``check_cycles`` cycles; a run is *stable* if it finishes without a safe stop
and E_p does not grow after the second cycle (max of cycles 3.. <= 2 x cycle 2 + 1e-9 rad^2).
The chosen value is the stable one with the lowest second-cycle E_p. No other per-table
constants are used.
"""
from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from lab.simulate import simulate

DEFAULT_GRIDS = {
    "eta": (1e-9, 1.0),
    "bound": (5.0, 500.0),
    "gamma": (5e-5, 5.0),        # per-sample increment (Craig; 0.01 .. 1000 1/s at T = 5 ms)
}


def log_grid(lo: float, hi: float, per_decade: int = 3) -> list[float]:
    n = int(round(math.log10(hi / lo) * per_decade)) + 1
    return [float(v) for v in np.logspace(math.log10(lo), math.log10(hi), n)]


def evaluate(cell, param: str, value: float, check_cycles: int = 5, conditions=None) -> dict:
    """Run one candidate in ``conditions``' world (None: the firmware world); return
    {"value", "E_p2", "stable"}. The other parameters are the thesis's printed ones."""
    from lab.reproduce.cells import cell_options, sim_kwargs
    from lab.reproduce.conditions import FIRMWARE

    conditions = conditions or FIRMWARE
    kw = sim_kwargs(cell, conditions)
    opts = cell_options(cell, conditions)
    opts[param] = value
    r = simulate(kw.pop("controller"), cell.trajectory, cycles=check_cycles, options=opts, **kw)
    cyc = r["cycles"]
    stable = (len(cyc) == check_cycles and "safe_stop" not in r
              and all(math.isfinite(c["E_p"]) for c in cyc))
    if stable:
        e2 = cyc[1]["E_p"]
        stable = max(c["E_p"] for c in cyc[2:]) <= 2.0 * e2 + 1e-9
    return {"value": value, "E_p2": cyc[1]["E_p"] if len(cyc) > 1 else math.inf,
            "stable": bool(stable)}


def _eval_star(args):
    return evaluate(*args)


def search(cell, param: str = "eta", grid=None, check_cycles: int = 5, workers: int = 2,
           refine: bool = True, progress=None, conditions=None) -> dict:
    """Return {"best": value, "E_p2": ..., "points": [...]} for one table cell."""
    grid = list(grid) if grid is not None else log_grid(*DEFAULT_GRIDS[param])
    points = _run(cell, param, grid, check_cycles, workers, progress, conditions)
    best = _best(points)
    if refine and best is not None and len(grid) > 2:
        i = grid.index(best["value"])
        lo = grid[max(i - 1, 0)]
        hi = grid[min(i + 1, len(grid) - 1)]
        fine = [v for v in log_grid(lo, hi, 6) if all(abs(v / g - 1) > 1e-9 for g in grid)]
        points += _run(cell, param, fine, check_cycles, workers, progress, conditions)
        best = _best(points)
    return {"param": param, "best": None if best is None else best["value"],
            "E_p2": None if best is None else best["E_p2"],
            "points": sorted(points, key=lambda p: p["value"])}


def _best(points):
    stable = [p for p in points if p["stable"]]
    return min(stable, key=lambda p: p["E_p2"]) if stable else None


def _run(cell, param, values, check_cycles, workers, progress, conditions=None):
    jobs = [(cell, param, v, check_cycles, conditions) for v in values]
    out = []
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for p in ex.map(_eval_star, jobs):
                out.append(p)
                if progress:
                    progress()
    else:
        for j in jobs:
            out.append(_eval_star(j))
            if progress:
                progress()
    return out
