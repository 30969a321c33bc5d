"""``nnctl reproduce ID``: run one of the thesis's tables or figures and write docs/results/ID.md.

``--conditions thesis|firmware`` picks the world (lab/reproduce/conditions.py); the
default is ``thesis``: the command reproduces the thesis's experiments, so it runs the reading
under which they reproduce, and ``firmware`` keeps today's world reachable (its eta-search
column is today's table). ``nnctl reproduce all`` runs every given table and prints a summary
(``--json``: per table ``ordering_matches`` and ``max_ratio``, the eta search as its own entry).
"""
from __future__ import annotations

import os
import sys
import time

from nnctl.common import emit_json
from firmware_py.errors import ConfigError
from lab.reproduce import given_ids, providers, run_id
from nnctl.names import REPRODUCE_CONDITIONS as CONDITIONS
from nnctl.names import REPRODUCE_DEFAULT_CONDITIONS as DEFAULT

DOCS_RESULTS = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "docs",
                                             "results"))


def register(sub):
    p = sub.add_parser("reproduce", help="reproduce a table or figure of the thesis",
                       description="Run a thesis table/figure; print it in the thesis's layout "
                       "(ours, thesis in parentheses), then per printed value thesis, ours, "
                       "ratio and whether the ranks agree; write docs/results/ID.md. "
                       "'all' runs every given table and summarises them.")
    p.add_argument("id", help="e.g. table-5.1, fig-5.10; 'list' prints all IDs; 'all' runs the "
                   "given tables")
    p.add_argument("--conditions", default=DEFAULT, choices=CONDITIONS,
                   help=f"the world to run in (default {DEFAULT}: the reading under which the "
                   "thesis's tables reproduce; firmware: tip payload, our trajectories)")
    p.add_argument("--json", action="store_true", help="print {id, rows} as JSON (quiet)")
    p.add_argument("--plot-dir", default=None, help="where to write the PNGs "
                   "(default docs/results/img)")
    p.add_argument("--search", action="store_true",
                   help="redo the optimized-parameter search (the labelled eta-search column) "
                   "instead of the cached result")
    p.add_argument("--no-write", action="store_true", help="do not write docs/results/ID.md "
                   "(nor the PNGs, unless --plot-dir is given)")
    p.set_defaults(func=run)


class Progress:
    """A one-line progress bar on a terminal (stderr); silent elsewhere or under --json."""

    def __init__(self, enabled: bool, label: str):
        self.enabled = enabled and sys.stderr.isatty()
        self.label, self.done, self.t0 = label, 0, time.monotonic()

    def __call__(self):
        self.done += 1
        if self.enabled:
            sys.stderr.write(f"\r{self.label}: {self.done} runs, "
                             f"{time.monotonic() - self.t0:.0f} s")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def run(args) -> int:
    ids = providers()
    if args.id == "list":
        print("\n".join(sorted(ids)))
        return 0
    if args.id == "all":
        return _run_all(args, ids)
    if args.id not in ids:
        raise ConfigError("id", args.id, "one of all, list, " + ", ".join(sorted(ids)))
    _check_outputs(args, [args.id])
    prog = Progress(not args.json, args.id)
    t0 = time.monotonic()
    rep = run_id(ids[args.id], args.search, prog, args.conditions)
    prog.close()
    elapsed = time.monotonic() - t0
    images = _draw(rep, args) if not args.no_write or args.plot_dir else []
    cmd = _command(args)
    if not args.no_write:
        _write_md(rep, cmd, images)
    if args.json:
        out = {"id": rep.id, "rows": rep.rows, "notes": rep.notes}
        if rep.conditions:
            out["conditions"] = rep.conditions
        if rep.compare:
            out["compare"] = [c.to_json() for c in rep.compare]
            out["summary"] = rep.summary
        emit_json(out)
    else:
        print(f"{rep.id}: {rep.title}" + (f" [conditions: {rep.conditions}]"
                                          if rep.conditions else ""))
        print("(ours, thesis in parentheses)\n")
        print(rep.table_md)
        for n in rep.notes:
            print("note:", n)
        if rep.summary:
            print(_summary_line(rep.summary))
        print(f"\n{elapsed:.1f} s; figures: " + ", ".join(images))
    return 0


def _command(args) -> str:
    cmd = f"nnctl reproduce {args.id}"
    if args.conditions != DEFAULT:
        cmd += f" --conditions {args.conditions}"
    return cmd + (" --search" if args.search else "")


def _draw(rep, args) -> list:
    plot_dir = args.plot_dir or os.path.join(DOCS_RESULTS, "img")
    os.makedirs(plot_dir, exist_ok=True)
    images = []
    for stem, draw in rep.figures:
        path = os.path.join(plot_dir, f"{stem}.png")
        draw(path)
        images.append(path)
    return images


def _summary_line(s) -> str:
    line = (f"summary: ordering matches: {s['ordering_matches']}; max ours/thesis fold: "
            f"{_g(s['max_ratio'])}; {s['within_10x']} of {s['cells']} values within 10x; "
            f"{s['ranks_reversed']} with reversed ranks")
    if s.get("search"):
        line += (f"; eta search column: ordering {s['search']['ordering_matches']}, max fold "
                 f"{_g(s['search']['max_ratio'])}")
    return line


def _g(v) -> str:
    return v if isinstance(v, str) or v is None else f"{v:.3g}"


def _check_outputs(args, tids) -> None:
    """The figure directory and the results pages can be written: checked before the (long)
    runs, not after them (firmware_py.files.check_output)."""
    from firmware_py import files

    if not args.no_write or args.plot_dir:
        plot_dir = args.plot_dir or os.path.join(DOCS_RESULTS, "img")
        try:
            os.makedirs(plot_dir, exist_ok=True)
        except OSError as exc:
            raise ConfigError("plot-dir", plot_dir, f"a directory we may create files in "
                              f"({exc.strerror})") from None
        for tid in tids:
            files.check_output(os.path.join(plot_dir, f"{tid}.png"), "plot-dir", what="figure")
    if not args.no_write:
        for tid in tids:
            files.check_output(os.path.join(DOCS_RESULTS, f"{tid}.md"), "results",
                               what="results page")


def _run_all(args, ids) -> int:
    _check_outputs(args, given_ids())
    prog = Progress(not args.json, "all")
    tables = {}
    for tid in given_ids():
        rep = run_id(ids[tid], args.search, prog, args.conditions)
        if not args.no_write:
            _write_md(rep, _command(args).replace(" all", f" {tid}"), _draw(rep, args))
        tables[tid] = rep.summary or {"ordering_matches": None, "max_ratio": None}
        tables[tid]["conditions"] = rep.conditions
    prog.close()
    if args.json:
        emit_json({"conditions": args.conditions, "tables": tables})
        return 0
    print(f"given tables, conditions {args.conditions}:")
    for tid, s in tables.items():
        print(f"  {tid}: " + _summary_line(s).replace("summary: ", ""))
    return 0


def _write_md(rep, cmd, images):
    os.makedirs(DOCS_RESULTS, exist_ok=True)
    stem = rep.id if rep.conditions in (None, DEFAULT) else f"{rep.id}.{rep.conditions}"
    path = os.path.join(DOCS_RESULTS, f"{stem}.md")
    rel = [os.path.relpath(p, DOCS_RESULTS) for p in images]
    search = rep.search_note or ("The eta-search column comes from the search rule of "
                                 "`lab/reproduce/search.py`, cached in `docs/results/tuned.json` "
                                 "(`--search` redoes it).")
    body = [f"# {rep.id}: {rep.title}", "", f"Produced by `{cmd}`. Cells: ours (thesis's "
            "published value in parentheses; 'withheld' where the thesis's cell is kept back), "
            "at the thesis's printed parameters. " + search, "", rep.table_md, ""]
    body += [f"- {n}" for n in rep.notes]
    if rep.summary:
        body += ["", _summary_line(rep.summary)]
    body += ["", *[f"![{os.path.basename(r)}]({r})" for r in rel], ""]
    from firmware_py import files

    files.atomic_write(path, "\n".join(body), "results", what="results page")
