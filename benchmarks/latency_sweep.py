"""Second-cycle E_p (or the time of divergence) against the actuation latency d, offline.

Runs :func:`lab.latency.simulate_latency` (the lockstep simulation with the new torque acting
d s into the period) for each controller, trajectory, latency, learning-rate factor and
sync-offset setting, and prints one line per run (and a JSON list with ``--json``). Not a
speed benchmark: a map of where each scheme stops tracking (docs/schemes.md, "Actuation
latency"). One 2-cycle circle run takes ~2-4 s, a rectangular one twice that.

    python3 benchmarks/latency_sweep.py --controllers rct1,fel1 --trajectories circle
    python3 benchmarks/latency_sweep.py --controllers rct1 --eta-scale 0.25,0.5,1 --sync-offset 0
    python3 benchmarks/latency_sweep.py --controllers rct1 --sync-offset match
    python3 benchmarks/latency_sweep.py --linear
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time

from firmware_py import controllers as ctl
from lab.latency import simulate_latency

LATENCIES_MS = (0.0, 0.1, 0.25, 0.5, 0.75, 1.0)


def _floats(text):
    return [float(x) for x in text.split(",") if x]


def run_one(controller, trajectory, d, eta_scale=1.0, sync_offset=0.0, cycles=2):
    opts = {}
    spec = getattr(ctl.CONTROLLERS[controller][0], "spec", None)
    if spec is not None and eta_scale != 1.0:
        opts["eta"] = spec.eta * eta_scale
    t0 = time.perf_counter()
    r = simulate_latency(controller, trajectory, latency=d, cycles=cycles, options=opts,
                         sync_offset=sync_offset)
    cyc = r["cycles"]
    row = {"controller": controller, "trajectory": trajectory, "latency_ms": d * 1e3,
           "eta": opts.get("eta", getattr(spec, "eta", None)), "eta_scale": eta_scale,
           "sync_offset_ms": sync_offset * 1e3,
           "E_p": [c["E_p"] for c in cyc], "stopped_at_s": r.get("stopped_at_s"),
           "safe_stop": r.get("safe_stop"), "wall_s": round(time.perf_counter() - t0, 2)}
    last = cyc[-1]["E_p"] if len(cyc) == cycles else math.nan
    row["E_p_last"] = last
    return row


def loop_matrix(eta, d, m_inv, kp, kd, T=0.005, alpha=0.9, ntk=None, feedthrough=True,
                predict=0.0):
    """Linearised RCT I learning loop, one sample to the next (regulation, q_d = 0).

    State [q, qd, phi(k-1), dphi(k-1), tau(k-1), qd(k-1)] (3 joints each); plant qdd = D^-1 tau
    (D frozen, gravity/Coriolis/friction left out: slow next to the modes that matter); the
    network linearised as dphi(k) = eta K v(k) + alpha dphi(k-1) with K its output-space
    tangent kernel (K = I: only the output biases learn, what the saturated hidden layer leaves
    after the start transient; K = 2.5 I at w(0) = 0). ``predict``: the sync-offset prediction
    horizon. ``feedthrough=False`` drops K_D d(phi)/dt (5.10)."""
    import numpy as np

    n = 3
    eye, z = np.eye(n), np.zeros((n, n))
    K = eye if ntk is None else ntk

    def sel(i):
        return np.hstack([eye if j == i else z for j in range(6)])
    q, qd, phi_p, dl_p, tau_p, qd_p = (sel(i) for i in range(6))
    if predict:
        a = (qd - qd_p) / T
        q, qd = q + predict * qd + 0.5 * predict ** 2 * a, qd + predict * a
    v = -kp * q - kd * qd
    dl = eta * K @ v + alpha * dl_p
    phi = phi_p + dl
    tau = kp * (-q + phi) + kd * (-qd + (dl / T if feedthrough else 0.0))
    x = np.vstack([sel(0), sel(1)])
    for h, u in ((d, tau_p), (T - d, tau)):
        x = np.vstack([x[:n] + h * x[n:] + 0.5 * h * h * m_inv @ u, x[n:] + h * m_inv @ u])
    return np.vstack([x, phi, dl, tau, sel(1)])


def linear_report(latencies_ms, eta=0.0008, kp=625.0, kd=50.0) -> None:
    """Worst spectral radius of :func:`loop_matrix` along the circle (every 20th sample)."""
    import numpy as np

    from firmware_py import trajectories
    from firmware_py.model import RobotModel, nominal, true_robot

    tab = trajectories.make("circle", chapter=5).table(0.005)
    models = {"true": RobotModel(true_robot(10.0, 5.0, 8.0)), "nominal": RobotModel(nominal())}
    m_inv = {k: [np.linalg.inv(m.inertia(tab.q[i])) for i in range(0, tab.n, 20)]
             for k, m in models.items()}

    def rho(**kw):
        plant = kw.pop("plant", "true")
        return max(max(abs(np.linalg.eigvals(loop_matrix(m_inv=mi, kp=kp, kd=kd, **kw))))
                   for mi in m_inv[plant])
    print(f"linearised RCT I loop, eta {eta}, K_P {kp}, K_D {kd}: worst |lambda| on the circle")
    print("d ms   K=I    K=2.5I  nominal-D  no-feedthrough  eta/2   predicted  eta/2+pred")
    for d_ms in latencies_ms:
        d = d_ms * 1e-3
        row = (rho(eta=eta, d=d), rho(eta=eta, d=d, ntk=2.5 * np.eye(3)),
               rho(eta=eta, d=d, plant="nominal"), rho(eta=eta, d=d, feedthrough=False),
               rho(eta=eta / 2, d=d), rho(eta=eta, d=d, predict=d),
               rho(eta=eta / 2, d=d, predict=d))
        print(f"{d_ms:4.2f}  " + "  ".join(f"{r:7.4f}" for r in row), flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default="rct1,rct2,nn-fb,fel1,ct,tdc")
    p.add_argument("--trajectories", default="circle")
    p.add_argument("--latencies-ms", default=",".join(map(str, LATENCIES_MS)))
    p.add_argument("--eta-scale", default="1", help="factors on each scheme's eta")
    p.add_argument("--sync-offset", default="0",
                   help="prediction offsets in ms, or 'match' (offset = latency)")
    p.add_argument("--cycles", type=int, default=2)
    p.add_argument("--json", default=None, metavar="FILE", help="also write the rows here")
    p.add_argument("--linear", action="store_true",
                   help="only the linearised loop's spectral radius (loop_matrix) vs latency")
    a = p.parse_args(argv)
    if a.linear:
        linear_report(_floats(a.latencies_ms))
        return 0
    logging.disable(logging.ERROR)       # the safe stops are the data here, not news
    rows = []
    offsets = ["match"] if a.sync_offset == "match" else _floats(a.sync_offset)
    for c in a.controllers.split(","):
        for tr in a.trajectories.split(","):
            for s in _floats(a.eta_scale):
                for so in offsets:
                    for d_ms in _floats(a.latencies_ms):
                        d = d_ms * 1e-3
                        off = d if so == "match" else so * 1e-3
                        row = run_one(c, tr, d, s, off, a.cycles)
                        rows.append(row)
                        res = (f"E_p(c{a.cycles}) {row['E_p_last']:.3e}" if row["stopped_at_s"] is None
                               else f"diverged at t = {row['stopped_at_s']:.3f} s "
                                    f"({row['safe_stop'].split(':')[0]})")
                        print(f"{c:<6} {tr:<11} eta x{s:<5g} offset {off * 1e3:4.2f} ms  "
                              f"d {d_ms:4.2f} ms  {res}   [{row['wall_s']} s]", flush=True)
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump(rows, f, indent=1)
        import os

        os.replace(a.json + ".tmp", a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
