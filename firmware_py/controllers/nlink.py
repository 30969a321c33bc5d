"""The thesis's joint controllers for any serial arm of n joints (a URDF's, firmware_py.model.urdf).

The 3-link arm keeps its closed-form controllers (controllers/pd.py ... fast_rct.py: every
3-link figure stays bit for bit); these are the same laws sized from the model, with the n-joint
kernels of :mod:`firmware_py.model.chain` in place of the 3-link closed form:

* ``pd``   tau = K_P E + K_D E'                                                        (5.1)
* ``ct``   tau = D^(q_m) U + h^(q_m, qd_m), U = qdd_d + K_D E' + K_P E, model at the hold
           midpoint (controllers/kernels.hold_midpoint): one RNEA call, RNEA(q_m, qd_m, U)
* ``tdc``  ct + tau(t - T) - tau_M(t - T), tau_M the model torque at the last interval's
           midpoint and mean acceleration (8.8, delay lambda = T)
* ``rct1`` PD on q_r = q_d + phi, qd_r = qd_d + (phi - phi(t - T)) / T             (5.9-5.16)
* ``rct2`` PD on q_r = q_d + phi, qd_r = (q_r - q_r(t - T)) / T                   (5.17-5.20)
* ``fel1`` tau = PD + phi                                                            (5.5-5.8)
* ``nn-fb`` computed torque with U + phi                                            (4.13)

Network: the thesis's two-layer float32 network (firmware_py.nn) with n * taps inputs
(q_d or q history, [x(t), x(t-1), x(t-2)]), n_H hidden units and n outputs; training signal
v_PD = K_P E + K_D E' (rct, fel) or v = E'' + K_D E' + K_P E (nn-fb), as the 3-link
:class:`~firmware_py.controllers.neural.NeuralScheme` (same SchemeSpec defaults: eta, signal,
inputs). Every update is one compiled call on an address table (rt/ptr.py): no allocator call
per cycle (tests/test_nlink.py counts them). ``update`` needs compiled kernels (numba).
"""
from __future__ import annotations

import numpy as np

from firmware_py.controllers.base import Controller, Gains
from firmware_py.controllers.neural import SCHEMES
from firmware_py.errors import ConfigError, check_range
from firmware_py.model import chain as _ch
from firmware_py.nn import kernels as _nk
from firmware_py.nn.network import INITS, Network
from firmware_py.rt import ptr
from firmware_py.rt import ring as _ring
from firmware_py.rt.ring import RingBuffer, ring_history, ring_push

# address-table slots
(S_N, S_P, S_KP, S_KD, S_MQ, S_MQD, S_RQ, S_RQD, S_RQDD, S_TAU, S_W, S_QM, S_VM, S_U, S_WV,
 S_QP, S_QDP, S_TAUP, S_A, S_MEM, S_NIN, S_NH, S_NOUT, S_NR, S_HBUF, S_TAPS, S_HIDX, S_X, S_E,
 S_PHI, S_PHIP, S_QR, S_QDR, S_QDDR, S_QRP, S_PMIN, S_PMAX, S_KIND, S_BASE, S_PLACE, S_SIG,
 S_INP, S_FDV, S_FDR, S_SCALE, S_SIZE) = range(46)
KIND_PD, KIND_CT, KIND_TDC, KIND_NN = 0, 1, 2, 3
NEURAL = ("rct1", "rct2", "fel1", "nn-fb")
NAMES = ("pd", "ct", "tdc") + NEURAL


if ptr.AVAILABLE:
    from numba import carray

    @ptr.gil_jit(deps=(_ch, _nk, _ring))
    def _ct(P, kp, kd, q, qd, qr, qdr, qddr, qe, qde, half_t, W, qm, vm, u, tau):
        """tau = RNEA(q_m, qd_m, U): computed torque at the hold midpoint of (qe, qde)."""
        n = q.shape[0]
        for i in range(n):
            u[i] = qddr[i] + kd[i] * (qdr[i] - qd[i]) + kp[i] * (qr[i] - q[i])
        for i in range(n):
            qm[i] = qe[i] + half_t * qde[i] + 0.5 * half_t * half_t * u[i]
            vm[i] = qde[i] + half_t * u[i]
        _ch.rnea(P, qm, vm, u, W, tau)

    @ptr.gil_jit(deps=(_ch, _nk, _ring))
    def _network(P, n, have, primed, eta, alpha, T, q, qd, rq, rqd, rqdd, a, qd_prev):
        """Training signal, inputs, update + forward; returns the network's output array."""
        n_in, n_h, n_out, n_r = P[S_NIN], P[S_NH], P[S_NOUT], P[S_NR]
        m = carray(ptr.f32p(P[S_MEM]), _nk.layout(n_in, n_h, n_out, n_r)[15])
        x = carray(ptr.f32p(P[S_X]), n_in)
        e = carray(ptr.f32p(P[S_E]), n_out)
        phi = carray(ptr.f32p(P[S_PHI]), n_out)
        kp = carray(ptr.f64p(P[S_KP]), n)
        kd = carray(ptr.f64p(P[S_KD]), n)
        if have:
            for i in range(n):
                a[i] = qd[i] - qd_prev[i]
                a[i] = a[i] / T
        else:
            for i in range(n):
                a[i] = rqdd[i]
        sig = P[S_SIG]
        scale = carray(ptr.f64p(P[S_SCALE]), n)
        for i in range(n):
            v = kp[i] * (rq[i] - q[i])
            v = v + kd[i] * (rqd[i] - qd[i])
            if sig == 2:
                v = v + (rqdd[i] - a[i])
            e[i] = v * scale[i]
        hbuf = carray(ptr.f64p(P[S_HBUF]), (P[S_TAPS], n))
        hidx = carray(ptr.i64p(P[S_HIDX]), 3)
        if P[S_INP] == 1:
            ring_push(hbuf, hidx, q)
        else:
            ring_push(hbuf, hidx, rq)
        ring_history(hbuf, hidx, x)
        if primed:
            _nk.update(e, eta, alpha, m, n_in, n_h, n_out, n_r)
        _nk.forward(x, phi, m, n_in, n_h, n_out, n_r)
        pmin = carray(ptr.f64p(P[S_PMIN]), n_out)
        pmax = carray(ptr.f64p(P[S_PMAX]), n_out)
        _nk.widen_range(phi, pmin, pmax, n_out)
        return phi

    @ptr.gil_jit(deps=(_ch, _nk, _ring))
    def n_step(addr, have, primed, eta, alpha, T, half_t):
        """One cycle of any controller of this module (see the module doc)."""
        P = carray(ptr.i64p(addr), S_SIZE)
        n = P[S_N]
        Pm = carray(ptr.f64p(P[S_P]), 16 + 27 * n)
        kp = carray(ptr.f64p(P[S_KP]), n)
        kd = carray(ptr.f64p(P[S_KD]), n)
        q = carray(ptr.f64p(P[S_MQ]), n)
        qd = carray(ptr.f64p(P[S_MQD]), n)
        rq = carray(ptr.f64p(P[S_RQ]), n)
        rqd = carray(ptr.f64p(P[S_RQD]), n)
        rqdd = carray(ptr.f64p(P[S_RQDD]), n)
        tau = carray(ptr.f64p(P[S_TAU]), n)
        W = carray(ptr.f64p(P[S_W]), (n, 61))
        qm = carray(ptr.f64p(P[S_QM]), n)
        vm = carray(ptr.f64p(P[S_VM]), n)
        u = carray(ptr.f64p(P[S_U]), n)
        w = carray(ptr.f64p(P[S_WV]), n)
        q_prev = carray(ptr.f64p(P[S_QP]), n)
        qd_prev = carray(ptr.f64p(P[S_QDP]), n)
        tau_prev = carray(ptr.f64p(P[S_TAUP]), n)
        a = carray(ptr.f64p(P[S_A]), n)
        kind = P[S_KIND]
        if kind == 0:
            for i in range(n):
                tau[i] = kp[i] * (rq[i] - q[i]) + kd[i] * (rqd[i] - qd[i])
        elif kind == 1 or kind == 2:
            _ct(Pm, kp, kd, q, qd, rq, rqd, rqdd, q, qd, half_t, W, qm, vm, u, tau)
            if kind == 2 and have:
                for i in range(n):
                    u[i] = (qd[i] - qd_prev[i]) / T
                    if half_t > 0.0:
                        qm[i] = 0.5 * (q[i] + q_prev[i])
                        vm[i] = 0.5 * (qd[i] + qd_prev[i])
                    else:
                        qm[i] = q_prev[i]
                        vm[i] = qd_prev[i]
                _ch.rnea(Pm, qm, vm, u, W, w)
                for i in range(n):
                    tau[i] += tau_prev[i] - w[i]
        else:
            phi = _network(P, n, have, primed, eta, alpha, T, q, qd, rq, rqd, rqdd, a, qd_prev)
            phi_prev = carray(ptr.f64p(P[S_PHIP]), n)
            qr = carray(ptr.f64p(P[S_QR]), n)
            qdr = carray(ptr.f64p(P[S_QDR]), n)
            qddr = carray(ptr.f64p(P[S_QDDR]), n)
            place, base = P[S_PLACE], P[S_BASE]
            if place == 0:                                # reference (RCT I, RCT II)
                qr_prev = carray(ptr.f64p(P[S_QRP]), n)
                for i in range(n):
                    c = np.float64(phi[i])
                    qr[i] = rq[i] + c
                    if P[S_FDV]:
                        c = (c - phi_prev[i]) / T
                    else:
                        c = 0.0
                    qdr[i] = rqd[i] + c
                    if P[S_FDR]:
                        if have:
                            qdr[i] = (qr[i] - qr_prev[i]) / T
                        qr_prev[i] = qr[i]
                    tau[i] = kp[i] * (qr[i] - q[i]) + kd[i] * (qdr[i] - qd[i])
            elif place == 1:                              # servo input U + phi (nn-fb)
                for i in range(n):
                    qddr[i] = rqdd[i] + np.float64(phi[i])
                _ct(Pm, kp, kd, q, qd, rq, rqd, qddr, q, qd, half_t, W, qm, vm, u, tau)
            else:                                         # torque: base + phi (FEL I)
                if base == 0:
                    for i in range(n):
                        tau[i] = kp[i] * (rq[i] - q[i]) + kd[i] * (rqd[i] - qd[i])
                else:
                    _ct(Pm, kp, kd, q, qd, rq, rqd, rqdd, q, qd, half_t, W, qm, vm, u, tau)
                for i in range(n):
                    tau[i] = tau[i] + np.float64(phi[i])
            for i in range(n):
                phi_prev[i] = phi[i]
        for i in range(n):
            tau_prev[i] = tau[i]
            q_prev[i] = q[i]
            qd_prev[i] = qd[i]
        return 0
else:   # pragma: no cover
    n_step = None


class NJoint(Controller):
    """Base of the n-joint controllers: model (:class:`~firmware_py.model.chain.ChainModel`),
    gains sized n, the state the fused step keeps, and the step itself."""

    kind = KIND_PD

    def __init__(self, model, gains: Gains, period, ct_eval: str = "midpoint"):
        super().__init__(model, gains, period)
        n = self.n = model.n
        if gains.kp.shape != (n,) or gains.kd.shape != (n,):
            raise ConfigError("gains", f"{gains.kp.shape[0]} values", f"{n} per gain (one a joint)")
        if ct_eval not in ("midpoint", "sample"):
            raise ConfigError("ct_eval", ct_eval, "midpoint or sample")
        if not ptr.AVAILABLE:
            raise ConfigError("controller", self.name, "compiled kernels (numba, and "
                              "FIRMWARE_PY_NOJIT unset) for an n-joint arm")
        self.half_t = 0.5 * self.period if ct_eval == "midpoint" else 0.0
        self._P = np.array(model.P, float)
        self._kp, self._kd = np.array(gains.kp, float), np.array(gains.kd, float)
        self._W = np.zeros((n, _ch.WCOLS))
        for k in ("_qm", "_vm", "_u", "_w", "_q_prev", "_qd_prev", "_tau_prev", "_a"):
            setattr(self, k, np.zeros(n))
        self._have = False
        self._t = None
        self._io = (None,) * 6

    # -- the table --------------------------------------------------------------------------------
    def _table(self) -> ptr.AddressTable:
        t = ptr.AddressTable(S_SIZE)
        t.put_int(S_N, self.n)
        t.put_int(S_KIND, self.kind)
        t.put(S_P, self._P)
        t.put(S_W, self._W)
        for slot, a in ((S_KP, self._kp), (S_KD, self._kd), (S_QM, self._qm), (S_VM, self._vm),
                        (S_U, self._u), (S_WV, self._w), (S_QP, self._q_prev),
                        (S_QDP, self._qd_prev), (S_TAUP, self._tau_prev), (S_A, self._a)):
            t.put(slot, a, np.float64, (self.n,))
        return t

    def _bind(self, meas, ref, tau_out):
        if self._t is None:
            self._t = self._table()
            self._addr = self._t.address
            self._k = ptr.entry(n_step, self._addr, True, True, 0.1, 0.1, 0.1, 0.1)
        shape = (self.n,)
        for slot, a in ((S_MQ, meas.q), (S_MQD, meas.qd), (S_RQ, ref.q), (S_RQD, ref.qd),
                        (S_RQDD, ref.qdd), (S_TAU, tau_out)):
            self._t.put(slot, a, np.float64, shape)
        self._io = (meas.q, meas.qd, ref.q, ref.qd, ref.qdd, tau_out)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_t"], d["_io"] = None, (None,) * 6
        d.pop("_k", None)
        d.pop("_addr", None)
        return d

    def reset(self, meas, ref):
        self._have = False

    def _eta(self):
        return 0.0, False

    def update(self, t, period, meas, ref, tau_out):
        io = self._io
        if not (meas.q is io[0] and meas.qd is io[1] and ref.q is io[2] and ref.qd is io[3]
                and ref.qdd is io[4] and tau_out is io[5]):
            self._bind(meas, ref, tau_out)
        eta, primed = self._eta()
        self._k(self._addr, self._have, primed, eta, self.alpha_, self.period, self.half_t)
        self._have = True

    alpha_ = 0.0


class PDN(NJoint):
    name, kind = "pd", KIND_PD


class ComputedTorqueN(NJoint):
    name, kind = "ct", KIND_CT


class TimeDelayN(NJoint):
    """tdc with lambda = one period (the thesis's choice)."""

    name, kind = "tdc", KIND_TDC


class NeuralN(NJoint):
    """rct1, rct2, fel1, nn-fb for n joints (options: eta, alpha, hidden, taps, init, seed,
    signal_scale).

    ``signal_scale`` (n values, default 1): the training signal of joint i is
    ``signal_scale[i] * v_i``. With the inertia-scaled gains of :func:`scaled_gains`
    (K = k m_i) pass 1 / m_i to rct1 and rct2 (:func:`scaled_setup` does; fel1 and nn-fb
    take 1, see there): v_i / m_i is the thesis's v of a joint
    of unit inertia under the thesis's own gains, so the learning loop of every joint has the
    gain the thesis's eta was chosen for, whatever the joint's inertia (without it the learning
    gain of joint i grows with m_i: 150x apart between the Panda's shoulder and wrist)."""

    kind = KIND_NN

    def __init__(self, model, gains, period, scheme: str, *, eta=None, alpha=0.9, hidden=6,
                 taps=3, init="zero", seed=0, ct_eval="midpoint", signal_scale=None):
        if scheme not in NEURAL:
            raise ConfigError("controller", scheme, "one of " + ", ".join(NEURAL))
        self.name = scheme
        super().__init__(model, gains, period, ct_eval)
        spec = self.spec = SCHEMES[scheme]
        self.eta = check_range("eta", spec.eta if eta is None else eta, 0.0, 10.0)
        self.alpha_ = self.alpha = check_range("alpha", alpha, 0.0, 1.0, hi_open=True)
        if int(hidden) != hidden or not 1 <= hidden <= 256:
            raise ConfigError("hidden", hidden, "an integer in [1, 256]")
        if int(taps) != taps or not 1 <= taps <= 16:
            raise ConfigError("taps", taps, "an integer in [1, 16]")
        if init not in INITS:
            raise ConfigError("init", init, " or ".join(INITS))
        n = self.n
        sc = np.ones(n) if signal_scale is None else np.array(
            np.broadcast_to(np.asarray(signal_scale, float), (n,)))
        if not (np.all(np.isfinite(sc)) and np.all(sc > 0)):
            raise ConfigError("signal_scale", sc.tolist(), f"{n} finite numbers > 0")
        self.signal_scale = sc
        self.taps = int(taps)
        self.net = Network(n * self.taps, int(hidden), n, init=init, seed=seed)
        self.init, self.seed = init, seed
        self._x = np.zeros(n * self.taps, np.float32)
        self._e = np.zeros(n, np.float32)
        self._phi = np.zeros(n, np.float32)
        self._hist = RingBuffer(self.taps, n)
        for k in ("_phi_prev", "_qr", "_qdr", "_qddr", "_qr_prev"):
            setattr(self, k, np.zeros(n))
        self.phi_min, self.phi_max = np.full(n, np.inf), np.full(n, -np.inf)
        self._codes = {"base": 1 if spec.base.startswith("ct") else 0,
                       "place": {"ref": 0, "u": 1, "tau": 2}[spec.place],
                       "sig": {"v_pd": 1, "v": 2}[spec.signal],
                       "inp": {"qd_hist": 0, "q_hist": 1}[spec.inputs],
                       "fdv": int(spec.fd_velocity), "fdr": int(spec.fd_reference)}

    def _table(self):
        t = super()._table()
        mem, n_in, n_h, n_out, n_r = self.net._packed
        t.put(S_MEM, mem, np.float32)
        for slot, v in ((S_NIN, n_in), (S_NH, n_h), (S_NOUT, n_out), (S_NR, n_r),
                        (S_TAPS, self.taps)):
            t.put_int(slot, v)
        t.put(S_HBUF, self._hist._buf, np.float64, (self.taps, self.n))
        t.put(S_HIDX, self._hist._idx, np.int64, (3,))
        t.put(S_X, self._x, np.float32)
        t.put(S_E, self._e, np.float32)
        t.put(S_PHI, self._phi, np.float32)
        for slot, a in ((S_PHIP, self._phi_prev), (S_QR, self._qr), (S_QDR, self._qdr),
                        (S_QDDR, self._qddr), (S_QRP, self._qr_prev), (S_PMIN, self.phi_min),
                        (S_PMAX, self.phi_max), (S_SCALE, self.signal_scale)):
            t.put(slot, a, np.float64, (self.n,))
        c = self._codes
        for slot, key in ((S_BASE, "base"), (S_PLACE, "place"), (S_SIG, "sig"), (S_INP, "inp"),
                          (S_FDV, "fdv"), (S_FDR, "fdr")):
            t.put_int(slot, c[key])
        return t

    def __setstate__(self, d):
        self.__dict__.update(d)

    def reset(self, meas, ref):
        super().reset(meas, ref)
        self.net.reset()
        self._hist.fill(ref.q if self.spec.inputs == "qd_hist" else meas.q)
        self._phi_prev[:] = 0.0
        self.phi_min[:] = np.inf
        self.phi_max[:] = -np.inf

    def _eta(self):
        primed = self.net._primed
        self.net._primed = True
        return (self.eta if self._have else 0.0), primed

    def diagnostics(self):
        return {"eta": self.eta, "alpha": self.alpha, "hidden": self.net.n_hidden,
                "inputs": self.spec.inputs, "taps": self.taps, "init": self.init,
                "weight_norm": float(self.net.weight_norm()),
                "phi_min": float(self.phi_min.min()), "phi_max": float(self.phi_max.max())}


def make(name: str, model, gains, period, **options) -> Controller:
    """An n-joint controller by name (one of :data:`NAMES`)."""
    if name in NEURAL:
        return NeuralN(model, gains, period, name, **options)
    classes = {"pd": PDN, "ct": ComputedTorqueN, "tdc": TimeDelayN}
    if name not in classes:
        raise ConfigError("controller", name, "one of " + ", ".join(NAMES) + " (n-joint arm)")
    if name == "pd" and "ct_eval" in options:
        options = {k: v for k, v in options.items() if k != "ct_eval"}
    return classes[name](model, gains, period, **options)


#: the schemes whose gains act on an acceleration (U = qdd_d + K_D E' + K_P E through the model)
ACCELERATION_GAINS = ("ct", "tdc", "nn-fb")


def scaled_setup(model, q0, kp: float = 625.0, kd: float = 50.0, name: str = "pd"):
    """(gains, signal_scale) for scheme ``name`` with ``kp``, ``kd`` per unit joint inertia.

    Gains: torque-level schemes (pd, rct1, rct2, fel1) :func:`scaled_gains` (K = k m_i);
    :data:`ACCELERATION_GAINS` K = k (their gains multiply an acceleration the model turns into
    torque: already per unit inertia).

    ``signal_scale`` makes every joint's learning loop have the same gain: the training signal
    is v_PD,i ~ m_i (torque) and what the network's output does to joint i's acceleration is
    kp phi_i for a reference offset (rct1, rct2: PD gain k m_i over inertia m_i), phi_i / m_i
    for a torque (fel1) and phi_i for an acceleration (nn-fb, with v an acceleration). So
    1 / m_i for rct1 and rct2, 1 otherwise (fel1 with 1 / m_i diverges on the Panda, whose
    wrist is 150x lighter than its shoulder)."""
    if name in ACCELERATION_GAINS:
        return Gains.of(kp, kd, model.n), np.ones(model.n)
    g = scaled_gains(model, q0, kp, kd)
    if name in ("rct1", "rct2"):
        return g, 1.0 / np.diag(model.inertia(q0))
    return g, np.ones(model.n)


def scaled_gains(model, q0, kp: float = 625.0, kd: float = 50.0) -> Gains:
    """K_P = kp m_i, K_D = kd m_i, m_i = M_ii(q0) of the nominal model: the thesis's gains per
    unit of joint inertia, so every joint gets the same bandwidth (sqrt(kp) rad/s; 625 and 50:
    25 rad/s, critically damped). Unscaled gains would make the Panda's wrist (0.005 kg m^2)
    unstable at any sampling period the thesis uses."""
    m = np.diag(model.inertia(q0))
    return Gains.of(kp * m, kd * m, model.n)
