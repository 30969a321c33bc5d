"""Figures like the thesis's: joint errors over time and tip path against the desired one."""
from __future__ import annotations

import numpy as np


def _atomic_savefig(fig, path, field: str = "plot"):
    """A PNG written atomically (firmware_py.files: O_EXCL temp, fsync, rename); a path that
    cannot be written is ConfigError(field)."""
    from firmware_py import files

    with files.atomic_writer(path, field, what="PNG file") as f:
        fig.savefig(f, dpi=110, format="png")


def tracking_figure(log, path, title=""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, q, q_ref, q_d, model = log["t"], log["q"], log["q_ref"], log["q_d"], log["model"]
    x = np.array([model.fk(v) for v in q])
    xd = np.array([model.fk(v) for v in q_d])
    fig = plt.figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1)
    for j in range(q.shape[1]):
        ax.plot(t, q_ref[:, j] - q[:, j], label=f"joint {j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("q_ref - q (rad)")
    ax.set_title("joint position errors")
    ax.legend()
    ax.grid(True, alpha=0.3)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.plot(*xd.T, "k--", label="desired")
    ax3.plot(*x.T, "r", label="actual")
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title("tip path")
    ax3.legend()
    fig.suptitle(title)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
