"""Two-layer neural network of the thesis (4.5.2, Fig. 4.7), firmware style.

Immutable shape (:class:`NetworkModel`), mutable :class:`NetworkState` (weights, momentum,
recurrent memory) and :class:`NetworkWorkspace` (last input, activations, scratch). Both are
named numpy views into one float32 buffer allocated at construction (layout:
``kernels.layout``); ``forward``/``update``/``forward_update``/``update_forward`` are one compiled
call each on (buffer, dims), write into it and into caller buffers, and allocate nothing.

* linear input buffer, sigmoid hidden layer f(s) = 1/(1+e^-s) (4.19), linear outputs (4.29),
  a bias on every hidden and output unit (4.20); w_T = (n_I+1) n_H + (n_H+1) n weights.
* update (4.23-4.27): dw(t) = eta * dPhi^T/dw * v + alpha * dw(t-1), w += dw(t). ``v`` is the
  training signal (it plays the role of -dJ/dPhi, J = v^T v / 2 in 4.21).
* ``recurrent=True``: diagonal recurrent network (2.2.2, Fig. 2.3b): each hidden unit feeds its
  own previous output back through w_j^D; trained by dynamic back-propagation (2.3.2.2).
* ``init="zero"`` (thesis default, w(0) = 0: all hidden units stay identical forever, see SPEC
  section 2) or ``init="uniform"`` (uniform in [-scale, scale], scale 0.5, numpy Generator seeded)
  or ``init="quiet"`` (the safe start of the model-free schemes, docs/schemes.md: zero weights
  but hidden biases -QUIET_BIAS, so every hidden output is ~3e-4 and only the output biases learn
  at first: the output-space tangent kernel is ~I instead of the zero start's 2.5 I).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError, check_choice, check_positive
from firmware_py.nn import kernels as K

_F32 = np.float32


#: weight initialisations (module docstring)
INITS = ("zero", "uniform", "quiet")
#: hidden-layer bias of init="quiet": sigmoid(-8) = 3.4e-4
QUIET_BIAS = 8.0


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
        check_choice("init", self.init, set(INITS))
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


def _views(mem: np.ndarray, m: NetworkModel) -> dict:
    """Named numpy views of the kernel buffer, cut at the offsets of ``kernels.layout`` (the same
    function the kernels use, so the layout has one definition). Matrices are 2-D views."""
    ni, nh, no = m.n_in, m.n_hidden, m.n_out
    nr = nh if m.recurrent else 0
    (o_W1, o_b1, o_W2, o_b2, o_Wd, n_w, o_h, o_P, o_R, o_Q, o_x, o_y, o_phi, o_v, o_dl,
     size) = K.layout.py_func(ni, nh, no, nr)
    assert size == mem.size
    v = {}
    for pre, base in (("", 0), ("d", n_w)):  # parameters, then their momentum
        v[pre + "W1"] = mem[base + o_W1:base + o_b1].reshape(ni, nh)
        v[pre + "b1"] = mem[base + o_b1:base + o_W2]
        v[pre + "W2"] = mem[base + o_W2:base + o_b2].reshape(nh, no)
        v[pre + "b2"] = mem[base + o_b2:base + o_Wd]
        v[pre + "Wd"] = mem[base + o_Wd:base + n_w]
    v["theta"], v["dtheta"] = mem[:n_w], mem[n_w:2 * n_w]
    v["h"], v["P"], v["R"] = mem[o_h:o_P], mem[o_P:o_R], mem[o_R:o_Q]
    v["Q"] = mem[o_Q:o_x].reshape(ni, nr)
    v["x"], v["y"], v["phi"] = mem[o_x:o_y], mem[o_y:o_phi], mem[o_phi:o_v]
    v["vw"], v["delta"] = mem[o_v:o_dl], mem[o_dl:size]
    return v


class NetworkState:
    """Mutable state (views into the network's one float32 buffer): parameters ``theta`` with
    views W1 (n_I x n_H), b1, W2 (n_H x n), b2, Wd; momentum ``dtheta`` with dW1, db1, dW2, db2,
    dWd; recurrent memory h = y(t-1) and sensitivities P = dy/dw^D, Q = dy/dw^1 (n_I x n_H),
    R = dy/db^1. For the feed-forward net Wd, dWd, h, P, Q, R are empty."""

    _names = ("theta", "dtheta", "W1", "b1", "W2", "b2", "Wd", "dW1", "db1", "dW2", "db2", "dWd",
              "h", "P", "Q", "R")

    def __init__(self, views: dict):
        for k in self._names:
            setattr(self, k, views[k])


class NetworkWorkspace:
    """Per-step buffers (views too): last input ``x`` and hidden outputs ``y`` (what ``update``
    differentiates), last output ``phi``, scratch ``vw`` (v in float32) and ``delta`` (n_H)."""

    _names = ("x", "y", "phi", "vw", "delta")

    def __init__(self, views: dict):
        for k in self._names:
            setattr(self, k, views[k])


class Network:
    """Two-layer (optionally diagonal recurrent) network with on-line back-propagation.

    ``use_jit=False`` runs the kernels' pure-Python ``.py_func`` (reference and benchmarks).
    Per step only lengths are checked (inside the kernels); check eta and alpha once at
    configuration time.
    """

    def __init__(self, n_in: int, n_hidden: int = 6, n_out: int = 3, *, recurrent: bool = False,
                 init: str = "zero", seed: int | None = None, scale: float = 0.5,
                 use_jit: bool = True):
        m = self.model = NetworkModel(n_in, n_hidden, n_out, bool(recurrent), init, seed, float(scale))
        dims = (m.n_in, m.n_hidden, m.n_out, m.n_hidden if m.recurrent else 0)
        # one allocation for everything a step touches; kernels get (buffer, dims) only
        self.use_jit = bool(use_jit)
        self._attach(np.zeros(K.layout.py_func(*dims)[-1], _F32))
        self._primed = False  # a forward pass has run since reset/set_state: update() has activations
        self.reset()

    def _attach(self, mem: np.ndarray) -> None:
        """Make ``mem`` the network's buffer: kernel arguments, named views, step functions."""
        m = self.model
        dims = (m.n_in, m.n_hidden, m.n_out, m.n_hidden if m.recurrent else 0)
        self._mem = mem
        # "primed" lives in memory (a fused controller step reads and sets it in compiled code)
        self._pflag = np.zeros(1)
        self._packed = (self._mem,) + dims  # trailing arguments of every kernel call
        # the same, as attributes: a call spelled out allocates nothing, "*self._packed" builds
        # an argument tuple per call
        self._m0, (self._d1, self._d2, self._d3, self._d4) = self._mem, dims
        views = _views(self._mem, m)
        self.state = NetworkState(views)
        self.ws = NetworkWorkspace(views)
        self._bind()

    # -- copies: deepcopy / pickle carry the one buffer and re-cut the views into the copy's own
    # (numpy copies a view as a detached array, which would leave state.theta outside the buffer
    # the kernels use)
    def __getstate__(self):
        return {"model": self.model, "mem": self._mem, "use_jit": self.use_jit,
                "primed": self._primed}

    def __setstate__(self, st):
        self.model = st["model"]
        self.use_jit = bool(st["use_jit"])
        self._attach(np.array(st["mem"], _F32, order="C"))    # always the copy's own buffer
        self._primed = bool(st["primed"])

    @property
    def _primed(self) -> bool:
        """A forward pass has run since reset/set_state (``update`` has activations)."""
        return self._pflag.item() != 0.0

    @_primed.setter
    def _primed(self, value) -> None:
        self._pflag[0] = 1.0 if value else 0.0

    def _bind(self):
        """Choose the step functions once (no per-call branching on the mode)."""
        if self.use_jit:
            self._f_fwd, self._f_upd = K.forward, K.update
            self._f_fu, self._f_uf = K.forward_update, K.update_forward
            self._f_vjp, self._f_jac = K.input_vjp, K.input_jacobian
            return
        # reference: the .py_func of each kernel; the fused steps composed here, because the
        # compiled fused kernels call the compiled pieces (their .py_func is not pure Python)
        fwd, upd = K.forward.py_func, K.update.py_func

        def f_fu(x, v, eta, alpha, out, *packed):
            fwd(x, out, *packed)
            upd(v, eta, alpha, *packed)

        def f_uf(v, eta, alpha, x, out, *packed):
            upd(v, eta, alpha, *packed)
            fwd(x, out, *packed)

        self._f_fwd, self._f_upd, self._f_fu, self._f_uf = fwd, upd, f_fu, f_uf
        self._f_vjp, self._f_jac = K.input_vjp.py_func, K.input_jacobian.py_func

    # -- shape ------------------------------------------------------------------------------------
    n_in = property(lambda self: self.model.n_in)
    n_hidden = property(lambda self: self.model.n_hidden)
    n_out = property(lambda self: self.model.n_out)
    recurrent = property(lambda self: self.model.recurrent)

    # -- per-step operations (allocation-free) ---------------------------------------------------
    def forward(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out <- Phi(x) (4.20); keeps x and the activations for ``update``. For the recurrent net
        this advances the memory y(t-1) and the sensitivities by one sample."""
        self._f_fwd(x, out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
        self._primed = True
        return out

    def update(self, v: np.ndarray, eta: float, alpha: float) -> None:
        """In place: dw(t) = eta dPhi^T/dw v + alpha dw(t-1); w += dw(t) (4.23-4.27), at the
        input and activations of the last ``forward``."""
        if not self._primed:
            raise RuntimeError("Network.update: no forward pass since reset/set_state")
        self._f_upd(v, eta, alpha, self._m0, self._d1, self._d2, self._d3,
                  self._d4)

    def forward_update(self, x: np.ndarray, v: np.ndarray, eta: float, alpha: float,
                       out: np.ndarray) -> np.ndarray:
        """``forward(x, out)`` then ``update(v, eta, alpha)`` in one compiled call: out is Phi(x)
        before the update."""
        self._f_fu(x, v, eta, alpha, out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
        self._primed = True
        return out

    def update_forward(self, v: np.ndarray, eta: float, alpha: float, x: np.ndarray,
                       out: np.ndarray) -> np.ndarray:
        """``update(v, ...)`` at the previous step's activations, then ``forward(x, out)`` with the
        new weights, in one compiled call. On the first call after reset/set_state-without-
        activations only the forward pass runs (there is nothing to differentiate yet)."""
        if self._primed:
            self._f_uf(v, eta, alpha, x, out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
        else:
            self._f_fwd(x, out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
            self._primed = True
        return out

    def input_vjp(self, v: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out <- dPhi^T/dx v (length n_in) at the last forward pass; for inverse schemes that
        back-propagate a training signal through the network to its inputs. Uses ``ws.delta`` as
        scratch (``update`` recomputes it)."""
        self._f_vjp(v, out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
        return out

    def input_jacobian(self, out: np.ndarray) -> np.ndarray:
        """out (n_out, n_in) <- dPhi/dx at the last forward pass."""
        self._f_jac(out, self._m0, self._d1, self._d2, self._d3,
                  self._d4)
        return out

    # -- management (may allocate) ---------------------------------------------------------------
    def reset(self) -> None:
        """Back to the construction state: initial weights (same seed -> same weights), zero
        momentum, zero recurrent memory and sensitivities, cleared workspace."""
        m, s = self.model, self.state
        if m.init in ("zero", "quiet"):
            s.theta[:] = 0.0
            if m.init == "quiet":
                s.b1[:] = -QUIET_BIAS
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
