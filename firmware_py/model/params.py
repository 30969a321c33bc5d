"""Robot parameters (immutable), after Table B.1 of the thesis.

A :class:`RobotParams` is a value: the nominal model the controllers know and the "true" robot
the plant integrates are two instances of it, never two code paths. Kernels read the packed
float64 vector :attr:`RobotParams.vec` (layout ``P_*`` below) so they can be compiled.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from firmware_py.errors import ConfigError

# Layout of RobotParams.vec (kernels index it with these literal positions).
P_L1, P_L2, P_L3, P_M1, P_M2, P_M3, P_MP, P_I1, P_G = range(9)
P_KC = 9    # Coulomb friction, joints 1..3 at 9, 10, 11
P_KV = 12   # viscous friction, joints 1..3 at 12, 13, 14
P_SIZE = 15


@dataclass(frozen=True)
class RobotParams:
    """Three rotary links of a PUMA 560 (thesis Appendix B, SPEC.md section 1).

    Links 2 and 3 are uniform slender rods; link 1 is a vertical rod on the joint-1 axis and adds
    no inertia about it, so ``link1_inertia`` (rotor plus link inertia about axis 1, kg m^2) is 0 in
    the thesis's model. ``payload`` is a point mass at the tip of link 3. Friction per joint:
    ``coulomb * sgn(qdot) + viscous * qdot``.
    """

    name: str = "puma560-nominal"
    L1: float = 0.673
    L2: float = 0.432
    L3: float = 0.432
    M1: float = 30.0
    M2: float = 15.91
    M3: float = 11.36
    payload: float = 0.0
    link1_inertia: float = 0.0
    g: float = 9.81
    coulomb: tuple = (0.0, 0.0, 0.0)
    viscous: tuple = (0.0, 0.0, 0.0)
    vec: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for f in ("L1", "L2", "L3", "M2", "M3"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"robot.{f}", v, "a finite number > 0")
        for f in ("M1", "payload", "link1_inertia", "g"):
            v = getattr(self, f)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"robot.{f}", v, "a finite number >= 0")
        for f in ("coulomb", "viscous"):
            v = tuple(float(x) for x in getattr(self, f))
            if len(v) != 3 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ConfigError(f"robot.{f}", getattr(self, f), "three finite numbers >= 0")
            object.__setattr__(self, f, v)
        vec = np.empty(P_SIZE)
        vec[:P_KC] = (self.L1, self.L2, self.L3, self.M1, self.M2, self.M3, self.payload,
                      self.link1_inertia, self.g)
        vec[P_KC:P_KV] = self.coulomb
        vec[P_KV:] = self.viscous
        vec.flags.writeable = False
        object.__setattr__(self, "vec", vec)

    def replace(self, **changes) -> "RobotParams":
        return dataclasses.replace(self, **changes)

    def with_payload_friction(self, payload=None, coulomb=None, viscous=None,
                              name: str | None = None) -> "RobotParams":
        """These parameters with an identified tip payload (kg) and friction per joint
        (Coulomb N m, viscous N m s/rad; three values, or one for all joints) put in; ``None``
        keeps the present value. The way a calibration enters the nominal model
        (:meth:`firmware_py.calibration_file.CalibrationFile.robot_params`); invalid values are the same
        named errors as in the constructor."""
        changes = {}
        if payload is not None:
            changes["payload"] = float(payload)
        for f, v in (("coulomb", coulomb), ("viscous", viscous)):
            if v is not None:
                changes[f] = (float(v),) * 3 if isinstance(v, (int, float)) else tuple(v)
        if not changes:
            return self
        return self.replace(name=name or f"{self.name}+identified", **changes)

    @property
    def reach(self) -> float:
        return self.L2 + self.L3

    def lumped(self) -> np.ndarray:
        """Base parameters [A, B, C, G2, G3, I1] in which the dynamics are linear (docs/model.md)."""
        L2, L3, M2, M3, mp = self.L2, self.L3, self.M2, self.M3, self.payload
        return np.array([
            L2 * L2 * (M2 / 3 + M3 + mp),
            L2 * L3 * (M3 / 2 + mp),
            L3 * L3 * (M3 / 3 + mp),
            self.g * L2 * (M2 / 2 + M3 + mp),
            self.g * L3 * (M3 / 2 + mp),
            self.link1_inertia,
        ])


def nominal() -> RobotParams:
    """The model the controllers know: Table B.1, no payload, no friction."""
    return RobotParams()


PAYLOAD_MODELS = ("tip", "rod")


def true_robot(payload: float = 10.0, coulomb: float = 5.0, viscous: float = 8.0,
               payload_model: str = "tip") -> RobotParams:
    """The plant of the thesis's simulations: a 10 kg payload, friction 5 sgn(qdot) + 8 qdot.

    ``payload_model`` reads "a 10 Kg payload attached to the third link" (4.6): "tip" (a point
    mass at the end of link 3, the firmware default) or "rod" (the mass spread along link 3 as
    a uniform rod: M3 -> M3 + payload, the reading under which the thesis's tables reproduce,
    docs/schemes.md "Readings").
    """
    if payload_model not in PAYLOAD_MODELS:
        raise ConfigError("payload_model", payload_model, "tip or rod")
    if payload_model == "rod":
        base = RobotParams()
        return RobotParams(name="puma560-true-rod", M3=base.M3 + payload, payload=0.0,
                           coulomb=(coulomb,) * 3, viscous=(viscous,) * 3)
    return RobotParams(name="puma560-true", payload=payload, coulomb=(coulomb,) * 3,
                       viscous=(viscous,) * 3)
