"""Ours against the thesis, cell by cell (issue 17): value, ratio, and whether the ranks agree.

A table's comparison is a list of :class:`Compared` values. Each belongs to a ``group``: the
values the thesis ranks against each other (one metric of one trajectory or gain set, across
the table's schemes). Rules, the same for every table (joint and Cartesian):

* ``ratio`` = ours / thesis where the thesis prints a number (None where it reads [withheld] or
  has no entry; inf where ours is unstable). ``fold`` = max(ratio, 1 / ratio).
* Ranks: two values of a group whose thesis numbers differ by more than ``TIE`` (x 1.25, in
  magnitude for two values of one sign: :func:`ordered`) must come out in the same order in ours; closer pairs are ties in the thesis (the text calls such
  schemes "comparable") and are not checked. A value's ``rank_ok`` is False if any checked pair
  it belongs to is reversed (or ours is not finite); None if it has no checked pair.
* A table's ``ordering_matches``: every checked pair in every group agrees; ``max_ratio``: the
  largest fold over its numeric cells.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from lab.reproduce.tables import W

TIE = 1.25


@dataclass
class Compared:
    group: str
    scheme: str
    metric: str
    thesis: object            # float, "withheld" or None
    ours: float
    search: float | None = None      # ours at the searched parameter (labelled column)
    search_value: float | None = None
    ratio: float | None = None
    rank_ok: bool | None = None

    def to_json(self) -> dict:
        d = asdict(self)
        for k in ("ours", "search", "ratio"):
            v = d[k]
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None if math.isnan(v) else "inf"
        return d


def numeric(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def ratio(thesis, ours):
    if not numeric(thesis) or thesis == 0:
        return None
    if ours is None or not math.isfinite(ours):
        return math.inf
    return ours / thesis


def fold(r):
    if r is None:
        return None
    if r == 0:
        return math.inf
    return max(r, 1.0 / r) if math.isfinite(r) else math.inf


def ordered(a, b) -> bool:
    """The thesis orders a before b: a < b and not a tie (same sign and magnitudes within
    ``TIE`` of each other; for positive values a * TIE < b)."""
    if not a < b:
        return False
    if (a > 0) == (b > 0) and a != 0 and b != 0:
        lo, hi = sorted((abs(a), abs(b)))
        return hi > TIE * lo
    return True


def _pairs(items):
    """Checked pairs (a, b) of one group whose thesis values are ordered a before b."""
    num = [c for c in items if numeric(c.thesis)]
    for a in num:
        for b in num:
            if ordered(a.thesis, b.thesis):
                yield a, b


def _agree(a_ours, b_ours) -> bool:
    return (a_ours is not None and b_ours is not None and math.isfinite(a_ours)
            and math.isfinite(b_ours) and a_ours < b_ours)


def rank(items: list, key: str = "ours") -> bool | None:
    """Fill ratio and rank_ok (from ``key``: "ours" or "search") in place; return whether every
    checked pair agrees (None if there is no checked pair)."""
    groups: dict = {}
    for c in items:
        c.ratio = ratio(c.thesis, c.ours)
        if key == "ours":
            c.rank_ok = None
        groups.setdefault(c.group, []).append(c)
    verdict = None
    state = {}
    for g in groups.values():
        for a, b in _pairs(g):
            ok = _agree(getattr(a, key), getattr(b, key))
            for c in (a, b):
                state[id(c)] = state.get(id(c), True) and ok
            verdict = ok if verdict is None else (verdict and ok)
    if key == "ours":
        for c in items:
            c.rank_ok = state.get(id(c))
    return verdict


def summary(items: list) -> dict:
    """``ordering_matches``, ``max_ratio`` and counts for one table; plus the same for the
    eta-search column where every compared cell has a searched value."""
    ordering = rank(items)
    folds = [fold(c.ratio) for c in items if c.ratio is not None]
    out = {"ordering_matches": ordering, "max_ratio": max(folds) if folds else None,
           "cells": len(folds), "within_10x": sum(1 for f in folds if f <= 10.0),
           "ranks_reversed": sum(1 for c in items if c.rank_ok is False),
           "withheld": sum(1 for c in items if c.thesis == W)}
    if items and any(numeric(c.thesis) for c in items) and all(
            c.search is not None for c in items if numeric(c.thesis)):
        sr = [fold(ratio(c.thesis, c.search)) for c in items if numeric(c.thesis)]
        out["search"] = {"ordering_matches": rank(items, key="search"), "max_ratio": max(sr)}
        rank(items)     # restore rank_ok of ours
    else:
        out["search"] = None
    if out["max_ratio"] is not None and not math.isfinite(out["max_ratio"]):
        out["max_ratio"] = "inf"
    if out["search"] and not math.isfinite(out["search"]["max_ratio"]):
        out["search"]["max_ratio"] = "inf"
    return out


def fmt(v, none: str = "") -> str:
    """A table cell: ``none`` for a missing value, 'withheld', a string as it is, 'unstable'
    for a non-finite number, else 4 significant digits."""
    if v is None:
        return none
    if v == W:
        return "withheld"
    if isinstance(v, str):
        return v
    if not math.isfinite(v):
        return "unstable"
    return f"{v:.4g}"


def _f(v) -> str:
    return fmt(v, none="-")


def markdown(items: list, search_label: str = "eta search") -> str:
    """One line per compared value: group, scheme, metric, thesis, ours, ratio, ranks, and the
    search column."""
    rank(items)
    has_search = any(c.search is not None for c in items)
    head = "| group | scheme | metric | thesis | ours | ours / thesis | ranks agree |"
    sep = "|---|---|---|---|---|---|---|"
    if has_search:
        head += f" {search_label}: value | {search_label}: ours |"
        sep += "---|---|"
    lines = [head, sep]
    for c in items:
        rk = {True: "yes", False: "NO", None: "-"}[c.rank_ok]
        line = (f"| {c.group} | {c.scheme} | {c.metric} | {_f(c.thesis)} | {_f(c.ours)} | "
                f"{_f(c.ratio)} | {rk} |")
        if has_search:
            line += f" {_f(c.search_value)} | {_f(c.search)} |"
        lines.append(line)
    return "\n".join(lines)
