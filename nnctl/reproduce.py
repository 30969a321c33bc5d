"""``nnctl reproduce ID``: run one of the thesis's tables or figures and write docs/results/ID.md."""
from __future__ import annotations

import os
import sys
import time

from nnctl.common import emit_json
from firmware_py.errors import ConfigError
from lab.reproduce import providers

DOCS_RESULTS = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "docs",
                                             "results"))


def register(sub):
    p = sub.add_parser("reproduce", help="reproduce a table or figure of the thesis",
                       description="Run a thesis table/figure; print it in the thesis's layout "
                       "(ours, thesis in parentheses) and write docs/results/ID.md.")
    p.add_argument("id", help="e.g. table-5.1, fig-5.10; 'list' prints all IDs")
    p.add_argument("--json", action="store_true", help="print {id, rows} as JSON (quiet)")
    p.add_argument("--plot-dir", default=None, help="where to write the PNGs "
                   "(default docs/results/img)")
    p.add_argument("--search", action="store_true",
                   help="redo the optimized-parameter search instead of the cached result")
    p.add_argument("--no-write", action="store_true", help="do not write docs/results/ID.md")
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
    if args.id not in ids:
        raise ConfigError("id", args.id, "one of " + ", ".join(sorted(ids)))
    prog = Progress(not args.json, args.id)
    t0 = time.monotonic()
    rep = ids[args.id](args.search, prog)
    prog.close()
    elapsed = time.monotonic() - t0
    plot_dir = args.plot_dir or os.path.join(DOCS_RESULTS, "img")
    os.makedirs(plot_dir, exist_ok=True)
    images = []
    for stem, draw in rep.figures:
        path = os.path.join(plot_dir, f"{stem}.png")
        draw(path)
        images.append(path)
    cmd = f"nnctl reproduce {args.id}" + (" --search" if args.search else "")
    if not args.no_write:
        _write_md(rep, cmd, images, elapsed)
    if args.json:
        emit_json({"id": rep.id, "rows": rep.rows, "notes": rep.notes})
    else:
        print(f"{rep.id}: {rep.title}")
        print("(ours, thesis in parentheses)\n")
        print(rep.table_md)
        for n in rep.notes:
            print("note:", n)
        print(f"\n{elapsed:.1f} s; figures: " + ", ".join(images))
    return 0


def _write_md(rep, cmd, images, elapsed):
    os.makedirs(DOCS_RESULTS, exist_ok=True)
    path = os.path.join(DOCS_RESULTS, f"{rep.id}.md")
    rel = [os.path.relpath(p, DOCS_RESULTS) for p in images]
    body = [f"# {rep.id}: {rep.title}", "", f"Produced by `{cmd}` ({elapsed:.0f} s). Cells: "
            "ours (thesis's published value in parentheses; 'withheld' where the thesis's cell "
            "is kept back). Optimized parameters come from the search rule of "
            "`lab/reproduce/search.py`, cached in `docs/results/tuned.json` "
            "(`--search` redoes it).", "", rep.table_md, ""]
    body += [f"- {n}" for n in rep.notes]
    body += ["", *[f"![{os.path.basename(r)}]({r})" for r in rel], ""]
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(body))
    os.replace(tmp, path)
