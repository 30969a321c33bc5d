"""Regenerate docs/results/baseline.md: every baseline controller on every trajectory.

    python docs/gen_baseline.py
"""
from __future__ import annotations

import os
import tempfile

from lab.simulate import simulate

CONTROLLERS = ["pd", "ct", "tdc", "craig"]
TRAJECTORIES = ["rectangular", "circle", "composite"]


def main():
    lines = ["# Baseline controllers (generated)", "",
             "Produced by `python docs/gen_baseline.py` (each cell is "
             "`nnctl simulate --controller C --trajectory X --cycles 3 --json`). True plant: 10 kg "
             "tip payload, friction 5 sgn(qdot) + 8 qdot; T = 5 ms; gains: K_P = 100, K_D = 20 "
             "(ch4) for ct/tdc/craig, K_P = 500, K_D = 200 (ch5) for pd. E_p in rad^2 per cycle "
             "(Ch. 4 schemes against q_f of (4.30), pd against q_d).", ""]
    for traj in TRAJECTORIES:
        lines += [f"## {traj}", "", "| controller | E_p cycle 1 | E_p cycle 2 | E_p cycle 3 | "
                  "E_v cycle 2 | E_c cycle 2 |", "|---|---|---|---|---|---|"]
        for c in CONTROLLERS:
            r = simulate(c, traj, cycles=3)
            e = r["cycles"]
            lines.append(f"| {c} | {e[0]['E_p']:.4g} | {e[1]['E_p']:.4g} | {e[2]['E_p']:.4g} | "
                         f"{e[1]['E_v']:.4g} | {e[1]['E_c']:.4g} |")
        r = simulate("ct", traj, cycles=2, uncertainty=False)
        lines.append(f"| ct, `--no-uncertainty` | {r['cycles'][0]['E_p']:.3g} | "
                     f"{r['cycles'][1]['E_p']:.3g} | | {r['cycles'][1]['E_v']:.3g} | "
                     f"{r['cycles'][1]['E_c']:.3g} |")
        lines.append("")
    path = os.path.join(os.path.dirname(__file__), "results", "baseline.md")
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path))
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines))
    os.replace(tmp, path)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
