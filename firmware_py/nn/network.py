"""Two-layer neural network of the thesis (4.5.2, Fig. 4.7), firmware style.

Immutable shape (:class:`NetworkModel`), separately allocated mutable :class:`NetworkState`
(weights, momentum, recurrent memory) and workspace (last input, activations, scratch). All
arrays are allocated once at construction; ``forward``/``update``/``forward_update`` write into
them and into caller buffers and allocate nothing (one compiled call each).

* linear input buffer, sigmoid hidden layer f(s) = 1/(1+e^-s) (4.19), linear outputs (4.29),
  a bias on every hidden and output unit (4.20); w_T = (n_I+1) n_H + (n_H+1) n weights.
* update (4.23-4.27): dw(t) = eta * dPhi^T/dw * v + alpha * dw(t-1), w += dw(t). ``v`` is the
  training signal (it plays the role of -dJ/dPhi, J = v^T v / 2 in 4.21).
* ``recurrent=True``: diagonal recurrent network (2.2.2, Fig. 2.3b): each hidden unit feeds its
  own previous output back through w_j^D; trained by dynamic back-propagation (2.3.2.2).
* ``init="zero"`` (thesis default, w(0) = 0: all hidden units stay identical forever, see SPEC
  section 2) or ``init="uniform"`` (uniform in [-scale, scale], scale 0.5, numpy Generator seeded).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError, check_choice, check_positive
from firmware_py.nn import kernels as K

_F32 = np.float32


@dataclass(frozen=True)
class NetworkModel:
    """Immutable shape and initialisation of a network."""

    n_in: int
    n_hidden: int
    n_out: int
    recurrent: bool = False
    init: str = "zero"
    seed: int | None = None
    scale: float = 0.5

    def __post_init__(self):
        for name in ("n_in", "n_hidden", "n_out"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < 1:
                raise ConfigError(name, val, "an integer >= 1")
        check_choice("init", self.init, {"zero", "uniform"})
        if self.init == "uniform":
            if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
                raise ConfigError("seed", self.seed, "an integer >= 0 (required by init='uniform')")
            check_positive("scale", self.scale)

    @property
    def n_weights(self) -> int:
        """Trainable parameters: (n_I+1) n_H + (n_H+1) n (4.5.2), plus n_H self-weights if recurrent."""
        n = (self.n_in + 1) * self.n_hidden + (self.n_hidden + 1) * self.n_out
        return n + (self.n_hidden if self.recurrent else 0)

    @property
    def n_neurons(self) -> int:
        """n_T = n_H + n (4.5.2)."""
        return self.n_hidden + self.n_out


def _split(flat: np.ndarray, m: NetworkModel) -> dict:
    """Named views into one flat parameter vector (order W1, b1, W2, b2[, Wd]): one buffer makes
    the norm, the finiteness check and the seeded initialisation single passes."""
    ni, nh, no = m.n_in, m.n_hidden, m.n_out
    out, o = {}, 0
    for name, shape in (("W1", (ni, nh)), ("b1", (nh,)), ("W2", (nh, no)), ("b2", (no,))) + (
        (("Wd", (nh,)),) if m.recurrent else ()
    ):
        size = int(np.prod(shape))
        out[name] = flat[o:o + size].reshape(shape)
        o += size
    assert o == flat.size
    return out


class NetworkState:
    """Mutable state: parameters ``theta`` (views W1, b1, W2, b2, Wd), momentum ``dtheta`` (views
    dW1, ...), and for the recurrent net its memory h = y(t-1) and sensitivities P, Q, R."""

    def __init__(self, m: NetworkModel):
        self.theta = np.zeros(m.n_weights, _F32)
        self.dtheta = np.zeros(m.n_weights, _F32)
        for k, a in _split(self.theta, m).items():
            setattr(self, k, a)
        for k, a in _split(self.dtheta, m).items():
            setattr(self, "d" + k, a)
        if not m.recurrent:
            self.Wd = self.dWd = None
        nh = m.n_hidden if m.recurrent else 0
        self.h = np.zeros(nh, _F32)               # y_j(t-1)
        self.P = np.zeros(nh, _F32)               # dy_j/dw_j^D
        self.Q = np.zeros((m.n_in if nh else 0, nh), _F32)  # dy_j/dw_ij
        self.R = np.zeros(nh, _F32)               # dy_j/db_j


class NetworkWorkspace:
    """Per-step buffers: last input ``x`` and activations ``y`` (what ``update`` differentiates),
    last output ``phi``, and scratch ``vw`` (training signal in float32) and ``delta`` (n_H)."""

    def __init__(self, m: NetworkModel):
        self.x = np.zeros(m.n_in, _F32)
        self.y = np.zeros(m.n_hidden, _F32)
        self.phi = np.zeros(m.n_out, _F32)
        self.vw = np.zeros(m.n_out, _F32)
        self.delta = np.zeros(m.n_hidden, _F32)


class Network:
    """Two-layer (optionally diagonal recurrent) network with on-line back-propagation.

    ``use_jit=False`` runs the pure-Python ``.py_func`` kernels (reference and benchmarks).
    Arguments are not validated per step beyond lengths (checked inside the kernels); check eta
    and alpha once at configuration time.
    """

    def __init__(self, n_in: int, n_hidden: int = 6, n_out: int = 3, *, recurrent: bool = False,
                 init: str = "zero", seed: int | None = None, scale: float = 0.5,
                 use_jit: bool = True):
        self.model = NetworkModel(n_in, n_hidden, n_out, bool(recurrent), init, seed, float(scale))
        self.state = NetworkState(self.model)
        self.ws = NetworkWorkspace(self.model)
        self.use_jit = bool(use_jit)
        self._primed = False  # a forward pass has run since reset/set_state: update() has activations
        self._bind()
        self.reset()

    # -- construction helpers -------------------------------------------------------------------
    def _bind(self):
        """Pre-build the argument tuples of every kernel call: a step is then one call with no
        Python-level allocation (only the transient argument tuple of the call itself)."""
        s, w = self.state, self.ws
        pick = (lambda f: f) if self.use_jit else (lambda f: f.py_func)
        if self.model.recurrent:
            self._fwd = pick(K.drnn_forward)
            self._upd = pick(K.drnn_update)
            self._fwd_args = (s.W1, s.b1, s.Wd, s.W2, s.b2, s.h, s.P, s.Q, s.R, w.x, w.y, w.phi)
            self._upd_args = (s.W1, s.b1, s.Wd, s.W2, s.b2, s.dW1, s.db1, s.dWd, s.dW2, s.db2,
                              w.y, s.P, s.Q, s.R, w.vw, w.delta)
            self._fused_args = (s.W1, s.b1, s.Wd, s.W2, s.b2, s.dW1, s.db1, s.dWd, s.dW2, s.db2,
                                s.h, s.P, s.Q, s.R, w.x, w.y, w.phi, w.vw, w.delta)
            fu, uf = K.drnn_forward_update, K.drnn_update_forward
        else:
            self._fwd = pick(K.ff_forward)
            self._upd = pick(K.ff_update)
            self._fwd_args = (s.W1, s.b1, s.W2, s.b2, w.x, w.y, w.phi)
            self._upd_args = (s.W1, s.b1, s.W2, s.b2, s.dW1, s.db1, s.dW2, s.db2, w.x, w.y,
                              w.vw, w.delta)
            self._fused_args = (s.W1, s.b1, s.W2, s.b2, s.dW1, s.db1, s.dW2, s.db2,
                                w.x, w.y, w.phi, w.vw, w.delta)
            fu, uf = K.ff_forward_update, K.ff_update_forward
        if self.use_jit:
            self._fu, self._uf = fu, uf
        else:
            fwd, upd, fa, ua = self._fwd, self._upd, self._fwd_args, self._upd_args

            def ref_fu(x, v, eta, alpha, *rest):
                out = rest[-1]
                fwd(x, *fa, out)
                upd(v, eta, alpha, *ua)

            def ref_uf(v, eta, alpha, x, *rest):
                out = rest[-1]
                upd(v, eta, alpha, *ua)
                fwd(x, *fa, out)

            self._fu, self._uf = ref_fu, ref_uf
        self._vjp = pick(K.input_vjp)
        self._jac = pick(K.input_jacobian)

    # -- shape ------------------------------------------------------------------------------------
    n_in = property(lambda self: self.model.n_in)
    n_hidden = property(lambda self: self.model.n_hidden)
    n_out = property(lambda self: self.model.n_out)
    recurrent = property(lambda self: self.model.recurrent)

    # -- per-step operations (allocation-free) ---------------------------------------------------
    def forward(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out <- Phi(x) (4.20); keeps x and the activations for ``update``. For the recurrent net
        this advances the memory y(t-1) and the sensitivities by one sample."""
        self._fwd(x, *self._fwd_args, out)
        self._primed = True
        return out

    def update(self, v: np.ndarray, eta: float, alpha: float) -> None:
        """In place: dw(t) = eta dPhi^T/dw v + alpha dw(t-1); w += dw(t) (4.23-4.27), at the
        input and activations of the last ``forward``."""
        if not self._primed:
            raise RuntimeError("Network.update: no forward pass since reset/set_state")
        self._upd(v, eta, alpha, *self._upd_args)

    def forward_update(self, x: np.ndarray, v: np.ndarray, eta: float, alpha: float,
                       out: np.ndarray) -> np.ndarray:
        """``forward(x, out)`` then ``update(v, eta, alpha)`` in one compiled call: out is Phi(x)
        before the update."""
        self._fu(x, v, eta, alpha, *self._fused_args, out)
        self._primed = True
        return out

    def update_forward(self, v: np.ndarray, eta: float, alpha: float, x: np.ndarray,
                       out: np.ndarray) -> np.ndarray:
        """``update(v, ...)`` at the previous step's activations, then ``forward(x, out)`` with the
        new weights, in one compiled call. On the first call after reset/set_state-without-
        activations only the forward pass runs (there is nothing to differentiate yet)."""
        if self._primed:
            self._uf(v, eta, alpha, x, *self._fused_args, out)
        else:
            self._fwd(x, *self._fwd_args, out)
            self._primed = True
        return out

    def input_vjp(self, v: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out <- dPhi^T/dx v (length n_in) at the last forward pass; for inverse schemes that
        back-propagate a training signal through the network to its inputs. Uses ``ws.delta`` as
        scratch (``update`` recomputes it)."""
        self._vjp(v, self.state.W1, self.state.W2, self.ws.y, self.ws.delta, out)
        return out

    def input_jacobian(self, out: np.ndarray) -> np.ndarray:
        """out (n_out, n_in) <- dPhi/dx at the last forward pass."""
        self._jac(self.state.W1, self.state.W2, self.ws.y, out)
        return out

    # -- management (may allocate) ---------------------------------------------------------------
    def reset(self) -> None:
        """Back to the construction state: initial weights (same seed -> same weights), zero
        momentum, zero recurrent memory and sensitivities, cleared workspace."""
        m, s = self.model, self.state
        if m.init == "zero":
            s.theta[:] = 0.0
        else:
            # one draw of the whole flat vector in its fixed order (W1 row-major, b1, W2, b2, Wd):
            # the seed alone defines every initial weight
            rng = np.random.default_rng(m.seed)
            s.theta[:] = rng.uniform(-m.scale, m.scale, size=m.n_weights).astype(_F32)
        s.dtheta[:] = 0.0
        self.reset_memory()
        for a in (self.ws.x, self.ws.y, self.ws.phi, self.ws.vw, self.ws.delta):
            a[:] = 0.0
        self._primed = False

    def reset_memory(self) -> None:
        """Recurrent net: forget y(t-1) and the sensitivities (start of a new sequence) but keep
        the learned weights. No-op for the feed-forward net."""
        for a in (self.state.h, self.state.P, self.state.Q, self.state.R):
            a[...] = 0.0

    def weight_norm(self) -> float:
        """Euclidean norm of all trainable parameters (weights and biases, and w^D), float64."""
        return math.sqrt(K.sum_squares64(self.state.theta))

    def weights_finite(self) -> bool:
        """False as soon as any parameter is NaN/inf (divergence guard for the executive)."""
        return bool(K.all_finite(self.state.theta))

    def _state_arrays(self) -> dict:
        s, w = self.state, self.ws
        d = {"W1": s.W1, "b1": s.b1, "W2": s.W2, "b2": s.b2,
             "dW1": s.dW1, "db1": s.db1, "dW2": s.dW2, "db2": s.db2}
        if self.model.recurrent:
            d.update(Wd=s.Wd, dWd=s.dWd, h=s.h, P=s.P, Q=s.Q, R=s.R)
        d.update(x_last=w.x, y_last=w.y)  # what the next update differentiates
        return d

    def _dims(self) -> np.ndarray:
        m = self.model
        return np.array([m.n_in, m.n_hidden, m.n_out, int(m.recurrent)], np.int64)

    def get_state(self) -> dict:
        """Copies of everything needed to continue bit-exactly: parameters, momentum, recurrent
        memory, last input/activations, plus ``dims`` = [n_in, n_hidden, n_out, recurrent] and
        ``primed``. Plain arrays: ``np.savez(f, **net.get_state())`` round-trips without pickle."""
        d = {k: a.copy() for k, a in self._state_arrays().items()}
        d["dims"] = self._dims()
        d["primed"] = np.array([int(self._primed)], np.int64)
        return d

    def set_state(self, state) -> None:
        """Restore from ``get_state()`` output (or an ``np.load`` of it). All-or-nothing: every
        array is checked (key set, shape, real dtype, finite) before anything is written."""
        targets = self._state_arrays()
        expected = set(targets) | {"dims", "primed"}
        keys = set(state.keys())
        if keys != expected:
            raise ConfigError("network state keys", sorted(keys), "exactly " + ", ".join(sorted(expected)))
        dims = np.asarray(state["dims"])
        if dims.shape != (4,) or not np.array_equal(dims, self._dims()):
            raise ConfigError("network state dims", dims.tolist(), f"{self._dims().tolist()} "
                              "(n_in, n_hidden, n_out, recurrent)")
        staged = {}
        for k, dst in targets.items():
            src = np.asarray(state[k])
            if src.shape != dst.shape or src.dtype.kind != "f":
                raise ConfigError(f"network state {k}", f"{src.dtype}{list(src.shape)}",
                                  f"a float array of shape {list(dst.shape)}")
            if not np.all(np.isfinite(src)):
                raise ConfigError(f"network state {k}", "non-finite values", "finite numbers")
            staged[k] = src
        primed = np.asarray(state["primed"]).reshape(-1)
        if primed.shape != (1,) or primed[0] not in (0, 1):
            raise ConfigError("network state primed", primed.tolist(), "[0] or [1]")
        for k, src in staged.items():
            np.copyto(targets[k], src, casting="same_kind")
        self._primed = bool(primed[0])

    def __repr__(self) -> str:
        m = self.model
        kind = "DRNN" if m.recurrent else "FF"
        return (f"Network({kind} {m.n_in}-{m.n_hidden}-{m.n_out}, init={m.init!r}, seed={m.seed}, "
                f"jit={self.use_jit})")
