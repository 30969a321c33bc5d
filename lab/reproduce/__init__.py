"""``nnctl reproduce``: the thesis's tables and figures, run by the code.

Each provider module in this package exposes ``IDS``: a dict from reproduction ID (e.g.
"table-5.1", "fig-7.29") to a callable ``run(search: bool, progress) -> Reproduction``.
``progress`` is a callable ``progress(done, total)`` (or None). :func:`providers` collects them.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field

# Modules of this package that provide IDs.
PROVIDER_MODULES = ["joint", "background", "force"]


@dataclass
class Reproduction:
    """What one ID produced: JSON rows, a markdown table in the thesis's layout, and figures.

    ``rows``: list of dicts (JSON-ready; keys per the issue: scheme, eta, E_p, E_v, E_c for
    tables; case, scheme, f_ss, rms_force_error, overshoot_pct, settling_s, contact_s for force
    tasks). ``figures``: list of (file stem, callable(path)) that write a PNG.
    """

    id: str
    title: str
    rows: list
    table_md: str
    notes: list = field(default_factory=list)
    figures: list = field(default_factory=list)


def providers() -> dict:
    ids = {}
    for name in PROVIDER_MODULES:
        try:
            mod = importlib.import_module(f"lab.reproduce.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"lab.reproduce.{name}":
                continue
            raise
        ids.update(mod.IDS)
    return ids
