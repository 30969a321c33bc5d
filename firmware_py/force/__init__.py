"""Force control (Ch. 7, 8.2): the controllers by name, with the thesis's default gains.

FORCE_CONTROLLERS: name -> (class, fixed options, default (kp, kd) per task-frame axis
[n, t1, t2], default options). Construction: ``make(name, model, period, task, **options)``.
"""
from __future__ import annotations

from firmware_py.controllers.base import Gains
from firmware_py.errors import ConfigError
from firmware_py.force.controllers import (HybridForce, NonlinearImpedance, PositionImpedance,
                                           RobustAdaptiveImpedance, SimpleRobustNN,
                                           TorqueImpedance)

FORCE_CONTROLLERS: dict = {
    # name: (class, fixed options, (K_P, K_D), defaults, title)
    "hybrid": (HybridForce, {}, ((100, 100, 100), (20, 20, 20)), {"ke_hat": 1000.0},
               "hybrid position/force control (7.2-7.7)"),
    "tbic": (TorqueImpedance, {}, ((100, 100, 100), (60, 20, 20)), {},
             "torque-based impedance control (7.8-7.11), x_r from the sensed force (7.29)"),
    "tbnnic": (TorqueImpedance, {"nn": True}, ((100, 100, 100), (60, 20, 20)), {"eta": 0.08},
               "torque-based NN impedance control TBNNIC (7.30-7.42)"),
    "pbic": (PositionImpedance, {}, ((100, 100, 100), (70, 20, 20)), {},
             "position-based impedance control (7.12-7.21)"),
    "pbnnic": (PositionImpedance, {"nn": True}, ((100, 100, 100), (70, 20, 20)),
               {"eta": 0.0001}, "position-based NN impedance control PBNNIC (7.44-7.50)"),
    "nlimp": (NonlinearImpedance, {}, ((500, 100, 100), (200, 20, 20)), {"eta": 0.01},
              "nonlinear impedance with NN, switching training signals (7.60-7.67)"),
    "srnn": (SimpleRobustNN, {}, ((100, 100, 100), (60, 40, 40)),
             {"eta": 0.01, "kd_contact": (400, 40, 40)},
             "simple robust NN force control (7.87-7.92)"),
    "raic": (RobustAdaptiveImpedance, {}, ((300, 100, 300), (500, 40, 500)), {"eta": 0.0},
             "robust adaptive impedance, time-delay inner loop (8.11-8.18, 8.35-8.42)"),
}


def make(name: str, model, period: float, task, gains=None, **options):
    if name not in FORCE_CONTROLLERS:
        raise ConfigError("controller", name, "one of " + ", ".join(sorted(FORCE_CONTROLLERS)))
    cls, fixed, (kp, kd), defaults, _ = FORCE_CONTROLLERS[name]
    opts = dict(defaults)
    opts.update(options)
    opts.update(fixed)
    gains = gains or Gains.of(kp, kd)
    return cls(model, gains, period, task=task, **opts)


__all__ = ["FORCE_CONTROLLERS", "make", "HybridForce", "TorqueImpedance", "PositionImpedance",
           "NonlinearImpedance", "SimpleRobustNN", "RobustAdaptiveImpedance"]
