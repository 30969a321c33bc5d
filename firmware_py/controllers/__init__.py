"""Controllers by name: every scheme of the thesis behind one interface (:mod:`.base`)."""
from __future__ import annotations

from firmware_py.controllers.base import (Controller, Gains, Measurement, Reference,
                                          GAIN_PRESETS, gains_preset)
from firmware_py.controllers.computed_torque import ComputedTorque
from firmware_py.controllers.craig import CraigAdaptive
from firmware_py.controllers.pd import PD
from firmware_py.controllers.time_delay import TimeDelayControl
from firmware_py.errors import ConfigError

# name -> (class, chapter whose conventions apply: reference q_f (4) or q_d (5) in the metrics)
CONTROLLERS: dict[str, tuple[type, int]] = {
    "pd": (PD, 5),
    "ct": (ComputedTorque, 4),
    "tdc": (TimeDelayControl, 4),
    "craig": (CraigAdaptive, 4),
}


from firmware_py.controllers.neural import SCHEMES, scheme_factory  # noqa: E402

for _spec in SCHEMES.values():
    CONTROLLERS[_spec.name] = (scheme_factory(_spec), _spec.chapter)

from firmware_py.controllers.background import DirectInverse, IndirectInverse  # noqa: E402

CONTROLLERS["direct-inverse"] = (DirectInverse, 5)
CONTROLLERS["indirect-inverse"] = (IndirectInverse, 5)


def register(name: str, cls: type, chapter: int) -> None:
    CONTROLLERS[name] = (cls, chapter)


def make(name: str, model, gains, period, **options) -> Controller:
    if name not in CONTROLLERS:
        raise ConfigError("controller", name, "one of " + ", ".join(sorted(CONTROLLERS)))
    cls, _ = CONTROLLERS[name]
    return cls(model, gains, period, **options)


__all__ = ["Controller", "Gains", "Measurement", "Reference", "GAIN_PRESETS", "gains_preset",
           "CONTROLLERS", "make", "register", "PD", "ComputedTorque", "TimeDelayControl",
           "CraigAdaptive"]
