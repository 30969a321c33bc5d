"""Classical CAN bit timing: exact frame lengths (with bit stuffing) and a bus-occupancy model.

A classical CAN data frame with an 11-bit identifier is, on the wire::

    SOF(1) ID(11) RTR(1) IDE(1) r0(1) DLC(4) DATA(8n) CRC(15)   <- bit-stuffed region, 34 + 8n bits
    CRC-delimiter(1) ACK(1) ACK-delimiter(1) EOF(7)            <- fixed form, 10 bits
    intermission(3)                                            <- before the next frame may start

After five consecutive equal bits in the stuffed region the transmitter inserts one bit of the
opposite level (which counts towards the next run). :func:`frame_bits` builds the exact bit
string (CRC-15 polynomial 0x4599 over SOF..DATA) and counts the stuff bits, so the load figures
are the real ones for the data sent, not a worst-case estimate: 47 + 8n bits without stuffing,
at most 47 + 8n + floor((34 + 8n - 1) / 4).

:class:`BusModel` serialises frames on one bus at a bitrate: ``occupy(t_ready, bits)`` returns
the time the frame's last bit has been sent (a frame waits while the bus is busy), and it sums
the bits for the load figure.
"""
from __future__ import annotations

import numpy as np

from firmware_py._jit import jit
from firmware_py.errors import ConfigError

#: bitrates a classical CAN controller / slcan adapter is commonly set to (bit/s)
BITRATES = (10_000, 20_000, 50_000, 83_300, 100_000, 125_000, 250_000, 500_000, 750_000,
            1_000_000)

CRC15_POLY = 0x4599
FIXED_TAIL_BITS = 10      # CRC delimiter, ACK slot, ACK delimiter, 7 EOF bits
INTERMISSION_BITS = 3


def check_bitrate(bitrate) -> int:
    if isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate not in BITRATES:
        raise ConfigError("bitrate", bitrate, "one of " + ", ".join(map(str, BITRATES)))
    return bitrate


@jit
def _frame_bits(arb_id, extended, data, n):
    # Build the stuffed region bit by bit: SOF..DATA, then CRC over those bits, then count.
    bits = np.zeros(160, np.uint8)
    k = 0
    bits[k] = 0  # SOF (dominant)
    k += 1
    if extended:
        base = (arb_id >> 18) & 0x7FF
        for i in range(10, -1, -1):
            bits[k] = (base >> i) & 1
            k += 1
        bits[k] = 1  # SRR (recessive)
        k += 1
        bits[k] = 1  # IDE (recessive: extended)
        k += 1
        ext = arb_id & 0x3FFFF
        for i in range(17, -1, -1):
            bits[k] = (ext >> i) & 1
            k += 1
        bits[k] = 0  # RTR
        k += 1
        bits[k] = 0  # r1
        k += 1
        bits[k] = 0  # r0
        k += 1
    else:
        for i in range(10, -1, -1):
            bits[k] = (arb_id >> i) & 1
            k += 1
        bits[k] = 0  # RTR (data frame)
        k += 1
        bits[k] = 0  # IDE (standard)
        k += 1
        bits[k] = 0  # r0
        k += 1
    for i in range(3, -1, -1):
        bits[k] = (n >> i) & 1
        k += 1
    for b in range(n):
        byte = data[b]
        for i in range(7, -1, -1):
            bits[k] = (byte >> i) & 1
            k += 1
    crc = 0
    for j in range(k):
        nxt = bits[j] ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    for i in range(14, -1, -1):
        bits[k] = (crc >> i) & 1
        k += 1
    # count stuff bits over the region
    stuffed = 0
    run = 1
    last = bits[0]
    for j in range(1, k):
        b = bits[j]
        if b == last:
            run += 1
            if run == 5:
                stuffed += 1
                last = 1 - b  # the stuff bit starts a new run of the opposite level
                run = 1
        else:
            last = b
            run = 1
    return k + stuffed + 10 + 3


_SCRATCH = np.zeros(8, np.uint8)


def frame_bits(arb_id: int, data=b"", extended: bool = False) -> int:
    """Bits a classical CAN data frame occupies on the bus, stuff bits and intermission included."""
    n = len(data)
    if n > 8:
        raise ConfigError("dlc", n, "0..8 data bytes (classical CAN)")
    buf = np.frombuffer(bytes(data).ljust(8, b"\0"), np.uint8)
    return int(_frame_bits(int(arb_id), bool(extended), buf, n))


def frame_bits_array(arb_id: int, data: np.ndarray, n: int, extended: bool = False) -> int:
    """As :func:`frame_bits` for a preallocated uint8 array (no allocation; emulator hot path)."""
    return int(_frame_bits(int(arb_id), bool(extended), data, n))


def nominal_bits(dlc: int) -> int:
    """Frame length without stuff bits: 47 + 8 n (standard identifier)."""
    return 47 + 8 * dlc


def worst_case_bits(dlc: int) -> int:
    """Upper bound with the maximum number of stuff bits (standard identifier)."""
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


class BusModel:
    """One CAN bus at ``bitrate``: frames are serialised, each occupying its exact bit time."""

    def __init__(self, bitrate: int = 1_000_000):
        self.bitrate = check_bitrate(bitrate)
        self.bit_time = 1.0 / bitrate
        self.free_at = 0.0
        self.bits = 0
        self.frames = 0
        self.max_queue_delay = 0.0

    def account(self, bits: int) -> None:
        """Count a frame's bits without scheduling it (lockstep: no wall-clock timing)."""
        self.bits += bits
        self.frames += 1

    def occupy(self, t_ready: float, bits: int) -> float:
        """The frame is ready at ``t_ready``: return when its last bit (incl. intermission) is out."""
        start = t_ready if t_ready > self.free_at else self.free_at
        wait = start - t_ready
        if wait > self.max_queue_delay:
            self.max_queue_delay = wait
        self.free_at = start + bits * self.bit_time
        self.account(bits)
        return self.free_at

    def observed(self, t_end: float, bits: int) -> None:
        """A frame another node sent, seen complete at ``t_end``: the bus was busy before it."""
        start = t_end - bits * self.bit_time
        if start < self.free_at:
            start = self.free_at
        self.free_at = max(self.free_at, start + bits * self.bit_time)
        self.account(bits)

    def load(self, duration: float) -> float:
        """Fraction of ``duration`` seconds the bus was busy (0..1+)."""
        if duration <= 0:
            return 0.0
        return self.bits * self.bit_time / duration
