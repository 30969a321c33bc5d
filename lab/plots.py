"""Figures like the thesis's: joint errors over time and tip path against the desired one."""
from __future__ import annotations

import numpy as np


def _atomic_savefig(fig, path, field: str = "plot"):
    """A PNG written atomically (firmware_py.files: O_EXCL temp, fsync, rename); a path that
    cannot be written is ConfigError(field)."""
    from firmware_py import files

    with files.atomic_writer(path, field, what="PNG file") as f:
        fig.savefig(f, dpi=110, format="png")


def num(v, digits: int = 3) -> str:
    """A number for a title: ``digits`` significant digits, never a float's raw repr
    (1.6300000000000001 -> 1.63); None / non-finite as '-'."""
    if v is None:
        return "-"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not np.isfinite(f):
        return "-"
    return f"{f:.{digits}g}"


def mark_cycles(ax, t, cycle_s) -> None:
    """Thin vertical lines at every trajectory cycle boundary inside ``t``'s span."""
    if not cycle_s or len(t) == 0:
        return
    k = 1
    while k * cycle_s < t[-1] - 1e-9:
        ax.axvline(k * cycle_s, color="0.6", lw=0.7, ls=":", zorder=0)
        k += 1


def tracking_figure(log, path, title="", cycle_s=None):
    """Joint positions (desired dashed over actual), the errors on their own axis, cycle
    boundaries marked, and the tip path against the desired one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, q, q_ref, q_d, model = log["t"], log["q"], log["q_ref"], log["q_d"], log["model"]
    x = np.array([model.fk(v) for v in q])
    xd = np.array([model.fk(v) for v in q_d])
    fig = plt.figure(figsize=(12, 5.5))
    nj = q.shape[1]
    ax = fig.add_subplot(2, 2, 1)
    for j in range(nj):
        ax.plot(t, q[:, j], color=f"C{j}", lw=1.4, label=f"q_{j + 1}")
        ax.plot(t, q_ref[:, j], color="k", lw=0.9, ls="--", zorder=3,
                label="reference (dashed)" if j == 0 else None)
    mark_cycles(ax, t, cycle_s)
    ax.set_ylabel("q (rad)")
    ax.set_title("joint positions: reference dashed over actual", fontsize=9)
    ax.legend(fontsize=7, ncol=4)
    ax.grid(True, alpha=0.3)
    ae = fig.add_subplot(2, 2, 3, sharex=ax)
    for j in range(nj):
        ae.plot(t, q_ref[:, j] - q[:, j], color=f"C{j}", lw=1.0, label=f"joint {j + 1}")
    mark_cycles(ae, t, cycle_s)
    ae.set_xlabel("t (s)" + ("; dotted: cycle boundaries" if cycle_s else ""))
    ae.set_ylabel("q_ref - q (rad)")
    worst = float(np.max(np.abs(q_ref - q))) if len(t) else float("nan")
    ae.set_title(f"joint position errors (max |e| {num(worst)} rad)", fontsize=9)
    ae.legend(fontsize=7)
    ae.grid(True, alpha=0.3)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.plot(*x.T, "r", lw=1.4, label="actual")
    ax3.plot(*xd.T, "k--", lw=1.0, label="desired", zorder=3)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("tip path")
    ax3.legend()
    fig.suptitle(title)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def zoom_inset(ax, series, t0: float, width: float, *, loc=(0.55, 0.08, 0.42, 0.45)):
    """An inset on ``ax`` showing ``series`` [(t, y, style kwargs)] over [t0, t0 + width] (e.g.
    a contact transient), with the zoomed region outlined on the main axis. ``y`` may be a
    scalar (a constant reference)."""
    ins, lo, hi = None, np.inf, -np.inf
    for t, y, kw in series:
        t = np.asarray(t, float)
        y = np.broadcast_to(np.asarray(y, float), t.shape)
        win = (t >= t0) & (t <= t0 + width)
        if win.sum() < 2:
            continue
        if ins is None:
            ins = ax.inset_axes(list(loc))
        ins.plot(t[win], y[win], **kw)
        lo, hi = min(lo, float(np.min(y[win]))), max(hi, float(np.max(y[win])))
    if ins is None:
        return None
    pad = 0.05 * (hi - lo or 1.0)
    ins.set_xlim(t0, t0 + width)
    ins.set_ylim(lo - pad, hi + pad)
    ins.tick_params(labelsize=6)
    ins.set_title(f"zoom: {num(t0)}-{num(t0 + width)} s", fontsize=7)
    ax.indicate_inset_zoom(ins, edgecolor="0.4")
    return ins
