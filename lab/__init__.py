"""The lab: offline simulation, thesis reproductions, sweeps, benchmarks and plots.

The top layer below the CLI: it may use the firmware, the drivers, calibration and the emulated
world (hil); nothing below it imports it (tests/test_layers.py).
"""
