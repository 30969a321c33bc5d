"""The arms shipped with firmware_py, by name, and what their "true" plants add.

``puma3``: the thesis's 3-link arm (its closed form in firmware_py/model is what the 3-link path
runs; this URDF equals it to 1e-12). ``puma560``: the 6-DoF PUMA 560 of Corke's Robotics Toolbox.
``panda``: the 7-DoF Franka Emika Panda with Gaz et al.'s identified parameters. Each URDF cites
its sources. :data:`UNCERTAINTY` is the payload and friction the true plant has and the nominal
model (the URDF) lacks, as the thesis's 10 kg and 5 sgn(qd) + 8 qd are for the 3-link arm.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np

from firmware_py.errors import ConfigError

ROBOTS = ("puma3", "puma560", "panda")


@dataclass(frozen=True)
class Uncertainty:
    """What the true plant has beyond the nominal URDF model.

    ``payload`` kg, a point mass at the tip frame's origin. Friction per joint:
    ``coulomb * (tanh((qd + offset) / width) - tanh(offset / width)) + viscous * qd``; a
    ``width`` of 0 means the plant's own smoothing (hil/plant_n.py, v_eps)."""

    payload: float
    coulomb: tuple
    viscous: tuple
    width: tuple
    offset: tuple
    source: str


def _panda():
    fc1 = (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489)
    fc2 = (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336)
    fc3 = (0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526)
    return Uncertainty(3.0, tuple(a / 2 for a in fc1), (0.0,) * 7, tuple(2.0 / b for b in fc2),
                       fc3, "rated payload 3 kg; friction: Gaz et al. 2019 (panda.urdf)")


UNCERTAINTY = {
    # the thesis's: 10 kg at the tip, 5 sgn(qd) + 8 qd on each joint (SPEC.md section 1)
    "puma3": Uncertainty(10.0, (5.0,) * 3, (8.0,) * 3, (0.0,) * 3, (0.0,) * 3,
                         "thesis: 10 kg payload, 5 sgn(qd) + 8 qd"),
    # rated payload 2.5 kg; the toolbox's friction reflected to the joints (puma560.urdf)
    "puma560": None,
    "panda": _panda(),
}


def urdf_text(name: str) -> str:
    if name not in ROBOTS:
        raise ConfigError("robot", name, "one of " + ", ".join(ROBOTS) + " (or a URDF file)")
    return resources.files(__name__).joinpath(f"{name}.urdf").read_text(encoding="utf-8")


def arm(name: str):
    """The :class:`~firmware_py.model.urdf.Arm` of a shipped robot (needs Pinocchio)."""
    from firmware_py.model import urdf
    return urdf.from_xml(urdf_text(name))


def uncertainty(name: str, arm_=None) -> Uncertainty:
    """The true plant's payload and friction for a shipped robot; for ``puma560`` the URDF's
    own <dynamics> friction (the toolbox's, reflected to the joints) and 2.5 kg."""
    if name not in ROBOTS:
        raise ConfigError("robot", name, "one of " + ", ".join(ROBOTS))
    u = UNCERTAINTY[name]
    if u is None:
        a = arm_ if arm_ is not None else arm(name)
        u = Uncertainty(2.5, tuple(float(x) for x in a.coulomb),
                        tuple(float(x) for x in a.viscous), (0.0,) * a.n, (0.0,) * a.n,
                        "rated payload 2.5 kg; friction: Corke's toolbox (puma560.urdf)")
    return u


def default_uncertainty(arm_) -> Uncertainty:
    """For a user's URDF: no payload, the URDF's <dynamics> friction."""
    n = arm_.n
    return Uncertainty(0.0, tuple(np.asarray(arm_.coulomb, float)),
                       tuple(np.asarray(arm_.viscous, float)), (0.0,) * n, (0.0,) * n,
                       "the URDF's <dynamics> friction, no payload")
