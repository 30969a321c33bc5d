"""The controller interface every scheme implements (ros2_control's update(), libfranka's callback).

A controller owns parameters (model, gains: fixed after construction), state (what it learns or
remembers: changed by ``update``) and workspace (scratch arrays): all allocated in ``__init__``.
``update(t, period, meas, ref, tau_out)`` writes the joint torque into ``tau_out`` and must not
allocate; it knows nothing of transports.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from firmware_py.errors import ConfigError, check_positive
from firmware_py.model import RobotModel


class Measurement:
    """What the drivers read this cycle (preallocated, overwritten in place); ``n`` joints."""

    def __init__(self, n: int = 3):
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.wrench = np.zeros(6)
        self.seq = -1


class Reference:
    """What the trajectory asks for this cycle (joint space, ``n`` joints; Cartesian and force
    where used)."""

    def __init__(self, n: int = 3):
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.qdd = np.zeros(n)
        self.x = np.zeros(3)
        self.xd = np.zeros(3)
        self.xdd = np.zeros(3)
        self.f = np.zeros(3)


#: gain sanity bounds (:meth:`Gains.of`): the largest gains in use are K_P = 1e4, K_D = 500
KP_MAX = 1e6
KD_MAX = 1e5


@dataclass(frozen=True)
class Gains:
    """Diagonal PD gains K_P, K_D (one value per joint)."""

    kp: np.ndarray
    kd: np.ndarray

    @staticmethod
    def of(kp, kd, n: int = 3) -> "Gains":
        """Sanity range: 0 < K_P <= KP_MAX, 0 < K_D <= KD_MAX (every gain set of the thesis and
        of the Cartesian schemes lies far inside; 1e300 is a typo, not a gain)."""
        kp_a = np.broadcast_to(np.asarray(kp, dtype=float), (n,)).copy()
        kd_a = np.broadcast_to(np.asarray(kd, dtype=float), (n,)).copy()
        for name, a, hi in (("kp", kp_a, KP_MAX), ("kd", kd_a, KD_MAX)):
            for v in a:
                check_positive(name, v)
                if v > hi:
                    raise ConfigError(name, float(v), f"a finite number in (0, {hi:g}]")
        kp_a.flags.writeable = False
        kd_a.flags.writeable = False
        return Gains(kp_a, kd_a)



# Gain sets of the thesis (SPEC.md section 4).
GAIN_PRESETS = {
    "ch4": (100.0, 20.0),       # K_P = 100 I, K_D = 20 I (critically damped, Ch. 4)
    "high": (625.0, 50.0),
    "low": (25.0, 10.0),
    "ch5": (500.0, 200.0),      # Ch. 5.5-5.6
    "ch5-low": (50.0, 20.0),
}


def gains_preset(name: str) -> Gains:
    if name not in GAIN_PRESETS:
        raise ConfigError("gains", name, "one of " + ", ".join(GAIN_PRESETS))
    return Gains.of(*GAIN_PRESETS[name])


class Controller(abc.ABC):
    """Base of every scheme. Subclasses set ``name`` and implement ``update``."""

    name = "base"

    def __init__(self, model: RobotModel, gains: Gains, period: float):
        self.model = model
        self.gains = gains
        self.period = check_positive("period", period)

    # The fused compiled step (firmware_py.rt.ptr.FusedStep) or None (the reference update).
    # A step with its own ``update(t, period, meas, ref, tau_out)`` is bound as the instance's
    # ``update`` when the class's update is marked ``binds_fast`` (a subclass that overrides
    # update is never bypassed): the caller reaches the compiled call through one Python frame,
    # not two. Setting ``_fast`` (None, or another step) re-binds, so toggling stays one line.
    @property
    def _fast(self):
        return self.__dict__.get("_fast_step")

    @_fast.setter
    def _fast(self, step) -> None:
        d = self.__dict__
        d["_fast_step"] = step
        bound = getattr(step, "update", None)
        if bound is None or not getattr(type(self).update, "binds_fast", False):
            d.pop("update", None)
        else:
            d["update"] = bound

    def reset(self, meas: Measurement, ref: Reference) -> None:
        """Clear the state before the first cycle (called with the first sample)."""

    def learned(self) -> tuple:
        """The arrays holding what the controller learned on line (network weights, adaptive
        estimates): kept by :meth:`restart`. Default: the network's weights, if it has one."""
        net = getattr(self, "net", None)
        return () if net is None else (net.state.theta,)

    def restart(self, meas: Measurement, ref: Reference) -> None:
        """Resume after a safe stop: :meth:`reset` (delay lines, momentum, filters start from
        this sample) but keep :meth:`learned`. Not real-time (copies)."""
        keep = [a.copy() for a in self.learned()]
        self.reset(meas, ref)
        for a, k in zip(self.learned(), keep):
            np.copyto(a, k)

    @abc.abstractmethod
    def update(self, t: float, period: float, meas: Measurement, ref: Reference,
               tau_out: np.ndarray) -> None:
        """Compute this cycle's joint torque into ``tau_out``."""

    def diagnostics(self) -> dict:
        """Non-real-time summary of the controller's state (for reports)."""
        return {}


class ModelBased(Controller):
    """A scheme built on computed torque with the nominal model (Ch. 4, 6, 8).

    ``ct_eval``: where the model is evaluated for the torque held over the next period:
    "midpoint" (default; the hold interval's midpoint, see kernels.hold_midpoint) or "sample"
    (the literal law at the sampled state, first-order-in-T error).
    """

    def __init__(self, model: RobotModel, gains: Gains, period: float, ct_eval: str = "midpoint"):
        super().__init__(model, gains, period)
        if ct_eval not in ("midpoint", "sample"):
            raise ConfigError("ct_eval", ct_eval, "midpoint or sample")
        self.ct_eval = ct_eval
        self.half_t = 0.5 * self.period if ct_eval == "midpoint" else 0.0
        self._qm = np.zeros(3)
        self._vm = np.zeros(3)
        self._u = np.zeros(3)
