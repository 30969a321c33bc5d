"""``nnctl reproduce``: the thesis's tables and figures, run by the code.

Each provider module in this package exposes ``IDS``: a dict from reproduction ID (e.g.
"table-5.1", "fig-7.29") to a callable ``run(search: bool, progress, conditions="thesis")
-> Reproduction``. ``progress`` is a callable ``progress()`` per finished run (or None);
``conditions`` names the world (:mod:`.conditions`: "thesis" or "firmware"); a provider that
does not take it runs its one world (:func:`run_id` calls it without). :func:`providers`
collects them.

A table whose cells the thesis prints fills :attr:`Reproduction.compare` with
:class:`.compare.Compared` values (thesis, ours, ratio, ranks); ``nnctl reproduce all``
summarises every provider's ``GIVEN`` IDs from them (:func:`.compare.summary`).
"""
from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field

# Modules of this package that provide IDs.
PROVIDER_MODULES = ["joint", "background", "force", "cartesian"]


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
    compare: list = field(default_factory=list)      # compare.Compared, per printed value
    summary: dict | None = None                      # compare.summary(compare)
    conditions: str | None = None                    # the world it ran in (None: its only one)
    search_note: str | None = None                   # where its search column comes from


def _modules():
    for name in PROVIDER_MODULES:
        try:
            yield importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{__name__}.{name}":
                continue
            raise


def providers() -> dict:
    ids = {}
    for mod in _modules():
        ids.update(mod.IDS)
    return ids


def given_ids() -> list:
    """The IDs whose result cells the thesis prints (each provider's ``GIVEN``), in order."""
    out = []
    for mod in _modules():
        out += [i for i in getattr(mod, "GIVEN", ()) if i in mod.IDS and i not in out]
    return out


def run_id(run, search: bool = False, progress=None, conditions: str | None = None):
    """Call a provider's ``run`` with ``conditions`` if it takes them (see the module doc)."""
    if conditions is not None and "conditions" in inspect.signature(run).parameters:
        rep = run(search, progress, conditions=conditions)
        if rep.conditions is None:      # the world it ran in names its results page
            rep.conditions = conditions
        return rep
    return run(search, progress)
