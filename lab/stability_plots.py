"""Figures for docs/stability.md.

    python -m lab.stability_plots [--out docs/img]

Writes docs/img/stability_*.png. Deterministic (no randomness). The dense dimensionless map
uses the Jury-condition eta* (the tests check it equals the spectral-radius eta*).
"""
from __future__ import annotations

import argparse
import math
import os

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def fig_eta_vs_b(out, m=1.0, ke=8e4, lam=0.005):
    from firmware_py.stability.impedance import (ImpedanceLoop, REALISATIONS, taylor_bound,
                                                 thesis_simulation_expression)
    plt = _plt()
    bs = np.linspace(20.0, 1000.0, 197)
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    styles = {"continuous_impedance": "C0-", "sampled_impedance": "C3-", "sampled_force": "C2-"}
    for r in REALISATIONS:
        es = np.array([ImpedanceLoop(r, m, b, ke, lam).eta_star() for b in bs])
        es = np.where(es > 0, es, np.nan)
        ax.plot(bs, es, styles[r], lw=2, label=f"exact eta*: {r}")
    ax.plot(bs, [taylor_bound(m, b, lam) for b in bs], "k--", lw=1.5,
            label="Taylor bound b*lam/(b*lam+m) (8.32)")
    ax.plot(bs, [thesis_simulation_expression(b, ke, lam) for b in bs], "k:", lw=1.2,
            label="b/(ke*lam) quoted in 8.2.5 (not a bound)")
    ax.axvline(2 * m / lam, color="C3", lw=0.8, ls="-.")
    ax.text(2 * m / lam + 8, 0.05, "b = 2m/lam: sampled_impedance\ninner loop unstable for larger b",
            color="C3", fontsize=8)
    ax.plot([440, 600], [0.3, 0.2], "ko", ms=6, label="thesis 8.2.5 gains (eta=0.3, 0.2)")
    ax.set_xlabel("b (N s/m)")
    ax.set_ylabel("eta")
    ax.set_ylim(0, 1.8)
    ax.set_title(f"Stable eta interval (0, eta*) vs damping b; m={m:g}, ke={ke:g}, lam={lam:g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "stability_eta_vs_b.png"), dpi=110)
    plt.close(fig)


def fig_dimensionless(out):
    """eta*/Taylor against p = b lam/m for several a = ke lam/b, each realisation."""
    from firmware_py.stability.impedance import ImpedanceLoop, REALISATIONS
    plt = _plt()
    ps = np.geomspace(1e-3, 20.0, 120)
    aa = [0.01, 0.5, 1.0, 1.5, 1.9, 5.0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True)
    lam, b = 1.0, 1.0            # everything depends on p, a only
    for ax, r in zip(axes, REALISATIONS):
        for i, a in enumerate(aa):
            ratios = []
            for p in ps:
                es = ImpedanceLoop(r, b * lam / p, b, a * b / lam, lam).eta_star_jury()
                ratios.append(es / (p / (1 + p)) if es > 0 and math.isfinite(es) else np.nan)
            ax.semilogx(ps, ratios, color=f"C{i}", lw=1.8, label=f"a = ke*lam/b = {a:g}")
        ax.axhline(1.0, color="k", ls="--", lw=1)
        ax.set_title(r)
        ax.set_xlabel("p = b*lam/m")
        ax.grid(alpha=0.3, which="both")
        ax.set_ylim(0, 3)
    axes[0].set_ylabel("eta* / Taylor bound")
    axes[0].legend(fontsize=8)
    fig.suptitle("Exact eta* relative to the Taylor bound (1 = dashed); gaps: inner loop unstable")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "stability_dimensionless.png"), dpi=110)
    plt.close(fig)


def fig_rho_vs_eta(out):
    from firmware_py.stability.impedance import ImpedanceLoop, REALISATIONS, taylor_bound
    plt = _plt()
    etas = np.linspace(0.001, 1.2, 400)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2), sharey=True)
    for ax, (m, b, ke, lam) in zip(axes, [(1.0, 440.0, 8e4, 0.005), (2.0, 440.0, 8e4, 0.005)]):
        for i, r in enumerate(REALISATIONS):
            L = ImpedanceLoop(r, m, b, ke, lam)
            ax.plot(etas, [L.rho(e) for e in etas], color=f"C{[0, 3, 2][i]}", lw=2, label=r)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axvline(taylor_bound(m, b, lam), color="k", ls="--", lw=1, label="Taylor bound")
        ax.set_title(f"m={m:g}, b={b:g}, ke={ke:g}, lam={lam:g}")
        ax.set_xlabel("eta")
        ax.grid(alpha=0.3)
        ax.set_ylim(0.5, 1.5)
    axes[0].set_ylabel("spectral radius of the sampled loop")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "stability_rho_vs_eta.png"), dpi=110)
    plt.close(fig)


def fig_timedomain(out):
    from firmware_py.stability.impedance import simulate, taylor_bound
    plt = _plt()
    m, b, ke, lam, fd = 1.0, 440.0, 8e4, 0.005, 10.0
    n = 160
    t = np.arange(n + 1) * lam
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for eta, c in [(0.3, "C0"), (0.75, "C1"), (0.85, "C3")]:
        sim = simulate("continuous_impedance", m, b, ke, lam, eta, n, f_d=fd,
                       x0=fd / ke + 1e-4)
        axes[0].plot(t, sim["f_e"] - fd, c, lw=1.5, label=f"eta = {eta:g}")
    axes[0].set_title(f"continuous_impedance, m={m:g} b={b:g} ke={ke:g} lam={lam:g}\n"
                      f"Taylor bound {taylor_bound(m, b, lam):.4g}; exact eta* 0.794")
    axes[0].set_xlabel("t (s)")
    axes[0].set_ylabel("f_e - f_d (N)")
    axes[0].set_ylim(-20, 20)
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    for mm, c in [(1.0, "C3"), (2.0, "C0")]:
        sim = simulate("sampled_impedance", mm, b, ke, lam, 0.3, 60, f_d=fd, x0=fd / ke + 1e-4)
        axes[1].semilogy(np.arange(61) * lam, np.abs(sim["f_e"] - fd) + 1e-12, c, lw=1.5,
                         label=f"m = {mm:g} (b*lam/m = {b * lam / mm:g})")
    axes[1].set_title("sampled_impedance (as the executive runs it), eta = 0.3")
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel("|f_e - f_d| (N)")
    axes[1].grid(alpha=0.3, which="both")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "stability_timedomain.png"), dpi=110)
    plt.close(fig)


def fig_nonlinear(out, k=500.0, ke=5e4, fd=10.0):
    from firmware_py.stability.nonlinear import k_eff
    plt = _plt()
    keff = k_eff(k, ke)
    bif = fd / keff
    d = np.linspace(-0.03, 0.05, 400)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.plot(d[d < bif], np.full((d < bif).sum(), fd), "C0-", lw=2.5, label="f = f_d, stable")
    ax.plot(d[d >= bif], np.full((d >= bif).sum(), fd), "C0:", lw=2, label="f = f_d, unstable")
    pos = d > 0
    ax.plot(d[pos & (d >= bif)], keff * d[pos & (d >= bif)], "C3-", lw=2.5,
            label="f = k_eff dxe, stable")
    ax.plot(d[pos & (d < bif)], keff * d[pos & (d < bif)], "C3:", lw=2,
            label="f = k_eff dxe, saddle")
    ax.axvspan(d[0], -fd / k, color="0.85", label="no contact: dxe < -f_d/k")
    ax.axvline(bif, color="k", lw=0.8, ls="--")
    ax.text(bif + 0.001, 2, f"f_d/k_eff = {bif * 1000:.1f} mm", fontsize=8)
    ax.set_xlabel("dxe = x'_e - x_e (m)")
    ax.set_ylabel("equilibrium contact force (N)")
    ax.set_title(f"Nonlinear impedance (7.76): k={k:g}, ke={ke:g}, f_d={fd:g}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "stability_nonlinear.png"), dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m lab.stability_plots")
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.normpath(os.path.join(here, "..", "docs", "img"))
    ap.add_argument("--out", default=default, help="output directory (default docs/img)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    fig_eta_vs_b(args.out)
    fig_dimensionless(args.out)
    fig_rho_vs_eta(args.out)
    fig_timedomain(args.out)
    fig_nonlinear(args.out)
    for f in sorted(os.listdir(args.out)):
        if f.startswith("stability_"):
            print(os.path.join(args.out, f))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
