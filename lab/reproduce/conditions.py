"""The two worlds ``nnctl reproduce --conditions`` runs the thesis's tables in (issue 17).

* ``thesis``: the reading of the thesis's simulation world that best reproduces its given
  tables at the printed eta and gains, with no search: the 10 kg payload spread along link 3 as
  a uniform rod, and the trajectory details documented in docs/trajectories.md ("Thesis
  condition").
* ``firmware``: today's world: the 10 kg payload a point mass at the tip, our published
  trajectories.

The two differ only in the world (payload model, trajectory details, a table's gains). How the
schemes compute (J_p E, FEL II, Craig's gamma, ...) is the same under both: a reading the
evidence supports is the scheme's law everywhere (docs/schemes.md, "Readings").

Every detail is a named field, so a hypothesis of issue 17 is ``THESIS.replace(field=...)``
(:mod:`.hypotheses` runs them one at a time).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from firmware_py import trajectories
from firmware_py.errors import ConfigError


@dataclass(frozen=True)
class Conditions:
    name: str
    payload_model: str = "tip"            # (a) "tip" | "rod" (firmware_py.model.true_robot)
    rect_amplitude: float | None = None   # (e) rectangle step size, rad (None: published 0.3)
    composite_pose: str = "bent"          # (e) trajectories.COMPOSITE_POSES
    composite_osc: str = "smooth"         # (e) trajectories.COMPOSITE_OSC
    composite_ch5: str = "drop"           # (e) trajectories.COMPOSITE_CH5 (time scaling)
    circle_start_deg: float = 0.0         # (e) where a circle cycle starts (trajectories.Circle)
    gains: dict = field(default_factory=dict)   # table id -> gain preset or (kp, kd)
    scheme: dict = field(default_factory=dict)  # hypotheses only: controller -> option overrides
    rename: dict = field(default_factory=dict)  # hypotheses only: controller -> another reading

    def replace(self, **changes) -> "Conditions":
        return dataclasses.replace(self, **changes)

    def trajectory(self, name: str, chapter: int):
        """The trajectory object cell ``name`` runs on in this world."""
        if name == "composite":
            return trajectories.make(name, chapter, pose=self.composite_pose,
                                     osc=self.composite_osc, ch5=self.composite_ch5)
        if name == "rectangular" and self.rect_amplitude is not None:
            return trajectories.make(name, chapter, amplitude=self.rect_amplitude)
        if name == "circle" and self.circle_start_deg:
            return trajectories.make(name, chapter, start_deg=self.circle_start_deg)
        return trajectories.make(name, chapter)

    def world(self) -> dict:
        """JSON summary of the world (what differs from the published defaults)."""
        return {"payload_model": self.payload_model,
                "rect_amplitude": 0.3 if self.rect_amplitude is None else self.rect_amplitude,
                "circle_start_deg": self.circle_start_deg,
                "composite": {"pose": self.composite_pose, "osc": self.composite_osc,
                              "ch5": self.composite_ch5},
                "gains": {k: list(v) if isinstance(v, tuple) else v for k, v in self.gains.items()}}

    def signature(self, trajectory: str) -> str:
        """What the search cache key needs beyond the cell to tell two worlds apart; "" for the
        firmware world's circle and rectangle (the entries cached before issue 17 stay valid)."""
        if self == FIRMWARE and trajectory in ("circle", "rectangular"):
            return ""
        parts = [f"payload={self.payload_model}"]
        if trajectory == "composite":
            parts.append(f"pose={self.composite_pose},osc={self.composite_osc},"
                         f"ch5={self.composite_ch5}")
        if trajectory == "rectangular":
            parts.append(f"amp={self.rect_amplitude or 0.3:g}")
        if trajectory == "circle" and self.circle_start_deg:
            parts.append(f"start={self.circle_start_deg:g}")
        if self.scheme or self.rename:
            parts.append(f"scheme={sorted(self.scheme.items())},rename={sorted(self.rename.items())}")
        return "|" + ";".join(parts)


FIRMWARE = Conditions("firmware")

THESIS = Conditions(
    "thesis",
    payload_model="rod",
    composite_osc="sine",
    composite_ch5="scaled",
    circle_start_deg=270.0,
)

CONDITIONS = {c.name: c for c in (THESIS, FIRMWARE)}
DEFAULT = "thesis"


def get(name: str) -> Conditions:
    if isinstance(name, Conditions):
        return name
    if name not in CONDITIONS:
        raise ConfigError("conditions", name, "one of " + ", ".join(CONDITIONS))
    return CONDITIONS[name]
