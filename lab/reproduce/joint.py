"""Joint-space reproductions: Tables 4.1-4.7 and 5.1-5.7, Figs. 4.12, 4.13 and 5.10."""
from __future__ import annotations

import json
import math
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from lab.reproduce import Reproduction
from lab.reproduce.compare import Compared, fmt, markdown, summary
from lab.reproduce.conditions import DEFAULT as DEFAULT_CONDITIONS
from lab.reproduce.conditions import FIRMWARE
from lab.reproduce.conditions import get as get_conditions
from lab.reproduce.search import DEFAULT_GRIDS, search
from lab.reproduce.cells import run_cell
from lab.reproduce.tables import GIVEN as TABLE_GIVEN
from lab.reproduce.tables import TABLES, Cell, th

RESULTS_DIR = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "results")
CACHE_PATH = os.path.normpath(os.path.join(RESULTS_DIR, "tuned.json"))


# -- tuned-parameter cache ----------------------------------------------------------------------
def load_cache(path: str = CACHE_PATH) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        return {}
    if not isinstance(data, dict) or data.get("version") != 1:
        return {}
    return data.get("entries", {})


def save_cache(entries: dict, path: str = CACHE_PATH) -> None:
    """Atomic write: a reader sees the old file or the new one, never half of one."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            os.fchmod(f.fileno(), 0o644)
            json.dump({"version": 1, "rule": "search.py docstring", "entries": entries}, f,
                      indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def tuned_value(cell: Cell, do_search: bool, cache: dict, progress=None,
                conditions=FIRMWARE, search_missing: bool = False) -> tuple:
    """(value, entry) of the cell's optimized parameter, from the cache or a fresh search in the
    given world; (None, None) when it is not cached and no search was asked for (a search runs
    for a missing entry only with ``search_missing``)."""
    key = cell.key + conditions.signature(cell.trajectory)
    entry = cache.get(key, {}).get(cell.tune)
    if entry is None and not (do_search or search_missing):
        return None, None
    if entry is None or do_search:
        res = search(cell, cell.tune, progress=progress, conditions=conditions)
        entry = {"value": res["best"], "E_p2": res["E_p2"],
                 "stable_range": _stable_range(res["points"]), "n_points": len(res["points"])}
        cache.setdefault(key, {})[cell.tune] = entry
    return entry["value"], entry


def _stable_range(points):
    st = [p["value"] for p in points if p["stable"]]
    return [min(st), max(st)] if st else None


# -- running cells ------------------------------------------------------------------------------
def _run_star(args):
    cell, value, conditions = args if len(args) == 3 else (*args, FIRMWARE)
    return run_cell(cell, value, conditions=conditions)


def run_cells(cells_and_values, workers=2, progress=None):
    jobs = list(cells_and_values)
    if workers > 1 and len(jobs) > 1:
        out = []
        with ProcessPoolExecutor(max_workers=workers) as ex:
            for r in ex.map(_run_star, jobs):
                out.append(r)
                if progress:
                    progress()
        return out
    out = []
    for j in jobs:
        out.append(_run_star(j))
        if progress:
            progress()
    return out




def table_markdown(rows, cells, keys=("eta", "E_p", "E_v", "E_c")) -> str:
    head = "| | " + " | ".join(r["scheme"] for r in rows) + " |"
    sep = "|---|" + "---|" * len(rows)
    lines = [head, sep]
    extra = sorted({k for c in cells for k in c.thesis if k not in ("eta", "E_p", "E_v", "E_c")}
                   | {c.tune for c in cells if c.tune and c.tune != "eta"})
    for k in list(keys) + extra:
        cols = []
        for r, c in zip(rows, cells):
            ours = r.get(k)
            pub = c.thesis.get(k)
            cols.append(f"{fmt(ours)} ({fmt(pub)})" if pub is not None else fmt(ours))
        lines.append(f"| {k} | " + " | ".join(cols) + " |")
    return "\n".join(lines)


def bar_figure(rows, cells, title):
    def draw(path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from lab.plots import _atomic_savefig

        fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(rows) + 2), 4))
        x = np.arange(len(rows))
        ours = [r["E_p"] if math.isfinite(r["E_p"]) else np.nan for r in rows]
        pub = [c.thesis.get("E_p") if isinstance(c.thesis.get("E_p"), (int, float)) else np.nan
               for c in cells]
        ax.bar(x - 0.2, ours, 0.4, label="ours")
        ax.bar(x + 0.2, pub, 0.4, label="thesis")
        ax.set_yscale("log")
        ax.set_xticks(x, [r["scheme"] for r in rows], rotation=60, ha="right", fontsize=8)
        ax.set_ylabel("E_p, second cycle (rad^2)")
        ax.set_title(title, fontsize=9)
        ax.legend()
        fig.tight_layout()
        _atomic_savefig(fig, path)
        plt.close(fig)

    return draw


# -- tables -------------------------------------------------------------------------------------
METRICS = ("E_p", "E_v", "E_c")


def compared(rows, cells, search_rows=None, search_values=None) -> list:
    """The per-value comparison (compare.py) of a table's rows against the thesis."""
    out = []
    for i, (r, c) in enumerate(zip(rows, cells)):
        for m in METRICS:
            t = c.thesis.get(m)
            if t is None:
                continue
            s = search_rows[i] if search_rows else None
            out.append(Compared(f"{c.group} {m}".strip(), c.label, m, t, r[m],
                                None if s is None else s[m],
                                None if search_values is None else search_values[i]))
    return out


def run_table(tid: str, do_search: bool = False, progress=None,
              conditions=DEFAULT_CONDITIONS) -> Reproduction:
    conditions = get_conditions(conditions)
    table = TABLES[tid]
    cache = load_cache()
    jobs, notes, svals = [], [], []
    for cell in table.cells:
        jobs.append((cell, None, conditions))
        value = None
        if cell.tune:
            value, entry = tuned_value(cell, do_search, cache, conditions=conditions)
            if entry is None:
                pass
            elif value is None:
                notes.append(f"{cell.label}: no stable {cell.tune} found on the search grid")
            elif entry.get("stable_range") and value <= entry["stable_range"][0] * (1 + 1e-9):
                notes.append(f"{cell.label}: the best {cell.tune} is the smallest stable one "
                             f"({value:.3g}): the loop does not gain from learning here")
            elif value >= DEFAULT_GRIDS[cell.tune][1] * (1 - 1e-9):
                notes.append(f"{cell.label}: the best {cell.tune} is the top of the search grid "
                             f"({value:.3g}): larger values were not tried")
        svals.append(value)
    if do_search:
        save_cache(cache)
    searched = [i for i, (c, v) in enumerate(zip(table.cells, svals)) if c.tune and v is not None]
    rows = run_cells(jobs + [(table.cells[i], svals[i], conditions) for i in searched],
                     progress=progress)
    rows, extra = rows[:len(jobs)], rows[len(jobs):]
    srows = None
    if searched and len(searched) == sum(1 for c in table.cells if c.tune):
        srows = list(rows)
        for i, r in zip(searched, extra):
            srows[i] = r
    for i, r in zip(searched, extra):
        rows[i]["search"] = {cell_tune(table.cells[i]): svals[i], "E_p": r["E_p"],
                             "E_v": r["E_v"], "E_c": r["E_c"]}
    comp = compared(rows, table.cells, srows, svals if srows else None)
    summ = summary(comp)
    notes = [f"conditions: {conditions.name} ({_world_text(conditions)}); parameters as printed "
             "(no search)"] + notes
    if not searched:
        notes.append("eta search column: not cached for these conditions "
                     "(`--search` runs it)")
    layout = table_markdown(rows, table.cells)
    rep = Reproduction(tid, table.title, rows, layout + "\n\nPer value (issue 17; ranks: "
                       "compare.py):\n\n" + markdown(comp), notes,
                       [(_stem(tid, conditions), bar_figure(rows, table.cells,
                                                            f"{tid}: {table.title}"))])
    rep.compare, rep.summary, rep.conditions = comp, summ, conditions.name
    return rep


def cell_tune(cell):
    return cell.tune


def _world_text(c) -> str:
    w = c.world()
    comp = w["composite"]
    return (f"payload {w['payload_model']}, rectangle +-{w['rect_amplitude']:g} rad, circle "
            f"from {w['circle_start_deg']:g} deg, composite "
            f"pose {comp['pose']}, oscillation {comp['osc']}, Ch. 5 composite {comp['ch5']}")


# -- figures ------------------------------------------------------------------------------------
def _sweep(tid, title, param, values, schemes, trajectories, base_opts, xlabel, log_x=False,
           extra_sets=None, progress=None, conditions=FIRMWARE):
    sets = extra_sets or [("", {})]
    cells, jobs = [], []
    for s in schemes:
        for tr in trajectories:
            for set_label, set_opts in sets:
                for v in values:
                    opts = dict(base_opts, **set_opts, **{param: v})
                    c = Cell(f"{s} {tr} {set_label}{param}={v:g}".replace("  ", " "), s, tr,
                             "ch4", opts, None, th())
                    cells.append((c, s, tr, set_label, v))
                    jobs.append((c, None, conditions))
    rows = run_cells(jobs, progress=progress)
    for r, (c, s, tr, set_label, v) in zip(rows, cells):
        r[param] = v
        if set_label:
            r["set"] = set_label.strip()
    lines = [f"| scheme | trajectory | {'set | ' if extra_sets else ''}" + " | ".join(
        f"{param}={v:g}" for v in values) + " |",
             "|---|---|" + ("---|" if extra_sets else "") + "---|" * len(values)]
    for s in schemes:
        for tr in trajectories:
            for set_label, _ in sets:
                sel = [r for r, (c, s2, tr2, sl, v) in zip(rows, cells)
                       if s2 == s and tr2 == tr and sl == set_label]
                lines.append(f"| {s} | {tr} | {set_label.strip() + ' | ' if extra_sets else ''}"
                             + " | ".join(fmt(r["E_p"]) for r in sel) + " |")

    def draw(path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from lab.plots import _atomic_savefig

        fig, axes = plt.subplots(1, len(trajectories), figsize=(4.2 * len(trajectories), 3.6))
        axes = np.atleast_1d(axes)
        for ax, tr in zip(axes, trajectories):
            for s in schemes:
                for set_label, _ in sets:
                    sel = [r for r, (c, s2, tr2, sl, v) in zip(rows, cells)
                           if s2 == s and tr2 == tr and sl == set_label]
                    ys = [r["E_p"] if math.isfinite(r["E_p"]) else np.nan for r in sel]
                    ax.plot(values, ys, "o-", label=f"{s} {set_label}".strip())
            ax.set_yscale("log")
            if log_x:
                ax.set_xscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("E_p, second cycle (rad^2)")
            ax.set_title(tr)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        _atomic_savefig(fig, path)
        plt.close(fig)

    return Reproduction(tid, title, rows, "\n".join(lines),
                        [f"conditions: {conditions.name} ({_world_text(conditions)})"],
                        [(_stem(tid, conditions), draw)])


def _stem(tid, conditions) -> str:
    """Figure file stem: ID under the default conditions, ID.NAME under the others."""
    return tid if conditions.name == DEFAULT_CONDITIONS else f"{tid}.{conditions.name}"


def fig_4_12(do_search=False, progress=None, conditions=DEFAULT_CONDITIONS):
    return _sweep("fig-4.12", "Errors versus hidden neurons n_H (alpha = 0.9, eta = 0.01): "
                  "w(0) = 0 (thesis) and uniform +-0.5 (seed 0)", "hidden", list(range(1, 11)),
                  ["nn-ff", "nn-fb"], ["rectangular", "circle", "composite"], {"eta": 0.01},
                  "n_H", extra_sets=[("w0=zero ", {"init": "zero"}),
                                     ("w0=uniform ", {"init": "uniform", "seed": 0})],
                  progress=progress, conditions=get_conditions(conditions))


def fig_4_13(do_search=False, progress=None, conditions=DEFAULT_CONDITIONS):
    etas = [0.001, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05]
    return _sweep("fig-4.13", "Errors versus update rate eta (alpha = 0.9, n_H = 6, w(0) = 0)",
                  "eta", etas, ["nn-ff", "nn-fb"], ["rectangular", "circle", "composite"], {},
                  "eta", log_x=True, progress=progress, conditions=get_conditions(conditions))


FAMILIES = {
    # Fig. 5.10: A-times the low gains along critical damping: K_D = 10 A, K_P = 25 A^2
    "fig5.10": [(a, (25.0 * a * a, 10.0 * a)) for a in range(1, 6)],
    # Fig. 5.16: A-times K_P = 50, K_D = 20: K_P = 50 A, K_D = 20 A
    "fig5.16": [(a, (50.0 * a, 20.0 * a)) for a in range(1, 11)],
}


def fig_5_10(do_search=False, progress=None, conditions=DEFAULT_CONDITIONS):
    conditions = get_conditions(conditions)
    cache = load_cache()
    missing = []
    rows, jobs, meta = [], [], []
    for fam, pts in FAMILIES.items():
        for a, (kp, kd) in pts:
            for scheme in ("rct1", "fel1"):
                cell = Cell(f"{scheme} {fam} A={a}", scheme, "circle", (kp, kd), {}, "eta", th())
                value, entry = tuned_value(cell, do_search, cache, conditions=conditions,
                                           search_missing=conditions is FIRMWARE)
                if entry is None:
                    missing.append(cell.label)
                jobs.append((cell, value, conditions))
                meta.append((fam, a, kp, kd, scheme))
    if do_search:
        save_cache(cache)
    rows = run_cells(jobs, progress=progress)
    for r, (fam, a, kp, kd, scheme) in zip(rows, meta):
        r.update({"family": fam, "factor": a, "kp": kp, "kd": kd})
    lines = ["| family | A | K_P | K_D | RCT I eta | RCT I E_c | FEL I eta | FEL I E_c |",
             "|---|---|---|---|---|---|---|---|"]
    for fam, pts in FAMILIES.items():
        for a, (kp, kd) in pts:
            rr = {r["controller"]: r for r in rows if r["family"] == fam and r["factor"] == a}
            lines.append(f"| {fam} | {a} | {kp:g} | {kd:g} | {fmt(rr['rct1']['eta'])} | "
                         f"{fmt(rr['rct1']['E_c'])} | {fmt(rr['fel1']['eta'])} | "
                         f"{fmt(rr['fel1']['E_c'])} |")
    notes = [f"conditions: {conditions.name} ({_world_text(conditions)})"]
    if missing:
        notes.append(f"no searched eta cached for {len(missing)} points in these conditions: "
                     "they run at the scheme's default eta (`--search` searches them)")
    for fam in FAMILIES:
        for scheme in ("rct1", "fel1"):
            ec = [r["E_c"] for r in rows if r["family"] == fam and r["controller"] == scheme]
            fin = [e for e in ec if math.isfinite(e) and e > 0]
            if fin:
                notes.append(f"{fam} {scheme}: E_c max/min over the gain factors = "
                             f"{max(fin) / min(fin):.3g}")

    def draw(path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from lab.plots import _atomic_savefig

        fig, axes = plt.subplots(2, 2, figsize=(10, 7))
        for j, fam in enumerate(FAMILIES):
            for scheme in ("rct1", "fel1"):
                sel = [r for r in rows if r["family"] == fam and r["controller"] == scheme]
                a = [r["factor"] for r in sel]
                axes[0, j].plot(a, [r["eta"] or np.nan for r in sel], "o-", label=scheme)
                axes[1, j].plot(a, [r["E_c"] if math.isfinite(r["E_c"]) else np.nan
                                    for r in sel], "o-", label=scheme)
            axes[0, j].set_title(f"{fam}: optimal eta")
            axes[1, j].set_title(f"{fam}: E_c at the optimal eta")
            for ax in axes[:, j]:
                ax.set_yscale("log")
                ax.set_xlabel("gain factor A")
                ax.grid(True, alpha=0.3)
                ax.legend()
        fig.tight_layout()
        _atomic_savefig(fig, path)
        plt.close(fig)

    return Reproduction("fig-5.10", "Optimal eta and E_c versus PD-gain factor, RCT I vs FEL I "
                        "(Fig. 5.10 family K_D = 10A, K_P = 25A^2; Fig. 5.16 family K_P = 50A, "
                        "K_D = 20A); circle, second cycle", rows, "\n".join(lines), notes,
                        [(_stem("fig-5.10", conditions), draw)])


def _table_runner(tid):
    def run(do_search=False, progress=None, conditions=DEFAULT_CONDITIONS):
        return run_table(tid, do_search, progress, conditions)

    return run


IDS = {tid: _table_runner(tid) for tid in TABLES}
GIVEN = tuple(t for t in TABLE_GIVEN if t in IDS)
IDS.update({"fig-4.12": fig_4_12, "fig-4.13": fig_4_13, "fig-5.10": fig_5_10})
