"""The thesis's on-line neural compensators (Ch. 3-5) as one configurable controller.

Every scheme is a :class:`SchemeSpec`: which base law (computed torque at q or q_d, or PD),
where the network output enters (the servo input U, the torque, or the reference trajectory),
which training signal drives back-propagation, and what the network sees. One code path runs
them all; a scheme is data, not a fork.

Per cycle (allocation-free): errors and the training signal from this cycle's measurement;
one compiled call updates the weights at the previous cycle's activations (the output that
produced this error) and runs the forward pass on the new inputs (Network.update_forward);
then the torque is formed with the new compensation.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from firmware_py.controllers.base import ModelBased
from firmware_py.controllers import fast_rct
from firmware_py.controllers.kernels import (ct_torque_at, delayed_model_torque, pd_torque)
from firmware_py.errors import ConfigError, check_range
from firmware_py.nn.network import INITS, Network
from firmware_py.rt.ring import RingBuffer

INPUTS = ("qd_hist", "q_hist", "qd_derivs", "q_derivs", "q_vel", "qd_vel")
# "jp_product": J_p E of (4.42)/(5.30) read as the product, [v/K_P; v/K_D; v] (2 groups:
# [v_PD/K_P; v_PD/K_D]), the default of the Jacobian schemes; "jacobian": the earlier reading
# J_p^T E (weights e'' by K_P), kept by name (docs/schemes.md, "Readings").
SIGNALS = ("v", "v_pd", "v_p", "jacobian", "ishiguro", "jp_product")
# When the cycle's back-propagation step runs (issue 17, reading (k); docs/schemes.md):
# "update_first" (default): v(t) updates the weights at the previous cycle's activations (the
# output that produced it), then the forward pass gives Phi(t) with the new weights;
# "forward_first": (4.23-4.28) with every quantity at t: the forward pass at x(t) with the weights
# so far gives Phi(t), then v(t) updates the weights at this forward pass's y_j(t), x_i(t); the
# update acts from the next cycle (one sample more in the learning loop);
# "current_then_forward": as "forward_first", then a second forward pass gives Phi(t) with the
# updated weights (the gradient at this sample, no extra sample in the loop).
BP_ORDERS = ("update_first", "forward_first", "current_then_forward")


@dataclass(frozen=True)
class SchemeSpec:
    name: str
    title: str
    equations: str
    chapter: int              # 4: computed-torque base, metric vs q_f; 5: PD base, metric vs q_d
    base: str                 # "ct" (model at q), "ct_desired" (model at q_d, 4.12), "pd"
    place: str                # "u" | "tau" | "tau_pd" | "ref"
    groups: tuple = ("p",)    # place == "ref": reference corrections phi_p, phi_d, phi_a
    ref_mode: str = "add"     # "add": q_r = q_d + phi_p ...; "replace": q_r = phi_p ...
    fd_velocity: bool = False  # qd_r correction = finite difference of phi_p (RCT I, 5.10)
    fd_accel: bool = False    # qdd_r correction = finite difference of phi_d (Scheme C, 4.45)
    fd_reference: bool = False  # qd_r = finite difference of q_r itself (RCT II, 5.19)
    signal: str = "v"         # training signal (see _signal)
    inputs: str = "qd_hist"
    eta: float = 0.01         # default update rate (thesis value where it gives one)
    grad_gain: str = "unit"   # "unit": back-propagate v itself; "pd": through K_P + K_D/T (FEL II)
    bound: float = 0.0        # Ishiguro's output bound BR (0: none)
    bp_order: str = "update_first"  # BP_ORDERS (issue 17, reading (k)); the fused step: default only


#: the sampling period the thesis's update rates are printed for
THESIS_PERIOD = 0.005


#: below the thesis's period, the differenced schemes' eta is the thesis's times
#: DELAY_MARGIN * (T / 5 ms)^2 (default_eta)
DELAY_MARGIN = 0.5


def default_eta(spec: "SchemeSpec", period: float) -> float:
    """The scheme's default update rate at ``period``: the thesis's, except for the schemes
    whose reference correction is differenced at T (RCT I's qd_r = FD(phi), RCT II's
    qd_r = FD(q_r)). Their learning loop's gain goes as 1 / T (T / 5 ms keeps it; RCT I at
    1 kHz 1.6e-4, stable only while a sample acts at once), and on a drive a sample acts up to a
    period later (at 1 kHz over CAN, one period: docs/protocols.md), which the differenced path
    tolerates only at a rate smaller again by T / 5 ms: measured RCT I edge at 1 kHz with a
    0.95 ms actuation delay 3.2e-5 (lab.latency.simulate_latency). Below 5 ms the default is
    DELAY_MARGIN (1/2) of that edge: thesis eta * (T / 5 ms)^2 / 2 (RCT I at 1 kHz: 1.6e-5)."""
    if (spec.fd_velocity or spec.fd_reference) and period < THESIS_PERIOD:
        return spec.eta * DELAY_MARGIN * (period / THESIS_PERIOD) ** 2
    return spec.eta


def _s(name, title, eq, ch, base, place, **kw):
    return SchemeSpec(name, title, eq, ch, base, place, **kw)


SCHEMES: dict[str, SchemeSpec] = {s.name: s for s in [
    # Ch. 4, model based: auxiliary compensators (Table 4.1)
    _s("nn-ff", "NN feedforward auxiliary compensator", "(4.12), v (4.16)", 4, "ct_desired", "u",
       inputs="qd_hist", eta=0.01),
    _s("nn-fb", "NN feedback auxiliary compensator", "(4.13), v (4.16)", 4, "ct", "u",
       inputs="q_hist", eta=0.01),
    # Ishiguro's network sees [q, qd, qdd] (qdd by finite difference): the thesis blames its
    # poor performance on "using accelerations as neural network controller inputs" (8.1.3).
    # inputs=qd_hist is the earlier reading, kept as an option.
    _s("ishiguro", "Ishiguro's torque-level compensator", "(4.7-4.11)", 4, "ct", "tau",
       signal="ishiguro", inputs="q_derivs", eta=0.01, bound=50.0),
    # Ch. 4.7.1, inverse control, Jacobian approach (J_p of 4.43)
    _s("inv-a", "Inverse control Scheme A (NN generates q_r, qd_r, qdd_r)", "(4.32-4.44)", 4,
       "ct", "ref", groups=("p", "d", "a"), ref_mode="replace", signal="jp_product",
       inputs="qd_derivs", eta=0.006),
    _s("inv-b", "Inverse control Scheme B (NN corrects q_d, qd_d, qdd_d)", "(4.36-4.44)", 4,
       "ct", "ref", groups=("p", "d", "a"), signal="jp_product", inputs="qd_derivs", eta=0.06),
    _s("inv-c", "Inverse control Scheme C (phi_a by finite difference)", "(4.45-4.46)", 4,
       "ct", "ref", groups=("p", "d"), fd_accel=True, signal="jp_product", inputs="qd_derivs",
       eta=0.05),
    # Ch. 4.7.2, feedback-error approach (no Jacobian); fe-a is the model-based RCT (Table 4.7)
    _s("fe-a", "Feedback-error Scheme A (model-based RCT)", "(4.50-4.52), v", 4, "ct", "ref",
       groups=("p", "d", "a"), signal="v", inputs="qd_derivs", eta=0.0001),
    _s("fe-b", "Feedback-error Scheme B", "(4.53-4.54)", 4, "ct", "ref", groups=("p", "d"),
       signal="v", inputs="qd_derivs", eta=0.0002),
    _s("fe-c", "Feedback-error Scheme C", "(4.55-4.56)", 4, "ct", "ref", groups=("p",),
       signal="v", inputs="qd_derivs", eta=0.00001),
    # Ch. 5, no model (PD base)
    _s("fel1", "Feedback-error learning I (torque level)", "(5.5-5.8)", 5, "pd", "tau",
       signal="v_pd", eta=0.0008),
    # FEL II (Fig. 5.4): two output groups phi_p, phi_d multiplied by K_P, K_D, trained on v_PD
    # like the other v-schemes: PD + K_P phi_p + K_D phi_d, the same arithmetic as PD on
    # q_d + phi_p, qd_d + phi_d. fel2-fd is the earlier reading (K_P phi + K_D FD(phi) through a
    # (K_P + K_D / T) gradient: RCT I in discrete time), kept by name.
    _s("fel2", "Feedback-error learning II (outputs phi_p, phi_d through K_P, K_D)", "Fig. 5.4",
       5, "pd", "ref", groups=("p", "d"), signal="v_pd", eta=0.000003),
    _s("fel2-fd", "FEL II read as K_P phi + K_D d(phi)/dt (RCT I in discrete time)", "Fig. 5.4",
       5, "pd", "tau_pd", signal="v_pd", eta=0.000003, grad_gain="pd"),
    _s("rct1", "Reference compensation technique I", "(5.9-5.16)", 5, "pd", "ref",
       groups=("p",), fd_velocity=True, signal="v_pd", eta=0.0008),
    _s("rct2", "Reference compensation technique II (position only, qd_r by finite difference)",
       "(5.17-5.20), Fig. 5.3", 5, "pd", "ref", groups=("p",), fd_reference=True,
       signal="v_pd", eta=0.0002),
    _s("rct2-pos", "RCT II read literally: qd_r = qd_d, no velocity compensation", "(5.17-5.18)",
       5, "pd", "ref", groups=("p",), signal="v_pd", eta=0.000002),
    _s("pre1", "Prefilter Scheme I (NN generates q_r, qd_r)", "(5.22-5.25), J_p (5.31)", 5, "pd",
       "ref", groups=("p", "d"), ref_mode="replace", signal="jp_product", eta=0.01),
    _s("pre2", "Prefilter Scheme II (NN corrects q_d, qd_d)", "(5.26-5.33)", 5, "pd", "ref",
       groups=("p", "d"), signal="jp_product", eta=0.009),
]}


class NeuralScheme(ModelBased):
    """One thesis scheme (``spec``) on a two-layer float32 network trained on line.

    Options: eta (update rate), alpha (momentum, 0.9), hidden (n_H, 6), inputs (see INPUTS),
    taps (history length of *_hist inputs, 3), init ("zero" | "uniform"), seed, recurrent
    (diagonal recurrent network of 2.2.2), signal (override the training signal, e.g. v_pd or
    v_p for Table 4.7), bound (Ishiguro's BR), bp_order (BP_ORDERS: when the update runs).
    """

    def __init__(self, model, gains, period, spec: SchemeSpec, *, eta=None, alpha=0.9, hidden=6,
                 inputs=None, taps=3, init="zero", seed=0, recurrent=False, signal=None,
                 bound=None, ct_eval="midpoint", bp_order=None):
        super().__init__(model, gains, period, ct_eval)
        self._hot = np.zeros(3)          # [have_prev, eta, alpha]: read by the fused step
        if signal is not None:
            if signal not in SIGNALS:
                raise ConfigError("signal", signal, "one of " + ", ".join(SIGNALS))
            spec = replace(spec, signal=signal)
        if inputs is not None:
            if inputs not in INPUTS:
                raise ConfigError("inputs", inputs, "one of " + ", ".join(INPUTS))
            spec = replace(spec, inputs=inputs)
        if bound is not None:
            spec = replace(spec, bound=check_range("bound", bound, 0.0, 1e6))
        if bp_order is not None:
            if bp_order not in BP_ORDERS:
                raise ConfigError("bp_order", bp_order, "one of " + ", ".join(BP_ORDERS))
            spec = replace(spec, bp_order=bp_order)
        self.spec = spec
        self.name = spec.name
        self.eta = check_range("eta", default_eta(spec, period) if eta is None else eta, 0.0,
                               10.0)
        self.alpha = check_range("alpha", alpha, 0.0, 1.0, hi_open=True)
        if int(hidden) != hidden or not 1 <= hidden <= 256:
            raise ConfigError("hidden", hidden, "an integer in [1, 256]")
        if int(taps) != taps or not 1 <= taps <= 16:
            raise ConfigError("taps", taps, "an integer in [1, 16]")
        if init not in INITS:
            raise ConfigError("init", init, "one of " + ", ".join(INITS))
        self.taps = int(taps) if spec.inputs in ("qd_hist", "q_hist") else 1
        n_in = {"qd_hist": 3 * self.taps, "q_hist": 3 * self.taps, "qd_derivs": 9,
                "q_derivs": 9, "q_vel": 6, "qd_vel": 6}[spec.inputs]
        n_out = 3 * len(spec.groups) if spec.place == "ref" else 3
        self.net = Network(n_in, int(hidden), n_out, recurrent=bool(recurrent), init=init,
                           seed=seed)
        self.init, self.seed = init, seed
        # workspace (float32 where it meets the network)
        self._x = np.zeros(n_in, np.float32)
        self._phi = np.zeros(n_out, np.float32)
        self._e = np.zeros(n_out, np.float32)
        self._hist = RingBuffer(self.taps, 3)
        self._a = np.zeros(3)            # measured mean acceleration over the last period
        self._qd_prev = np.zeros(3)
        self._q_prev = np.zeros(3)
        self._tau_prev = np.zeros(3)
        self._tn_prev = np.zeros(3)      # Ishiguro: previous (bounded) network torque
        self._phi_prev = np.zeros(n_out)  # for finite differences of phi
        self._have_prev = False
        self._eps = np.zeros((3, 3))     # rows: e, e', e'' (desired - actual)
        self._v = np.zeros(3)
        self._c = np.zeros(3)            # compensation in physical units (float64)
        self._qr = np.zeros(3)
        self._qdr = np.zeros(3)
        self._qddr = np.zeros(3)
        self._qr_prev = np.zeros(3)
        self._w3 = np.zeros(3)
        self._tm = np.zeros(3)
        self.phi_min = np.full(n_out, np.inf)
        self.phi_max = np.full(n_out, -np.inf)
        kp, kd, T = self.gains.kp, self.gains.kd, self.period
        # J_p of (4.43) / (5.31) applied to [e, e', e''], giving the phi_p, phi_d, phi_a errors:
        # "jp_product" J_p E = [v/K_P; v/K_D; v], "jacobian" J_p^T E (the earlier reading).
        self._jp = np.zeros((3, 3, 3))   # [group, error order, joint]
        if spec.signal == "jp_product":
            self._jp[0] = [np.ones(3), kd / kp, 1 / kp]
            self._jp[1] = [kp / kd, np.ones(3), 1 / kd]
            self._jp[2] = [kp, kd, np.ones(3)]
        else:
            self._jp[0] = [np.ones(3), kp / kd, kp]
            self._jp[1] = [kd / kp, np.ones(3), kd]
            self._jp[2] = [1 / kp, 1 / kd, np.ones(3)]
        self._grad_pd = (kp + kd / T) if spec.grad_gain == "pd" else np.ones(3)
        # fused compiled cycle for the specs fast_rct implements (None: the generic path below)
        self._fast = fast_rct.attach(self)

    # per-cycle scalars kept in memory, so the fused step (fast_rct) reads them in compiled code
    # and its call passes only the table address
    @property
    def eta(self) -> float:
        return self._hot.item(1)

    @eta.setter
    def eta(self, value) -> None:
        self._hot[1] = value

    @property
    def alpha(self) -> float:
        return self._hot.item(2)

    @alpha.setter
    def alpha(self, value) -> None:
        self._hot[2] = value

    @property
    def _have_prev(self) -> bool:
        return self._hot.item(0) != 0.0

    @_have_prev.setter
    def _have_prev(self, value) -> None:
        self._hot[0] = 1.0 if value else 0.0

    # -- helpers ---------------------------------------------------------------------------------
    def reset(self, meas, ref):
        self.net.reset()
        self._hist.fill(ref.q if self.spec.inputs == "qd_hist" else meas.q)
        self._have_prev = False
        self._phi_prev[:] = 0.0
        self._tn_prev[:] = 0.0
        self.phi_min[:] = np.inf
        self.phi_max[:] = -np.inf

    def _inputs(self, meas, ref):
        s = self.spec.inputs
        x = self._x
        if s == "qd_hist" or s == "q_hist":
            self._hist.push(ref.q if s == "qd_hist" else meas.q)
            self._hist.history(x)
        elif s == "qd_derivs":
            x[0:3], x[3:6], x[6:9] = ref.q, ref.qd, ref.qdd
        elif s == "q_derivs":
            x[0:3], x[3:6], x[6:9] = meas.q, meas.qd, self._a
        elif s == "qd_vel":
            x[0:3], x[3:6] = ref.q, ref.qd
        else:
            x[0:3], x[3:6] = meas.q, meas.qd

    def _signal(self, meas, ref):
        """Error vector ``self._e`` the network is trained on (dJ/dphi with the sign flipped)."""
        spec, kp, kd = self.spec, self.gains.kp, self.gains.kd
        eps, v, e = self._eps, self._v, self._e
        np.subtract(ref.q, meas.q, out=eps[0])
        np.subtract(ref.qd, meas.qd, out=eps[1])
        np.subtract(ref.qdd, self._a, out=eps[2])
        sig = spec.signal
        if sig == "ishiguro":
            # tau_e = (tau - tau_m) - tau_n at t - T (4.9): the torque the model missed
            np.subtract(self._tau_prev, self._tm, out=v)
            np.subtract(v, self._tn_prev, out=v)
            e[:] = v
            return
        if sig == "jacobian" or sig == "jp_product":
            # J_p E or J_p^T E (4.42, 5.30); two-group schemes use the e, e' block only
            g = len(spec.groups)
            orders = 3 if g == 3 else 2
            for gi in range(g):
                v[:] = 0.0
                for o in range(orders):
                    np.multiply(self._jp[gi, o], eps[o], out=self._w3)
                    np.add(v, self._w3, out=v)
                e[3 * gi:3 * gi + 3] = v
            return
        # v = e'' + K_D e' + K_P e (4.16); v_PD = K_D e' + K_P e (4.54, 5.7); v_P = K_P e (4.56)
        np.multiply(kp, eps[0], out=v)
        if sig in ("v", "v_pd"):
            np.multiply(kd, eps[1], out=self._w3)
            np.add(v, self._w3, out=v)
        if sig == "v":
            np.add(v, eps[2], out=v)
        np.multiply(v, self._grad_pd, out=v)
        for gi in range(len(self._e) // 3):
            e[3 * gi:3 * gi + 3] = v

    # -- the cycle -------------------------------------------------------------------------------
    def update(self, t, period, meas, ref, tau_out):
        fast = self._fast
        if fast is not None:
            fast(meas, ref, tau_out)
            return
        spec, kp, kd, T = self.spec, self.gains.kp, self.gains.kd, self.period
        th = self.model.theta
        if self._have_prev:
            np.subtract(meas.qd, self._qd_prev, out=self._a)
            np.divide(self._a, T, out=self._a)
            if spec.signal == "ishiguro":
                delayed_model_torque(th, meas.q, meas.qd, self._q_prev, self._qd_prev, T,
                                     self.half_t, self._qm, self._vm, self._w3, self._tm)
        else:
            self._a[:] = ref.qdd
        self._signal(meas, ref)
        self._inputs(meas, ref)
        eta = self.eta if self._have_prev else 0.0
        if spec.bp_order == "update_first":
            self.net.update_forward(self._e, eta, self.alpha, self._x, self._phi)
        else:
            self.net.forward_update(self._x, self._e, eta, self.alpha, self._phi)
            if spec.bp_order == "current_then_forward":   # Phi(t) from the updated weights
                self.net.forward(self._x, self._phi)
        phi = self._phi
        np.minimum(self.phi_min, phi, out=self.phi_min)
        np.maximum(self.phi_max, phi, out=self.phi_max)

        place = spec.place
        c = self._c
        if place == "ref":
            self._reference(ref)
            if spec.base == "pd":
                pd_torque(kp, kd, meas.q, meas.qd, self._qr, self._qdr, tau_out)
            else:
                ct_torque_at(th, kp, kd, meas.q, meas.qd, self._qr, self._qdr, self._qddr,
                             meas.q, meas.qd, self.half_t, self._qm, self._vm, self._u, tau_out)
        elif place == "u":
            c[:] = phi[0:3]
            np.add(ref.qdd, c, out=self._qddr)        # U + Phi = (qdd_d + Phi) + K_D e' + K_P e
            qe, qde = (ref.q, ref.qd) if spec.base == "ct_desired" else (meas.q, meas.qd)
            ct_torque_at(th, kp, kd, meas.q, meas.qd, ref.q, ref.qd, self._qddr, qe, qde,
                         self.half_t, self._qm, self._vm, self._u, tau_out)
        else:
            if spec.base == "pd":
                pd_torque(kp, kd, meas.q, meas.qd, ref.q, ref.qd, tau_out)
            else:
                ct_torque_at(th, kp, kd, meas.q, meas.qd, ref.q, ref.qd, ref.qdd, meas.q,
                             meas.qd, self.half_t, self._qm, self._vm, self._u, tau_out)
            c[:] = phi[0:3]
            if place == "tau":
                if spec.bound > 0.0:
                    np.clip(c, -spec.bound, spec.bound, out=c)
                self._tn_prev[:] = c
            else:   # tau_pd: K_P phi + K_D d(phi)/dt (FEL II)
                np.subtract(c, self._phi_prev[0:3], out=self._w3)
                np.divide(self._w3, T, out=self._w3)
                np.multiply(self._w3, kd, out=self._w3)
                np.multiply(c, kp, out=c)
                np.add(c, self._w3, out=c)
            np.add(tau_out, c, out=tau_out)
        self._phi_prev[:] = phi
        self._tau_prev[:] = tau_out
        self._q_prev[:] = meas.q
        self._qd_prev[:] = meas.qd
        self._have_prev = True

    update.binds_fast = True     # Controller._fast binds the fused step's update

    def _reference(self, ref):
        """q_r, qd_r, qdd_r from the network outputs (Schemes A/B/C, RCT, prefilter)."""
        spec, phi, T = self.spec, self._phi, self.period
        add = spec.ref_mode == "add"
        qr, qdr, qddr, c = self._qr, self._qdr, self._qddr, self._c
        c[:] = phi[0:3]
        np.add(ref.q, c, out=qr) if add else np.copyto(qr, c)
        if "d" in spec.groups:
            c[:] = phi[3:6]
        elif spec.fd_velocity:
            c[:] = phi[0:3]
            np.subtract(c, self._phi_prev[0:3], out=c)
            np.divide(c, T, out=c)
        else:
            c[:] = 0.0
        np.add(ref.qd, c, out=qdr) if add or "d" not in spec.groups else np.copyto(qdr, c)
        if spec.fd_reference:
            if self._have_prev:     # qd_r = (q_r(t) - q_r(t - T)) / T (5.19)
                np.subtract(qr, self._qr_prev, out=qdr)
                np.divide(qdr, T, out=qdr)
            self._qr_prev[:] = qr
        if "a" in spec.groups:
            c[:] = phi[6:9]
        elif spec.fd_accel:
            c[:] = phi[3:6]
            np.subtract(c, self._phi_prev[3:6], out=c)
            np.divide(c, T, out=c)
        else:
            c[:] = 0.0
        if add:
            np.add(ref.qdd, c, out=qddr)
        elif "a" in spec.groups:
            np.copyto(qddr, c)
        else:
            np.add(ref.qdd, c, out=qddr)

    def diagnostics(self):
        return {"eta": self.eta, "alpha": self.alpha, "hidden": self.net.n_hidden,
                "inputs": self.spec.inputs, "taps": self.taps, "init": self.init,
                "signal": self.spec.signal, "weight_norm": float(self.net.weight_norm()),
                "phi_min": float(self.phi_min.min()), "phi_max": float(self.phi_max.max())}


def scheme_factory(spec: SchemeSpec):
    """A constructor with the controller signature (model, gains, period, **options)."""

    def make(model, gains, period, **options):
        return NeuralScheme(model, gains, period, spec, **options)

    make.spec = spec
    return make


#: the schemes that start with the hidden layer off in every limited run (``safe_start``)
SAFE_START_QUIET = frozenset(s.name for s in SCHEMES.values() if s.base == "pd")


def safe_start(name: str, options: dict | None = None) -> dict | None:
    """Controller options with the safe start of scheme ``name`` filled in (what the user gave
    wins): the Ch. 5 model-free schemes (PD base: fel1, fel2, rct1, rct2, rct2-pos, pre1, pre2)
    start with the hidden layer off (``init="quiet"``): at w(0) = 0 every hidden output is 0.5,
    the learning loop's output-space gain is 2.5 I and RCT I's loop is linearly unstable at the
    thesis settings (docs/schemes.md, 'Actuation latency'): its start commands 54 685 N m. The
    quiet start is where the zero start ends up once its hidden layer has saturated (K ~ I). The
    model-based Ch. 4 schemes keep the thesis's zero start (their computed-torque base carries
    the start within the limits; the hidden layer is what they learn with). docs/schemes.md,
    'Safe start', has the measured table."""
    if name not in SAFE_START_QUIET:
        return options
    out = dict(options or {})
    out.setdefault("init", "quiet")
    return out
