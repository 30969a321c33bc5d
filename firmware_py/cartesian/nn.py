"""The network of the Cartesian and force schemes: inputs the time-delayed reference X_r(t),
X_r(t-1), X_r(t-2) (frame coordinates), optionally the sensed force."""
from __future__ import annotations

import numpy as np

from firmware_py.errors import ConfigError, check_range
from firmware_py.nn.network import Network
from firmware_py.rt.ring import RingBuffer


class NNMixin:
    """A network whose inputs are the time-delayed reference X_r(t), X_r(t-1), X_r(t-2) (frame
    coordinates) and optionally the sensed force; output Phi added where the law says."""

    def _init_nn(self, n_out, eta, alpha, hidden, init, seed, taps=3, with_force=False,
                 force_scale=0.01):
        self.eta = check_range("eta", eta, 0.0, 10.0)
        self.alpha = check_range("alpha", alpha, 0.0, 1.0, hi_open=True)
        if int(hidden) != hidden or not 1 <= hidden <= 256:
            raise ConfigError("hidden", hidden, "an integer in [1, 256]")
        if init not in ("zero", "uniform"):
            raise ConfigError("init", init, "zero or uniform")
        self.taps = int(taps)
        self.with_force = bool(with_force)
        self.force_scale = float(force_scale)
        n_in = 3 * self.taps + (3 if with_force else 0)
        self.net = Network(n_in, int(hidden), n_out, init=init, seed=seed)
        self.init, self.seed = init, seed
        self._nx = np.zeros(n_in, np.float32)
        self._nphi = np.zeros(n_out, np.float32)
        self._nv = np.zeros(n_out, np.float32)
        self.phi = np.zeros(n_out)
        self._hist = RingBuffer(self.taps, 3)
        self.phi_min = np.full(n_out, np.inf)
        self.phi_max = np.full(n_out, -np.inf)
        self._nn_started = False

    def _reset_nn(self):
        self.net.reset()
        self._nn_started = False
        self.phi[:] = 0.0
        self.phi_min[:] = np.inf
        self.phi_max[:] = -np.inf

    def _nn_step(self, xr, v):
        """Train on ``v`` (the error for the previous output) then forward on the new inputs."""
        if not self._nn_started:
            self._hist.fill(xr)
        self._hist.push(xr)
        self._hist.history(self._nx[:3 * self.taps])
        if self.with_force:
            self._nx[3 * self.taps:] = self.Ff * self.force_scale
        self._nv[:] = v
        eta = self.eta if self._nn_started else 0.0
        self.net.update_forward(self._nv, eta, self.alpha, self._nx, self._nphi)
        self._nn_started = True
        self.phi[:] = self._nphi
        np.minimum(self.phi_min, self.phi, out=self.phi_min)
        np.maximum(self.phi_max, self.phi, out=self.phi_max)

    def _nn_diag(self, d):
        d.update(eta=self.eta, alpha=self.alpha, hidden=self.net.n_hidden, init=self.init,
                 weight_norm=float(self.net.weight_norm()),
                 phi_min=float(self.phi_min.min()) if self._nn_started else None,
                 phi_max=float(self.phi_max.max()) if self._nn_started else None)
        return d
