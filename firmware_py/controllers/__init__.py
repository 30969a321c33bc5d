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
    """The controller ``name`` for ``model``. A model of the closed-form 3-link arm
    (:class:`~firmware_py.model.RobotModel`) gets the 3-link classes; any other model (an
    n-joint :class:`~firmware_py.model.chain.ChainModel` from a URDF, including the 3-link
    arm's own puma3.urdf) gets the general n-joint law of :mod:`.nlink`, which the 3-link
    fast paths are checked against (tests/test_nlink.py: equal bit for bit for pd, rct1, rct2,
    fel1, to 1e-9 for the model-based ct, tdc, nn-fb)."""
    if name not in CONTROLLERS:
        raise ConfigError("controller", name, "one of " + ", ".join(sorted(CONTROLLERS)))
    if is_chain(model):
        from firmware_py.controllers import nlink

        return nlink.make(name, model, gains, period, **options)
    cls, _ = CONTROLLERS[name]
    return cls(model, gains, period, **options)


def is_chain(model) -> bool:
    """True for an n-joint :class:`~firmware_py.model.chain.ChainModel`, False for the 3-link
    closed form."""
    from firmware_py.model.chain import ChainModel

    return isinstance(model, ChainModel)


__all__ = ["Controller", "Gains", "Measurement", "Reference", "GAIN_PRESETS", "gains_preset",
           "CONTROLLERS", "make", "register", "is_chain", "PD", "ComputedTorque", "TimeDelayControl",
           "CraigAdaptive"]
