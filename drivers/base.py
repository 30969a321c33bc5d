"""Driver interfaces: small abstract classes, concrete backends chosen by name.

Like python-can's ``BusABC`` + ``interface='...'``: the executive only sees these interfaces,
and ``create("encoder", "memory", ...)`` picks a backend registered under a string. Every call a
loop makes is non-blocking or bounded by a deadline; reads report freshness with a sequence
number so the safety layer can detect stale data.
"""
from __future__ import annotations

import abc

import numpy as np

from firmware_py.errors import ConfigError


class Encoder(abc.ABC):
    """Joint position (rad) and velocity (rad/s) of all joints."""

    #: transport errors seen so far (a malformed or garbled frame, a wedged parser, a bus
    #: exception; not a connection that is gone: that is the link lost, the amplifier's
    #: DriveMonitor): a driver over a transport keeps its own int attribute and counts each one;
    #: the executive stops with BUS_ERROR on the cycle whose read moved it. 0: no transport
    #: (the memory drivers).
    bus_errors: int = 0

    @abc.abstractmethod
    def read(self, q_out: np.ndarray, qd_out: np.ndarray) -> int:
        """Write the latest sample into the buffers; return its sequence number (-1: none yet)."""

    def close(self) -> None:
        pass


class Amplifier(abc.ABC):
    """Joint torque command (N m) to the drives."""

    @abc.abstractmethod
    def write(self, tau: np.ndarray) -> None:
        """Send the torque command; must not block beyond the cycle's write budget."""

    def enable(self) -> None:
        pass

    def disable(self) -> None:
        pass

    def brake(self) -> None:
        """Safe stop: zero torque and engage the holding brakes where the hardware has them."""
        self.write(np.zeros(3))

    def close(self) -> None:
        pass


class ForceSensor(abc.ABC):
    """Wrench at the tool (Fx, Fy, Fz in N, Tx, Ty, Tz in N m), in the base frame."""

    @abc.abstractmethod
    def read(self, wrench_out: np.ndarray) -> int:
        """Write the latest wrench; return its sequence number (-1: none yet)."""

    def tare(self) -> None:
        pass

    def close(self) -> None:
        pass


_REGISTRY: dict[str, dict[str, type]] = {"encoder": {}, "amplifier": {}, "force_sensor": {}}


def register(kind: str, name: str):
    """Class decorator: make a backend available as ``create(kind, name)``."""

    def deco(cls):
        _REGISTRY[kind][name] = cls
        return cls

    return deco


# Modules that register backends, imported on first use (python-can's interface table does the
# same): a config can name a backend without the caller importing its module first.
BACKEND_MODULES = ("drivers.memory", "drivers.can_drives", "drivers.serial_ft")


def _load_backends():
    import importlib

    for mod in BACKEND_MODULES:
        importlib.import_module(mod)


def create(kind: str, name: str, **kwargs):
    if kind not in _REGISTRY:
        raise ConfigError("driver kind", kind, "one of " + ", ".join(_REGISTRY))
    backends = _REGISTRY[kind]
    if name not in backends:
        _load_backends()
    if name not in backends:
        raise ConfigError(f"{kind} interface", name, "one of " + ", ".join(sorted(backends)))
    return backends[name](**kwargs)


class Hardware:
    """The set of drivers one robot uses: ros2_control's system interface, read() / write()."""

    def __init__(self, encoder: Encoder, amplifier: Amplifier, force_sensor: ForceSensor | None = None):
        self.encoder = encoder
        self.amplifier = amplifier
        self.force_sensor = force_sensor

    def close(self):
        for d in (self.encoder, self.amplifier, self.force_sensor):
            if d is not None:
                d.close()
