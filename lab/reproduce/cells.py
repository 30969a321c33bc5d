"""One table cell run in one world: the thesis's printed parameters, the world of
:mod:`.conditions`, the executive on the plant (:func:`lab.simulate.simulate`)."""
from __future__ import annotations

import math

from firmware_py.controllers import CONTROLLERS
from lab.reproduce.conditions import FIRMWARE
from lab.reproduce.tables import TABLES, Cell, printed_options
from lab.simulate import simulate


def sim_kwargs(cell: Cell, conditions=FIRMWARE) -> dict:
    """What :func:`simulate` needs to run ``cell`` in ``conditions``' world (controller name
    and options: :func:`cell_options`)."""
    controller = conditions.rename.get(cell.controller, cell.controller)
    chapter = CONTROLLERS[controller][1]
    gains = conditions.gains.get(cell_table(cell), cell.gains)
    g = Cell(cell.label, controller, cell.trajectory, gains).gain_set()
    return {"controller": controller, "gains": g, "payload_model": conditions.payload_model,
            "trajectory_obj": conditions.trajectory(cell.trajectory, chapter)}


def cell_table(cell: Cell) -> str | None:
    for tid, t in TABLES.items():
        if any(c == cell for c in t.cells):
            return tid
    return None


def cell_options(cell: Cell, conditions=FIRMWARE, value=None) -> dict:
    """The thesis's printed parameters (tables.printed_options), a hypothesis's scheme
    overrides, and the searched value where one is given."""
    opts = printed_options(cell)
    controller = conditions.rename.get(cell.controller, cell.controller)
    opts.update(conditions.scheme.get(controller, {}))
    opts.update(conditions.scheme.get(f"{controller}@{cell.trajectory}", {}))
    if cell.tune and value is not None:
        opts[cell.tune] = value
    return opts


def run_cell(cell: Cell, value=None, cycles: int = 2, conditions=FIRMWARE) -> dict:
    """Second-cycle errors of one cell at the printed parameters (``value``: the searched one)."""
    kw = sim_kwargs(cell, conditions)
    opts = cell_options(cell, conditions, value)
    r = simulate(kw.pop("controller"), cell.trajectory, cycles=cycles, options=opts, **kw)
    cyc = r["cycles"]
    second = cyc[1] if len(cyc) > 1 else {"E_p": math.inf, "E_v": math.inf, "E_c": math.inf}
    diag = r.get("diagnostics", {})
    row = {"scheme": cell.label, "controller": r["controller"], "trajectory": cell.trajectory,
           "gains": r["gains"], "eta": diag.get("eta"),
           "E_p": second["E_p"], "E_v": second["E_v"], "E_c": second["E_c"],
           "E_p_cycle1": cyc[0]["E_p"] if cyc else math.inf}
    for k in ("bound", "gamma"):
        if k in opts:
            row[k] = opts[k]
    if "phi_min" in diag:
        row["phi_min"], row["phi_max"] = diag["phi_min"], diag["phi_max"]
    if "safe_stop" in r:
        row["safe_stop"] = r["safe_stop"]
    return row


def sampled_loop(cell: Cell, conditions=FIRMWARE) -> tuple:
    """(max K_D T lambda_max(D^-1 M) along the cell's path, sample index, loop): the sampled
    velocity loop must stay below 2 (issue 17). "pd": M = I (K_D T / lambda_min(D), the Ch. 5
    schemes); "ct": M = D^ (computed torque multiplies K_D by the nominal inertia)."""
    from firmware_py import trajectories
    from firmware_py.model import nominal, true_robot

    kw = sim_kwargs(cell, conditions)
    chapter = CONTROLLERS[kw["controller"]][1]
    table = kw["trajectory_obj"].table(0.005)
    gains = kw["gains"]
    if gains is None:
        from firmware_py.system.setup import default_gains
        from firmware_py.controllers import gains_preset

        gains = gains_preset(default_gains(chapter))
    plant = true_robot(payload_model=conditions.payload_model)
    loop = "pd" if chapter == 5 else "ct"
    r, k = trajectories.sampled_loop_ratio(table, gains.kd, plant,
                                           None if loop == "pd" else nominal())
    return r, k, loop
