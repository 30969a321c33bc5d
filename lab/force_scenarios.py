"""The thesis 8.2.6 force scenarios (``nnctl hil --scenario``) offline, and their figure.

:func:`simulate_scenario` runs the scenario's controller, through the same executive, on the
plant with the contact in every RK4 stage and memory drivers; :func:`figure` draws a run (HIL or
offline) like the thesis's Figs. 8.15/8.16.
"""
from __future__ import annotations

import numpy as np

from firmware_py.model import nominal
from hil.force_hil import ForceSetup, WristForceSensor, score_run


def simulate_scenario(scenario: str, *, T: float = 0.005, eta: float | None = None,
                      noise_pct: float | None = None, seed: int = 0, noise_abs: float = 0.05,
                      uncertainty: bool = True, conditions: str = "firmware",
                      coulomb: float = 5.0, keep_log: bool = False,
                      ft_lowpass_hz: float | None = None) -> dict:
    """The scenario offline: plant (contact in every RK4 stage) + memory drivers + the same
    executive and controller; the F/T model samples the true force with the relative noise.
    ``conditions``: the world (hil.scenarios.CONDITIONS); ``coulomb``: the plant's Coulomb
    friction per joint, N m (the emulator's 5; 0 to see what the friction does); ``keep_log``:
    add ``_log`` = {"t", "f"} (s from the first cycle, measured normal force, N);
    ``ft_lowpass_hz``: a first-order low-pass in the sensor (a JR3 receiver's filtered output,
    e.g. 125, 31.25, 7.8 Hz), discretised at T, before the controller reads it (offline only:
    the emulator has none)."""
    from firmware_py.errors import check_positive
    from drivers.base import Hardware
    from drivers.memory import MemoryAmplifier, MemoryEncoder, MemoryForceSensor
    from firmware_py.executive import Executive
    from firmware_py.model import true_robot
    from hil.force_sensor_model import ForceSensorModel
    from hil.plant import Plant
    from lab.force_simulation import ContactClock

    setup = ForceSetup(scenario, T=T, eta=eta, noise_pct=noise_pct, conditions=conditions)
    params = true_robot(coulomb=coulomb) if uncertainty else nominal()
    plant = Plant(params, T, q0=setup.q0, qd0=setup.qd0, contact=setup.env)
    enc = MemoryEncoder(plant)
    fs = MemoryForceSensor()
    model = ForceSensorModel(setup.noise_pct, 0.0, seed=seed)
    rng = np.random.default_rng([seed, 7])
    alpha = (None if ft_lowpass_hz is None else
             1.0 - np.exp(-2.0 * np.pi * check_positive("ft_lowpass_hz", ft_lowpass_hz) * T))
    held = np.zeros_like(fs.source)

    class _Clock(ContactClock):
        def sample(self):
            super().sample()
            if noise_abs:
                self.source[0:3] += rng.normal(0.0, noise_abs, 3)
            if alpha is not None:
                held[:] += alpha * (self.source - held)
                self.source[:] = held

    clock = _Clock(plant, model, fs.source)
    clock.sample()
    qbuf, qdbuf = plant.q, plant.qd      # the encoder reads the plant's state exactly
    sensor = WristForceSensor(fs, qbuf, qdbuf, setup.table.frame, clock.now, model=setup.model,
                              estimator=setup.make_estimator(), capacity=setup.n_steps + 8,
                              sensor_frame=False)
    setup.sensor = sensor
    ex = Executive(setup.controller, Hardware(enc, MemoryAmplifier(plant), sensor), setup.table,
                   clock)
    ex.run(setup.n_steps)
    hidden = {"ke_n_per_m": setup.scenario.ke, **setup.env.describe()}
    hidden = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in hidden.items()}
    hidden["ft_noise_pct"] = setup.noise_pct
    t, f, x = sensor.cycles()
    out = score_run(setup, t, f, x, sensor.estimator, hidden=hidden,
                    stopped_reason=ex.stopped_reason)
    if keep_log:
        out["_log"] = {"t": t.copy(), "f": f.copy()}
    return out


def figure(setup: ForceSetup, r: dict, path: str) -> None:
    """Force (top) and x tracking (bottom) against time, like the thesis's Figs. 8.15/8.16."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lab.plots import _atomic_savefig, num, zoom_inset

    s, sc = setup.sensor, setup.scenario
    t, f_log, x_log = s.cycles()
    fig, ax = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    ax[0].plot(t, -f_log, lw=1.2, label="f_z measured")
    ax[0].axhline(-sc.fd, color="k", ls="--", lw=0.9, zorder=3, label=f"f_d = {num(-sc.fd)} N")
    for b in (0.8, 1.2):
        ax[0].axhline(-sc.fd * b, color="grey", ls=":", lw=0.8)
    ax[0].set_ylabel("force on the robot, z (N)")
    ax[0].legend(fontsize=8, loc="upper right")
    f = r["force"]
    ax[0].set_title(f"{sc.title}: eta = {num(setup.eta)}, overshoot {num(f['overshoot_pct'], 2)} "
                    f"%, settling {num(f['settling_s'])} s, motion +-"
                    f"{num(f['motion_max_dev_pct'], 2)} %"
                    if f["overshoot_pct"] is not None else sc.title, fontsize=9)
    c0 = f.get("contact_s")
    if c0 is not None:           # the contact transient, squeezed on the full axis: zoomed
        zoom_inset(ax[0], [(t, -f_log, {"lw": 1.0}),
                           (t, -sc.fd, {"color": "k", "ls": "--", "lw": 0.8})],
                   max(0.0, c0 - 0.1), 2.0)
    ax[1].plot(t, -(f_log - sc.fd), lw=1.0, color="C3", label="f_z - f_d")
    ax[1].axhline(0.0, color="k", lw=0.6)
    ax[1].set_ylabel("force error (N)")
    ax[1].legend(fontsize=8)
    k = np.minimum(np.rint(t / setup.T).astype(np.int64), setup.table.n - 1)
    ax[2].plot(t, x_log[:, 0] * 1e3, lw=1.4, label="x")
    ax[2].plot(t, setup.table.x[k, 0] * 1e3, "k--", lw=0.9, zorder=3, label="x_d (dashed)")
    ax[2].set_ylabel("x (mm)")
    ax[2].legend(fontsize=8)
    ax[3].plot(t, x_log[:, 2] * 1e3, lw=1.0, label="z tip")
    ax[3].axhline(setup.ze_hat * 1e3, color="r", ls=":", lw=0.8, label="z'_e told")
    ax[3].set_ylabel("z (mm)")
    ax[3].set_xlabel("t (s)")
    ax[3].legend(fontsize=8)
    for a in ax:                 # the phases: approach, move, hold
        for tb in (sc.approach_s, sc.approach_s + sc.move_s):
            a.axvline(tb, color="0.6", lw=0.7, ls=":", zorder=0)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)
