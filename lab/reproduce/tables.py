"""What each ``nnctl reproduce`` ID runs, and the thesis's published figures beside it.

A table is a list of cells (one scheme on one trajectory with one gain set and options); a cell
whose parameter the thesis "optimized" names it in ``tune`` and gets it from the search
(:mod:`.search`), cached in docs/results/tuned.json. Thesis values: numbers where the text
gives them, "withheld" where it reads [withheld], None where the cell has no such entry.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from firmware_py.controllers import Gains, gains_preset

W = "withheld"


@dataclass(frozen=True)
class Cell:
    label: str
    controller: str
    trajectory: str
    gains: object = None          # preset name, (kp, kd), or None for the scheme's default
    options: dict = field(default_factory=dict)
    tune: str | None = None       # "eta" | "bound" | "gamma" (thesis: optimized)
    thesis: dict = field(default_factory=dict)
    group: str = ""               # the cells the thesis ranks against each other (compare.py)

    def gain_set(self):
        if self.gains is None:
            return None
        if isinstance(self.gains, str):
            return gains_preset(self.gains)
        return Gains.of(*self.gains)

    @property
    def key(self) -> str:
        g = self.gains if isinstance(self.gains, (str, type(None))) else "kp%g-kd%g" % self.gains
        opts = ",".join(f"{k}={v}" for k, v in sorted(self.options.items()))
        return f"{self.controller}/{self.trajectory}/{g}/{opts}"


def th(eta=None, E_p=None, E_v=None, E_c=None, **extra):
    d = {"eta": eta, "E_p": E_p, "E_v": E_v, "E_c": E_c}
    d.update(extra)
    return d


@dataclass(frozen=True)
class Table:
    id: str
    title: str
    cells: list
    note: str = ""


TRAJ = ("rectangular", "circle", "composite")
SHORT = {"rectangular": "rect", "circle": "circ", "composite": "comp"}


def _t41():
    pub = {  # Table 4.1: eta = 0.01, alpha = 0.9, n_H = 6, w(0) = 0
        "nn-ff": [(0.0056, 1.9520), (0.0036, 0.5069), (0.1989, 68.4828)],
        "nn-fb": [(0.0157, 6.7260), (0.0036, 0.5022), (0.1279, 44.9980)],
        "ct": [(31.3614, 12.6291), (27.8037, 25.3965), (109.0905, 261.7838)],
        "ishiguro": [(0.5489, 21.0631), (0.0036, 0.4465), (3.2605, 169.1020)],
        "craig": [(0.5467, 2.7800), (0.0661, 1.0733), (0.5938, 7.1166)],
    }
    extra = {"ishiguro": [{"BR": None}, {"BR": 50}, {"BR": 60}],
             "craig": [{"gamma": 0.01}, {"gamma": 0.05}, {"gamma": 0.01}]}
    cells = []
    for scheme, vals in pub.items():
        for i, tr in enumerate(TRAJ):
            e = extra.get(scheme, [{}] * 3)[i]
            tune = {"ishiguro": "bound", "craig": "gamma"}.get(scheme)
            opts = {"eta": 0.01} if scheme.startswith("nn") or scheme == "ishiguro" else {}
            cells.append(Cell(f"{scheme} {SHORT[tr]}", scheme, tr, "ch4", opts, tune,
                              th(0.01 if opts else None, vals[i][0], vals[i][1], **e),
                              SHORT[tr]))
    return Table("table-4.1", "Tracking errors after convergence (eta = 0.01, alpha = 0.9, "
                 "n_H = 6, w(0) = 0); Ishiguro's BR and Craig's gamma optimized", cells)


def _t42():
    pub = {  # (input label, inputs, taps) -> per trajectory (FF E_p, FF E_v, FB E_p, FB E_v)
        ("x(t),x(t-1),x(t-2)", 3): [(0.0056, 1.9520, 0.0158, 6.7260), (0.0036, 0.5069, 0.0036, 0.5022),
                                    (0.1989, 68.483, 0.1279, 44.998)],
        ("x(t),x(t-1)", 2): [(0.0816, 3.8336, 0.0158, 6.6968), (0.0036, 0.5055, 0.0036, 0.5013),
                             (0.1990, 68.744, 0.1279, 45.012)],
        ("x(t)", 1): [(0.0818, 3.8807, 0.0158, 6.7033), (0.0036, 0.5129, 0.0036, 0.5034),
                      (0.1988, 68.664, 0.1278, 44.907)],
        ("x(t),xdot(t)", 0): [(0.0158, 6.7087, 0.0158, 6.7151), (0.0036, 0.5056, 0.0036, 0.5043),
                              (0.8125, 72.819, 0.1278, 44.961)],
    }
    cells = []
    for (label, taps), rows in pub.items():
        for i, tr in enumerate(TRAJ):
            for s, (ep, ev) in (("nn-ff", rows[i][0:2]), ("nn-fb", rows[i][2:4])):
                if taps:
                    opts = {"eta": 0.01, "taps": taps}
                else:
                    opts = {"eta": 0.01, "inputs": "qd_vel" if s == "nn-ff" else "q_vel"}
                cells.append(Cell(f"{s[3:].upper()} {label} {SHORT[tr]}", s, tr, "ch4", opts,
                                  None, th(0.01, ep, ev), SHORT[tr]))
    return Table("table-4.2", "Performances with different inputs and trajectories "
                 "(eta = 0.01, alpha = 0.9, n_H = 6, w(0) = 0)", cells)


def _inverse(tid, traj, etas):
    cells = [Cell(lbl, c, traj, "ch4", {}, "eta", th(eta, W, W, W), SHORT[traj])
             for (lbl, c), eta in zip([("Scheme A", "inv-a"), ("Scheme B", "inv-b"),
                                       ("Scheme C", "inv-c"), ("Ishiguro's", "ishiguro")], etas)]
    cells.append(Cell("Uncompensated", "ct", traj, "ch4", {}, None, th(None, W, W, W),
                      SHORT[traj]))
    return Table(tid, f"{traj.capitalize()} tracking errors during the second iteration, "
                 "inverse control (Jacobian approach; eta optimized)", cells)


def _fe(tid, gains, pub):
    cells = [Cell(f"Scheme {s[-1].upper()}", s, "circle", gains, {}, "eta", th(*v))
             for s, v in zip(("fe-a", "fe-b", "fe-c"), pub)]
    g = "K_D = 50, K_P = 625" if gains == "high" else "K_D = 10, K_P = 25"
    return Table(tid, f"Circular tracking errors during the second iteration, feedback-error "
                 f"approach ({g}; eta optimized)", cells)


def _t47():
    pub = {"high": [("v", (0.0002, 0.00028, 1.10915, 0.000055)),
                    ("v_pd", (0.000009, 0.00609, 1.80222, 0.00106)),
                    ("v_p", (0.000005, 0.061715, 7.8955, 0.012793))],
           "low": [("v", (0.0045, 0.006652, 0.083, 0.000974)),
                   ("v_pd", (0.0045, 0.013218, 10.6534, 0.003)),
                   ("v_p", (0.00001, 76.2080, 189.6862, 13.0064))]}
    cells = [Cell(f"{g} gains {sig}", "fe-b", "circle", g, {"signal": sig}, "eta", th(*v), g)
             for g, rows in pub.items() for sig, v in rows]
    return Table("table-4.7", "Scheme B (feedback-error) with the training signals v, v_PD, "
                 "v_P, circle, second iteration (eta optimized)", cells)


def _t47s():
    schemes = [("FF", "nn-ff"), ("FB", "nn-fb"), ("Ishiguro", "ishiguro"),
               ("Prefilter (A)", "inv-a"), ("Modified (B)", "inv-b"), ("RCT", "fe-a")]
    cells = [Cell(f"{lbl} {SHORT[tr]}", c, tr, "ch4", {}, "eta", th(None, W), SHORT[tr])
             for tr in ("circle", "composite") for lbl, c in schemes]
    return Table("table-4.7s", "Summary of the model-based schemes (the second Table 4.7): "
                 "E_p for circle and composite (eta optimized)", cells)


def _ch5(tid, traj, gains, pub, title):
    cells = []
    for (lbl, c), v in pub:
        tune = None if c == "pd" else "eta"
        cells.append(Cell(lbl, c, traj, gains, {}, tune, th(*v)))
    return Table(tid, title, cells)


def _t53():
    cells = [Cell(f"{lbl} {SHORT[tr]}", c, tr, "low", {}, "eta", th(eta, W, W, W), SHORT[tr])
             for tr, etas in (("circle", (0.01, 0.005)), ("composite", (0.015, 0.005)))
             for (lbl, c), eta in zip((("RCT I", "rct1"), ("RCT II", "rct2")), etas)]
    return Table("table-5.3", "Tracking errors during the second iteration (K_D = 10, "
                 "K_P = 25; eta optimized)", cells)


def _t55(tid, traj, etas):
    names = [("FEL", "fel1"), ("RCT I", "rct1"), ("RCT II", "rct2"), ("Prefilter I", "pre1"),
             ("Prefilter II", "pre2")]
    cells = [Cell(lbl, c, traj, "ch5", {}, "eta", th(eta, W, W, W))
             for (lbl, c), eta in zip(names, etas)]
    cells.append(Cell("PD", "pd", traj, "ch5", {}, None, th(None, W, W, W)))
    return Table(tid, f"{traj.capitalize()} tracking errors during the second iteration "
                 "(K_D = 200, K_P = 500; eta optimized)", cells)


def _t57():
    circ = [("RCT I", "rct1", 0.005), ("RCT II", "rct2", 0.005), ("FEL", "fel1", 0.001),
            ("Prefilter I", "pre1", 0.003), ("Prefilter II", "pre2", 0.001)]
    comp = [("RCT I", "rct1", 0.005), ("RCT II", "rct2", 0.005)]
    cells = [Cell(f"{lbl} circ", c, "circle", "ch5-low", {}, "eta", th(e, W, W, W), "circ")
             for lbl, c, e in circ]
    cells += [Cell(f"{lbl} comp", c, "composite", "ch5-low", {}, "eta", th(e, W, W, W), "comp")
              for lbl, c, e in comp]
    return Table("table-5.7", "Tracking errors during the second iteration (K_D = 20, "
                 "K_P = 50; eta optimized)", cells)


def printed_options(cell: Cell) -> dict:
    """The cell's options at the thesis's printed parameters (issue 17: no search): eta where
    the table prints it, Ishiguro's BR (no bound where the BR cell is blank: Table 4.1's
    rectangle), Craig's gamma (a per-sample increment, the controller's default units)."""
    opts = dict(cell.options)
    t = cell.thesis
    if isinstance(t.get("eta"), (int, float)):
        opts["eta"] = float(t["eta"])
    if cell.controller == "ishiguro" and "BR" in t:
        opts["bound"] = float(t["BR"]) if t["BR"] is not None else 0.0
    if cell.controller == "craig" and isinstance(t.get("gamma"), (int, float)):
        opts["gamma"] = float(t["gamma"])
    return opts


# The tables whose result cells the thesis prints (issue 17's "given tables"; Table 6.2 lives
# with the Cartesian reproductions).
GIVEN = ("table-4.1", "table-4.2", "table-4.5", "table-4.6", "table-4.7", "table-5.1",
         "table-5.2")


TABLES = {t.id: t for t in [
    _t41(), _t42(),
    _inverse("table-4.3", "circle", (0.006, 0.06, 0.05, 0.01)),
    _inverse("table-4.4", "composite", (0.005, 0.03, 0.01, 0.0008)),
    _fe("table-4.5", "high", [(0.0001, 0.00043, 0.82856, 0.000086),
                              (0.0002, 0.00028, 1.10915, 0.000055),
                              (0.00001, 0.00436, 0.63987, 0.000679)]),
    _fe("table-4.6", "low", [(0.0045, 0.006155, 0.82415, 0.00093),
                             (0.0045, 0.00665, 0.083, 0.00097),
                             (0.00001, 32.0186, 80.1902, 6.4688)]),
    _t47(), _t47s(),
    _ch5("table-5.1", "circle", "high",
         [(("RCT I", "rct1"), (0.0008, 0.000002, 0.00444, 0.0000001)),
          (("RCT II", "rct2"), (0.0002, 0.000003, 0.00343, 0.0000001)),
          (("FEL I", "fel1"), (0.0008, 0.023981, 1.790924, 0.00605)),
          (("FEL II", "fel2"), (0.000003, 0.02839, 1.75617, 0.00759)),
          (("PD", "pd"), (None, 23.0640, 2.228624, 7.798476))],
         "Circular tracking errors during the second iteration (eta optimized, alpha = 0.9, "
         "K_D = 50, K_P = 625)"),
    _ch5("table-5.2", "composite", "high",
         [(("RCT I", "rct1"), (0.0005, 0.011361, 112.8616)),
          (("RCT II", "rct2"), (0.0001, 0.018119, 100.6445)),
          (("FEL I", "fel1"), (0.0005, 2.006162, 173.321945)),
          (("FEL II", "fel2"), (0.000004, 1.963067, 168.1299)),
          (("PD", "pd"), (None, 98.639343, 115.47089))],
         "Composite tracking errors during the second iteration (eta optimized, alpha = 0.9, "
         "K_D = 50, K_P = 625)"),
    _t53(),
    _t55("table-5.5", "circle", (0.005, 0.000018, 0.00001, 0.01, 0.009)),
    _t55("table-5.6", "composite", (0.001, 0.000009, 0.00001, 0.01, 0.005)),
    _t57(),
]}


def thesis_figure(controller: str, trajectory: str, kp, kd) -> dict | None:
    """The thesis's published E_p for this scheme on this trajectory with these gains (the
    first table cell with a number and no options but eta), for the run verdict; None if the
    thesis has none."""
    import numpy as np

    for t in TABLES.values():
        for c in t.cells:
            ep = c.thesis.get("E_p")
            if c.controller != controller or c.trajectory != trajectory or \
                    not isinstance(ep, (int, float)) or set(c.options) - {"eta"}:
                continue
            g = c.gain_set()
            if g is None or not (np.allclose(g.kp, kp) and np.allclose(g.kd, kd)):
                continue
            which = "second iteration" if "second iteration" in t.title else "after convergence"
            return {"id": t.id, "label": c.label, "E_p": float(ep), "eta": c.thesis.get("eta"),
                    "which": which}
    return None
