"""The emulator's mechanical side: the true plant stepped under the drives' torques.

:class:`Mechanics` owns the plant (:class:`hil.plant.Plant`, RK4, payload, friction, contact),
the torque each drive's power stage produces, the holding brakes (a joint whose drive does not
apply torque is held: q fixed, qd = 0), the wrench at the F/T sensor and the record of true
states. It knows nothing of CAN: the emulator tells it the torques and when to step.

An arm from a URDF (``true_arm=(P, F)``: the packed true arm and its friction table, see
:func:`hil.plant_n.true_arm`) runs :class:`hil.plant_n.PlantN` instead, n joints; the F/T
sensor, the tool and the contact environment are the 3-link arm's only (refused before here).
"""
from __future__ import annotations

import numpy as np

from firmware_py.model.kinematics import sensor_rotation
from hil.imperfections import add_tool_wrench
from hil.plant import Plant


class Mechanics:
    def __init__(self, params, period: float, q0, qd0, *, contact=None, imperfections,
                 truth_capacity: int, ft_noise_pct: float = 0.0, noise_seed=None,
                 true_arm=None):
        self.params = params
        self.true_arm = true_arm
        self.n = 3 if true_arm is None else int(true_arm[0][0])
        if true_arm is not None and (contact is not None or imperfections.tool_mass > 0.0):
            raise ValueError("contact and tool: 3-link arm only")
        self.period = period
        self.q0 = np.array(q0, float)
        self.qd0 = np.array(qd0, float)
        self.contact = contact
        self.imp = imperfections
        self.truth_capacity = truth_capacity
        self.ft_noise_pct = float(ft_noise_pct)
        self._noise_seed = noise_seed
        self._noise_rng = np.random.default_rng(noise_seed)
        self._nrel = np.zeros(3)
        self._R = np.zeros((3, 3))
        self.reset()

    def _plant(self):
        if self.true_arm is not None:
            from hil.plant_n import PlantN

            P, F = self.true_arm
            return PlantN(P, F, self.period, q0=self.q0, qd0=self.qd0)
        kwargs = {"q0": self.q0, "qd0": self.qd0}
        if self.contact is not None:
            kwargs["contact"] = self.contact
        return Plant(self.params, self.period, **kwargs)

    def warmup(self) -> None:
        """Compile (or load) the plant kernels before serving."""
        p = self._plant()
        p.advance()
        p.advance(0.37 * self.period)

    def reset(self) -> None:
        """Power-cycle: plant at its initial state, no torque, brakes released, no record."""
        self.plant = self._plant()
        j = self.n
        self.tau = np.zeros(j)               # torque acting on the plant, N m
        self.braked = np.zeros(j, dtype=bool)
        self.q_hold = np.zeros(j)
        n = self.truth_capacity
        self.truth_t = np.zeros(n)
        self.truth_q = np.zeros((n, j))
        self.truth_qd = np.zeros((n, j))
        self.truth_tau = np.zeros((n, j))
        self.truth_f = np.zeros((n, 3)) if self.contact is not None else None
        self.truth_n = 0
        self.wrench = np.zeros(6)
        if self.imp.tool_mass > 0.0:     # a tool weighs on the sensor before the first SYNC too
            self.update_wrench()

    def restart_noise(self) -> None:
        """The run's F/T noise from draw 0, however many SYNCs the set-up took."""
        self._noise_rng = np.random.default_rng(self._noise_seed)

    # ------------------------------------------------------------------------ torque, brakes
    def set_torque(self, j: int, tau: float) -> None:
        """Joint j's drive applies ``tau`` (N m): its brake opens."""
        self.tau[j] = tau
        self.braked[j] = False

    def hold(self, j: int, started: bool) -> None:
        """Joint j's drive applies no torque: once the run has started its brake holds it."""
        self.tau[j] = 0.0
        if started and not self.braked[j]:
            self.braked[j] = True
            self.q_hold[j] = self.plant.q[j]

    def step(self, h: float) -> None:
        p = self.plant
        if self.braked.all():
            p.t += h
            p.qd[:] = 0.0
            return
        p.command(self.tau)
        p.advance(h)
        if self.braked.any():
            for j in range(self.n):
                if self.braked[j]:
                    p.q[j] = self.q_hold[j]
                    p.qd[j] = 0.0

    def advance(self, dt: float) -> None:
        """Integrate ``dt`` seconds in steps of at most one period."""
        while dt > 1e-9:
            h = dt if dt < self.period else self.period
            self.step(h)
            dt -= h

    # ------------------------------------------------------------------------ sensor, record
    def update_wrench(self) -> None:
        """The wrench at the sensor now (sensor frame): contact force (+ relative noise) and the
        tool's weight; the sensor adds its bias and white noise when it samples."""
        w = self.wrench
        if self.contact is not None:
            R = sensor_rotation(self.plant.q, self._R)
            np.dot(R.T, self.plant.f_contact, out=w[0:3])
            if self.ft_noise_pct > 0.0:
                n = self._nrel
                self._noise_rng.random(out=n)
                n *= 2.0 * self.ft_noise_pct
                n += 1.0 - self.ft_noise_pct
                w[0:3] *= n
            w[3:6] = 0.0          # the contact acts at the sensor origin (the tool tip)
        if self.imp.tool_mass > 0.0:     # a tool on the sensor: its weight, in the sensor frame
            if self.contact is None:
                w[0:3] = 0.0
            w[3:6] = 0.0
            add_tool_wrench(self.plant.q, self.imp.tool_mass, self.imp.tool_cog,
                            self.params.g, w)

    def record(self) -> None:
        k = self.truth_n
        if k < self.truth_capacity:
            p = self.plant
            self.truth_t[k] = p.t
            self.truth_q[k] = p.q
            self.truth_qd[k] = p.qd
            self.truth_tau[k] = self.tau
            if self.truth_f is not None:
                self.truth_f[k] = p.f_contact
            self.truth_n = k + 1

    def truth(self) -> dict:
        n = self.truth_n
        out = {"t": self.truth_t[:n].copy(), "q": self.truth_q[:n].copy(),
               "qd": self.truth_qd[:n].copy(), "tau": self.truth_tau[:n].copy()}
        if self.truth_f is not None:
            out["f_contact"] = self.truth_f[:n].copy()
        return out

    def contact_truth(self) -> dict | None:
        """The hidden environment (for scoring an identification; the master never sees it)."""
        env = self.contact
        if env is None:
            return None
        d = env.describe()
        d = {k: (v.tolist() if isinstance(v, np.ndarray) else
                 float(v) if isinstance(v, np.floating) else v) for k, v in d.items()}
        d["ke_n_per_m"] = env.ke(self.plant.t)
        d["ft_noise_pct"] = self.ft_noise_pct
        d["max_fe"] = float(np.max(np.linalg.norm(self.truth_f[:self.truth_n], axis=1))) \
            if self.truth_f is not None and self.truth_n else 0.0
        return d
