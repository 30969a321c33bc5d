"""Stability bounds of the force controllers as code (thesis 7.9, 8.1, 8.2); see docs/stability.md.

Validator entry points: :func:`check_impedance_eta` (verdict) and :func:`require_impedance_eta`
(raises ConfigError naming the field to change).
"""
from firmware_py.stability.impedance import (IMPLEMENTED, REALISATIONS, ImpedanceVerdict,
                                             check_impedance_eta, require_impedance_eta)

__all__ = ["IMPLEMENTED", "REALISATIONS", "ImpedanceVerdict", "check_impedance_eta",
           "require_impedance_eta"]
