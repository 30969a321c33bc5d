"""The in-memory drivers under the names the real-time benchmarks and tests use.

:mod:`drivers.memory` is allocation-free per call and can step the plant on each write
(``step_plant=True``), so wall-clock runs and the allocation proof use it directly.
"""
from __future__ import annotations

from drivers.memory import MemoryAmplifier as LoopbackAmplifier  # noqa: F401
from drivers.memory import MemoryEncoder as LoopbackEncoder  # noqa: F401
from drivers.memory import memory_hardware as loopback_hardware  # noqa: F401
