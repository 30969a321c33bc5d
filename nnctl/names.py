"""The names the parsers list in ``--help`` and ``choices``, as plain tuples.

Why static: ``nnctl X --help`` must answer in well under 0.3 s, and the registries these mirror
live in modules that compile numba kernels or load scipy on import (``firmware_py.controllers``
0.5-1 s, ``lab.force_simulation``, ``hil.emulator``). The subcommands validate against the real
registries when they run; ``tests/test_cli_fast.py`` checks that every tuple here equals the
registry it mirrors, so a scheme added there and not here fails a test rather than hiding.
"""
from __future__ import annotations

# firmware_py.controllers.CONTROLLERS (sorted)
JOINT_CONTROLLERS = (
    "craig", "ct", "direct-inverse", "fe-a", "fe-b", "fe-c", "fel1", "fel2", "fel2-fd",
    "indirect-inverse", "inv-a", "inv-b", "inv-c", "ishiguro", "nn-fb", "nn-ff", "pd", "pre1",
    "pre2", "rct1", "rct2", "rct2-pos", "tdc")
# firmware_py.model.robots.ROBOTS (in its order)
ROBOTS = ("puma3", "puma560", "panda")
# firmware_py.controllers.nlink.NAMES (in its order): the schemes of an n-joint arm
N_JOINT = ("pd", "ct", "tdc", "rct1", "rct2", "fel1", "nn-fb")
# lab.force_simulation.FORCE_CONTROLLERS (sorted)
FORCE_CONTROLLERS = ("hybrid", "nlimp", "pbic", "pbnnic", "raic", "srnn", "tbic", "tbnnic")
# firmware_py.trajectories.TRAJECTORIES (in its order)
TRAJECTORIES = ("rectangular", "circle", "composite")
# lab.force_simulation.ENVIRONMENTS (in its order)
ENVIRONMENTS = ("flat", "tilted", "crack", "sine")
# firmware_py.controllers.GAIN_PRESETS (sorted)
GAIN_PRESETS = ("ch4", "ch5", "ch5-low", "high", "low")
# hil.calibration_campaign.PROCEDURES (in its order: the order they are run in)
CALIBRATION_PROCEDURES = ("encoders", "amplifiers", "force-sensor", "tool", "payload",
                          "environment")
# lab.sweep.ENGINES
SWEEP_ENGINES = ("local", "ray")
# lab.sweep.PRESETS: name -> its "about" line
SWEEP_PRESETS = {
    "fig-4.12": "errors vs hidden neurons n_H = 1..10 (eta 0.01, alpha 0.9), w(0) = 0 and "
                "uniform +-0.5 (weight seed 0); nn-ff, nn-fb on the three trajectories",
    "fig-4.13": "errors vs update rate eta (alpha 0.9, n_H 6, w(0) = 0); nn-ff, nn-fb on the "
                "three trajectories",
    "fig-5.10": "RCT I and FEL I on the circle over eta 1e-6..1e-1 (3 per decade) for the gain "
                "family K_P = 25 A^2, K_D = 10 A, A = 1..5",
    "fig-5.16": "RCT I and FEL I on the circle over eta 1e-6..1e-1 (3 per decade) for the gain "
                "family K_P = 50 A, K_D = 20 A, A = 1..10",
}
# firmware_py.stability.impedance.REALISATIONS / IMPLEMENTED
IMPEDANCE_REALISATIONS = ("continuous_impedance", "sampled_impedance", "sampled_force")
IMPEDANCE_IMPLEMENTED = "sampled_impedance"
# lab.reproduce.conditions.CONDITIONS (sorted) and DEFAULT
REPRODUCE_CONDITIONS = ("firmware", "thesis")
REPRODUCE_DEFAULT_CONDITIONS = "thesis"
