"""Network (4.19-4.29) and diagonal recurrent variant (2.27-2.42): gradients, update law,
momentum, initialisation, compiled == reference, checkpoint, allocation-free steps."""
from __future__ import annotations

import io
import math

import numpy as np
import pytest

from firmware_py._jit import NOJIT
from firmware_py.errors import ConfigError
from firmware_py.nn.network import Network, NetworkState


# 10,000 calls of the compiled path; the pure-Python reference (FIRMWARE_PY_NOJIT=1) runs ~100x
# slower under tracemalloc, so it gets a shorter window
N_ALLOC = 200 if NOJIT else 10_000


# -- independent float64 references -------------------------------------------------------------

def sig(s):
    return 1.0 / (1.0 + np.exp(-s))


def params64(net):
    s = net.state
    p = {k: getattr(s, k).astype(np.float64) for k in ("W1", "b1", "W2", "b2")}
    if net.recurrent:
        p["Wd"] = s.Wd.astype(np.float64)
    return p


def unflatten(net, theta):
    """float64 copy of the flat parameter vector split like the network's layout."""
    m = net.model
    out, o = {}, 0
    shapes = [("W1", (m.n_in, m.n_hidden)), ("b1", (m.n_hidden,)),
              ("W2", (m.n_hidden, m.n_out)), ("b2", (m.n_out,))]
    if m.recurrent:
        shapes.append(("Wd", (m.n_hidden,)))
    for k, shp in shapes:
        n = int(np.prod(shp))
        out[k] = theta[o:o + n].reshape(shp)
        o += n
    return out


def phi_ff(p, x):
    """4.20 in float64."""
    return sig(x @ p["W1"] + p["b1"]) @ p["W2"] + p["b2"]


def phi_drnn_seq(p, xs):
    """Output at the last sample of the sequence, from zero memory (2.28, 2.29, 4.29)."""
    h = np.zeros(p["b1"].shape)
    for x in xs:
        h = sig(x @ p["W1"] + p["b1"] + p["Wd"] * h)
    return h @ p["W2"] + p["b2"]


def fd_grad(f, theta, h=1e-6):
    """Central differences of a scalar function of a float64 vector."""
    g = np.empty_like(theta)
    for i in range(theta.size):
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        g[i] = (f(tp) - f(tm)) / (2 * h)
    return g


def applied_gradient(net, v):
    """dPhi^T/dw v as the network computes it: one update with eta = 1, alpha = 0 leaves exactly
    that in the momentum buffer dw(t) (4.23)."""
    net.update(v, 1.0, 0.0)
    return net.state.dtheta.astype(np.float64)


# -- gradients ----------------------------------------------------------------------------------

def test_feedforward_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    net = Network(9, 6, 3, init="uniform", seed=4)
    x, v = rng.normal(size=9), rng.normal(size=3)
    theta0 = net.state.theta.astype(np.float64)
    out = np.empty(3)
    net.forward(x, out)
    np.testing.assert_allclose(out, phi_ff(unflatten(net, theta0), x), rtol=1e-5, atol=1e-6)
    fd = fd_grad(lambda th: v @ phi_ff(unflatten(net, th), x), theta0)
    np.testing.assert_allclose(applied_gradient(net, v), fd, rtol=1e-4, atol=1e-6)


def test_input_vjp_and_jacobian_match_finite_differences():
    rng = np.random.default_rng(2)
    net = Network(9, 6, 3, init="uniform", seed=5)
    x, v = rng.normal(size=9), rng.normal(size=3)
    net.forward(x, np.empty(3))
    p = params64(net)
    fd = fd_grad(lambda xx: v @ phi_ff(p, xx), x)
    g = net.input_vjp(v, np.empty(9))
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)
    J = net.input_jacobian(np.empty((3, 9)))
    np.testing.assert_allclose(J.T @ v, g, rtol=1e-5, atol=1e-6)


def test_recurrent_gradient_over_sequence_matches_finite_differences():
    """Dynamic back-propagation (2.35-2.42): the sensitivities carried through T samples give
    the exact gradient of the output at the last sample w.r.t. every weight, incl. w^D."""
    rng = np.random.default_rng(3)
    net = Network(4, 5, 2, recurrent=True, init="uniform", seed=6)
    net.state.Wd[:] = rng.uniform(-0.9, 0.9, 5)  # make the recurrence matter
    xs = rng.normal(size=(6, 4))
    v = rng.normal(size=2)
    theta0 = net.state.theta.astype(np.float64)
    out = np.empty(2)
    for x in xs:
        net.forward(x, out)
    np.testing.assert_allclose(out, phi_drnn_seq(unflatten(net, theta0), xs), rtol=1e-5, atol=1e-6)
    fd = fd_grad(lambda th: v @ phi_drnn_seq(unflatten(net, th), xs), theta0)
    np.testing.assert_allclose(applied_gradient(net, v), fd, rtol=1e-4, atol=1e-6)


def test_recurrent_with_zero_self_weights_is_the_feedforward_net():
    ff = Network(3, 4, 2, init="uniform", seed=9)
    dr = Network(3, 4, 2, recurrent=True, init="uniform", seed=9)
    dr.state.Wd[:] = 0.0  # W1, b1, W2, b2 come first in both layouts: same seed, same values
    o1, o2 = np.empty(2), np.empty(2)
    for x in np.random.default_rng(0).normal(size=(10, 3)):
        np.testing.assert_array_equal(ff.forward(x, o1), dr.forward(x, o2))


# -- the update law -------------------------------------------------------------------------------

def hand_net():
    """n_I = 2, n_H = 2, n = 2 with W1 = 0, b1 = [0, ln 3]: y = [1/2, 3/4], f' = [1/4, 3/16]."""
    net = Network(2, 2, 2)
    s = net.state
    s.b1[:] = [0.0, math.log(3.0)]
    s.W2[:] = [[1.0, -1.0], [2.0, 0.5]]
    s.b2[:] = [0.5, -0.25]
    return net


def test_update_hand_worked_4_24_to_4_27():
    net = hand_net()
    s = net.state
    x, v = np.array([1.0, 2.0]), np.array([1.0, -2.0])
    out = np.empty(2)
    net.forward(x, out)
    # phi = y W2 + b2 = [0.5 + 1.5 + 0.5, -0.5 + 0.375 - 0.25]
    np.testing.assert_allclose(out, [2.5, -0.375], rtol=1e-6)
    net.update(v, 0.1, 0.9)  # momentum buffers are zero: dw(t-1) = 0
    # sum_k v_k w_jk = [1 + 2, 2 - 1] = [3, 1]; delta = f' * that = [0.75, 0.1875]
    np.testing.assert_allclose(s.dW2, [[0.05, -0.1], [0.075, -0.15]], rtol=1e-6)   # eta v_k y_j
    np.testing.assert_allclose(s.db2, [0.1, -0.2], rtol=1e-6)                      # eta v_k
    np.testing.assert_allclose(s.dW1, [[0.075, 0.01875], [0.15, 0.0375]], rtol=1e-6)  # eta d_j x_i
    np.testing.assert_allclose(s.db1, [0.075, 0.01875], rtol=1e-6)                 # eta d_j
    np.testing.assert_allclose(s.W2, [[1.05, -1.1], [2.075, 0.35]], rtol=1e-6)
    np.testing.assert_allclose(s.b2, [0.6, -0.45], rtol=1e-6)
    np.testing.assert_allclose(s.W1, [[0.075, 0.01875], [0.15, 0.0375]], rtol=1e-6)
    np.testing.assert_allclose(s.b1, [0.075, math.log(3.0) + 0.01875], rtol=1e-6)


def test_momentum_alone_moves_weights_geometrically():
    """With v = 0 the gradient term vanishes: dw(t) = alpha dw(t-1), so after the first step the
    weights drift by dw(1) alpha / (1 - alpha) in total."""
    net = hand_net()
    x, out = np.array([1.0, 2.0]), np.empty(2)
    net.forward(x, out)
    net.update(np.array([1.0, -2.0]), 0.1, 0.9)
    d1, th1 = net.state.dtheta.copy(), net.state.theta.astype(np.float64)
    net.forward(x, out)
    net.update(np.zeros(2), 0.1, 0.9)
    np.testing.assert_allclose(net.state.dtheta, 0.9 * d1, rtol=1e-6)
    for _ in range(300):
        net.forward(x, out)
        net.update(np.zeros(2), 0.1, 0.9)
    np.testing.assert_allclose(net.state.theta - th1, d1 * 9.0, rtol=1e-4, atol=1e-6)


def test_update_sequence_matches_numpy_formula():
    """20 on-line steps against an independent float64 implementation of 4.23-4.27."""
    rng = np.random.default_rng(7)
    net = Network(9, 6, 3, init="uniform", seed=1)
    p = params64(net)
    m = {k: np.zeros_like(a) for k, a in p.items()}
    eta, alpha = 0.05, 0.9
    out = np.empty(3)
    for _ in range(20):
        x, v = rng.normal(size=9), rng.normal(size=3)
        net.forward(x, out)
        y = sig(x @ p["W1"] + p["b1"])
        np.testing.assert_allclose(out, y @ p["W2"] + p["b2"], rtol=1e-4, atol=1e-5)
        net.update(v, eta, alpha)
        delta = y * (1 - y) * (p["W2"] @ v)
        grads = {"W1": np.outer(x, delta), "b1": delta, "W2": np.outer(y, v), "b2": v}
        for k, g in grads.items():
            m[k] = eta * g + alpha * m[k]
            p[k] = p[k] + m[k]
    for k in p:
        np.testing.assert_allclose(getattr(net.state, k), p[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("recurrent", [False, True])
def test_fused_calls_equal_separate_calls(recurrent):
    rng = np.random.default_rng(8)
    a, b, c, d = (Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=2) for _ in range(4))
    oa, ob, oc, od = (np.empty(3) for _ in range(4))
    for t in range(30):
        x, v = rng.normal(size=9), rng.normal(size=3)
        a.forward_update(x, v, 0.02, 0.9, oa)
        b.forward(x, ob)
        b.update(v, 0.02, 0.9)
        c.update_forward(v, 0.02, 0.9, x, oc)
        if t:
            d.update(v, 0.02, 0.9)
        d.forward(x, od)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(oc, od)
    np.testing.assert_array_equal(a.state.theta, b.state.theta)
    np.testing.assert_array_equal(c.state.theta, d.state.theta)


@pytest.mark.parametrize("recurrent", [False, True])
def test_compiled_kernels_equal_python_reference(recurrent):
    """Bit-identical: float32 arithmetic in the same order, float64 libm exp in both."""
    rng = np.random.default_rng(9)
    j = Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=3)
    r = Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=3, use_jit=False)
    oj, orf = np.empty(3), np.empty(3)
    for t in range(25):
        x, v = rng.normal(size=9) * 3, rng.normal(size=3)
        if t % 3 == 0:
            j.forward_update(x, v, 0.05, 0.9, oj)
            r.forward_update(x, v, 0.05, 0.9, orf)
        elif t % 3 == 1:
            j.update_forward(v, 0.05, 0.9, x, oj)
            r.update_forward(v, 0.05, 0.9, x, orf)
        else:
            j.forward(x, oj)
            r.forward(x, orf)
            j.update(v, 0.05, 0.9)
            r.update(v, 0.05, 0.9)
        np.testing.assert_array_equal(oj, orf)
    np.testing.assert_array_equal(j.state.theta, r.state.theta)
    np.testing.assert_array_equal(j.state.dtheta, r.state.dtheta)
    np.testing.assert_array_equal(j.input_vjp(v, np.empty(9)), r.input_vjp(v, np.empty(9)))
    np.testing.assert_array_equal(j.input_jacobian(np.empty((3, 9))), r.input_jacobian(np.empty((3, 9))))
    assert j.weight_norm() == pytest.approx(r.weight_norm(), rel=1e-12)


def test_float32_throughout_and_extreme_inputs_saturate_cleanly():
    net = Network(2, 3, 1, init="uniform", seed=0)
    assert net.state.theta.dtype == np.float32 and net.ws.y.dtype == np.float32
    out = np.empty(1)
    with np.errstate(all="raise"):
        net.forward(np.array([1e6, -1e6]), out)
        net.forward(np.array([-1e6, 1e6]), out)
    assert np.all((net.ws.y == 0) | (net.ws.y == 1) | ((net.ws.y > 0) & (net.ws.y < 1)))
    assert np.isfinite(out).all() and net.weights_finite()


def test_length_checks():
    net = Network(3, 2, 2)
    with pytest.raises(ValueError):
        net.forward(np.zeros(4), np.empty(2))
    with pytest.raises(ValueError):
        net.forward(np.zeros(3), np.empty(3))
    with pytest.raises(RuntimeError):
        net.update(np.zeros(2), 0.1, 0.9)  # no activations yet
    net.forward(np.zeros(3), np.empty(2))
    with pytest.raises(ValueError):
        net.update(np.zeros(3), 0.1, 0.9)


def test_update_forward_first_call_only_forwards():
    net = Network(2, 2, 1, init="uniform", seed=1)
    th = net.state.theta.copy()
    net.update_forward(np.ones(1), 0.1, 0.9, np.ones(2), np.empty(1))
    np.testing.assert_array_equal(net.state.theta, th)
    net.update_forward(np.ones(1), 0.1, 0.9, np.ones(2), np.empty(1))
    assert not np.array_equal(net.state.theta, th)


# -- initialisation ---------------------------------------------------------------------------

@pytest.mark.parametrize("recurrent", [False, True])
def test_zero_init_hidden_units_stay_identical_forever(recurrent):
    """w(0) = 0 (thesis default): every hidden unit gets the same input weights, the same output
    weights and so the same update at every step: the net acts as one with n_H = 1 (SPEC 2)."""
    rng = np.random.default_rng(10)
    net = Network(4, 5, 2, recurrent=recurrent)
    s, out = net.state, np.empty(2)
    for _ in range(300):
        net.forward_update(rng.normal(size=4), rng.normal(size=2), 0.05, 0.9, out)
    assert np.abs(s.W1).max() > 1e-3  # it did learn something
    np.testing.assert_array_equal(s.W1, np.repeat(s.W1[:, :1], 5, axis=1))
    np.testing.assert_array_equal(s.b1, np.full(5, s.b1[0]))
    np.testing.assert_array_equal(s.W2, np.repeat(s.W2[:1], 5, axis=0))
    if recurrent:
        np.testing.assert_array_equal(s.Wd, np.full(5, s.Wd[0]))


def test_uniform_init_reproducible_by_seed():
    a, b = Network(9, 6, 3, init="uniform", seed=42), Network(9, 6, 3, init="uniform", seed=42)
    c = Network(9, 6, 3, init="uniform", seed=43)
    np.testing.assert_array_equal(a.state.theta, b.state.theta)
    assert not np.array_equal(a.state.theta, c.state.theta)
    assert a.state.theta.size == 81 == a.model.n_weights  # w_T of 4.5.2 for 9-6-3
    assert np.abs(a.state.theta).max() <= 0.5 and np.unique(a.state.theta).size == 81
    th0 = a.state.theta.copy()
    a.forward_update(np.ones(9), np.ones(3), 0.1, 0.9, np.empty(3))
    a.reset()
    np.testing.assert_array_equal(a.state.theta, th0)
    assert not a.state.dtheta.any()
    assert Network(9, 6, 3).weight_norm() == 0.0
    assert a.weight_norm() == pytest.approx(np.linalg.norm(th0.astype(np.float64)), rel=1e-12)


@pytest.mark.parametrize("kw", [dict(n_in=0), dict(n_hidden=2.0), dict(init="gauss"),
                                dict(init="uniform"), dict(init="uniform", seed=1, scale=0)])
def test_bad_configuration(kw):
    args = dict(n_in=3, n_hidden=2, n_out=1) | kw
    with pytest.raises(ConfigError):
        Network(args.pop("n_in"), args.pop("n_hidden"), args.pop("n_out"), **args)


# -- learning -----------------------------------------------------------------------------------

@pytest.mark.parametrize("recurrent", [False, True])
def test_online_regression_reduces_error(recurrent):
    """Learn phi(x) = sin(2 x0) + 0.5 cos(3 x1) on-line from random samples, v = target - phi
    (the training signal of 4.21: J = v^2 / 2)."""
    rng = np.random.default_rng(11)
    net = Network(2, 6, 1, recurrent=recurrent, init="uniform", seed=0)
    target = lambda x: np.sin(2 * x[0]) + 0.5 * np.cos(3 * x[1])  # noqa: E731
    test_x = rng.uniform(-1, 1, size=(200, 2))
    out, v = np.empty(1), np.empty(1)

    def mse():
        err = 0.0
        for x in test_x:
            net.reset_memory()  # recurrent: score the static map from a fresh memory
            net.forward(x, out)
            err += (target(x) - out[0]) ** 2
        return err / len(test_x)

    before = mse()
    for x in rng.uniform(-1, 1, size=(6000, 2)):
        net.forward(x, out)
        v[0] = target(x) - out[0]
        net.update(v, 0.05, 0.9)
    after = mse()
    assert after < 0.05 * before, (before, after)  # about 200x on this seed


# -- checkpoint ---------------------------------------------------------------------------------

@pytest.mark.parametrize("recurrent", [False, True])
def test_state_roundtrip_through_npz_continues_bit_exactly(recurrent):
    rng = np.random.default_rng(12)
    a = Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=5)
    oa, ob = np.empty(3), np.empty(3)
    for _ in range(10):
        a.forward_update(rng.normal(size=9), rng.normal(size=3), 0.05, 0.9, oa)
    buf = io.BytesIO()
    np.savez(buf, **a.get_state())
    buf.seek(0)
    b = Network(9, 6, 3, recurrent=recurrent)
    with np.load(buf, allow_pickle=False) as z:
        b.set_state(z)
    for _ in range(10):
        x, v = rng.normal(size=9), rng.normal(size=3)
        a.update_forward(v, 0.05, 0.9, x, oa)
        b.update_forward(v, 0.05, 0.9, x, ob)
        np.testing.assert_array_equal(oa, ob)


def test_set_state_is_validated_and_all_or_nothing():
    a = Network(3, 2, 1, init="uniform", seed=1)
    good = a.get_state()
    before = a.get_state()
    for bad in ({k: v for k, v in good.items() if k != "db2"},
                good | {"W2": np.zeros((2, 2), np.float32)},
                good | {"b2": np.array([np.nan], np.float32)},
                good | {"dims": np.array([3, 2, 1, 1])},
                good | {"extra": np.zeros(1)}):
        bad = {k: (v.copy() if k != "W1" else v + 1) for k, v in bad.items()}  # W1 would change
        with pytest.raises(ConfigError):
            a.set_state(bad)
        for k, v in before.items():
            np.testing.assert_array_equal(a.get_state()[k], v)
    with pytest.raises(ConfigError):
        Network(3, 2, 1, recurrent=True).set_state(good)


# -- zero allocation ----------------------------------------------------------------------------

# one measuring method for both allocation suites: tests/test_ring.py::_growth (its docstring
# describes it)
from test_ring import _growth  # noqa: E402


@pytest.mark.parametrize("recurrent", [False, True])
def test_steps_allocate_nothing(recurrent):
    net = Network(9, 6, 3, recurrent=recurrent, init="uniform", seed=0)
    x, v, out = np.full(9, 0.1), np.full(3, 1e-3), np.empty(3)
    g, J = np.empty(9), np.empty((3, 9))
    for fn in (lambda: net.forward(x, out), lambda: net.update(v, 0.01, 0.9),
               lambda: net.forward_update(x, v, 0.01, 0.9, out),
               lambda: net.update_forward(v, 0.01, 0.9, x, out),
               lambda: net.input_vjp(v, g), lambda: net.input_jacobian(J)):
        assert _growth(fn, N_ALLOC) == _growth(fn, 0)


# -- copies ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("recurrent", [False, True])
@pytest.mark.parametrize("use_jit", [True, False])
def test_deepcopy_and_pickle_keep_the_views_in_the_copys_own_buffer(recurrent, use_jit):
    """The copy's named views cut its own buffer (the one its kernels run on): mutating the
    copy's weights changes the copy's outputs, never the original's, and the copy continues
    bit-exactly where the original was (primed flag, momentum, recurrent memory)."""
    import copy
    import pickle

    a = Network(4, 5, 3, recurrent=recurrent, init="uniform", seed=4, use_jit=use_jit)
    x, v = np.array([0.3, -0.2, 0.5, 0.1], np.float32), np.array([0.1, -0.2, 0.05], np.float32)
    o = np.zeros(3, np.float32)
    a.forward(x, o)
    a.update(v, 0.05, 0.9)
    for clone in (copy.deepcopy, lambda n: pickle.loads(pickle.dumps(n))):
        b = clone(a)
        assert b._primed and b.use_jit == a.use_jit
        assert not np.shares_memory(b._packed[0], a._packed[0])
        for name in NetworkState._names + ("x", "y", "phi"):
            view = getattr(b.state, name, None)
            view = getattr(b.ws, name) if view is None else view
            assert view.size == 0 or np.shares_memory(view, b._packed[0]), name
        # same continuation as the original ...
        oa, ob = np.zeros(3, np.float32), np.zeros(3, np.float32)
        a2 = clone(a)
        a2.update_forward(v, 0.05, 0.9, x, oa)
        b.update_forward(v, 0.05, 0.9, x, ob)
        np.testing.assert_array_equal(oa, ob)
        # ... and the copy's weights are its own: mutate them, the copy's output moves, the
        # original (its state, and its output from that state) does not
        before = a.get_state()
        ref = clone(a)
        out_ref, out_b, out_a = (np.zeros(3, np.float32) for _ in range(3))
        ref.forward(x, out_ref)
        b.state.W2[...] += 0.5
        b.state.b2[...] -= 0.25
        b.forward(x, out_b)
        assert np.all(np.abs(out_b - out_ref) > 1e-3)
        for k, arr in before.items():
            np.testing.assert_array_equal(a.get_state()[k], arr)
        clone(a).forward(x, out_a)
        np.testing.assert_array_equal(out_a, out_ref)
