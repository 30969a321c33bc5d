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

    def observed(self, t_end: float, bits: int) -> float:
        """A frame another node sent, seen complete at ``t_end``: the bus was busy before it.
        Returns when its last bit is on the bus (later than ``t_end`` when the bus was still
        busy with earlier frames)."""
        start = t_end - bits * self.bit_time
        if start < self.free_at:
            start = self.free_at
        end = start + bits * self.bit_time
        self.free_at = max(self.free_at, end)
        self.account(bits)
        return end

    def load(self, duration: float) -> float:
        """Fraction of ``duration`` seconds the bus was busy (0..1+)."""
        if duration <= 0:
            return 0.0
        return self.bits * self.bit_time / duration


# ----------------------------------------------------------------------------- bus budget
#: the master's standard mapping per node: TPDO1 8 bytes (0x6064 + 0x606C), TPDO2 4 bytes
#: (0x6041 + 0x6077), RPDO1 4 bytes (0x6040 + 0x6071); SYNC 0 bytes; heartbeat 1 byte
STANDARD_TPDO_DLC = (8, 4)
STANDARD_RPDO_DLC = (4,)


def _typical_cycle_bits(n_nodes: int, tpdo_dlc, rpdo_dlc, samples: int, seed: int) -> float:
    """Mean exact bits of one cycle with realistic contents (seeded: positions and velocities
    of a moving arm, statusword 0x0637, torques of a few hundred per mille)."""
    rng = np.random.default_rng(seed)
    total = 0
    for _ in range(samples):
        b = frame_bits(0x080)
        for n in range(1, n_nodes + 1):
            for k, dlc in enumerate(tpdo_dlc):
                words = [int(rng.integers(-10**5, 10**5)) & 0xFFFFFFFF,
                         int(rng.integers(-10**5, 10**5)) & 0xFFFFFFFF] if dlc == 8 else \
                    [0x0637, int(rng.integers(-2000, 2000)) & 0xFFFF]
                size = 4 if dlc == 8 else 2
                data = b"".join(w.to_bytes(size, "little") for w in words)[:dlc]
                b += frame_bits((0x180, 0x280, 0x380, 0x480)[k] + n, data)
            for k, dlc in enumerate(rpdo_dlc):
                data = (0x000F).to_bytes(2, "little") + \
                    (int(rng.integers(-2000, 2000)) & 0xFFFF).to_bytes(2, "little")
                b += frame_bits((0x200, 0x300, 0x400, 0x500)[k] + n, data[:dlc])
        total += b
    return total / samples


def bus_budget(rates=(200.0, 1000.0), *, bitrate: int = 1_000_000, n_nodes: int = 3,
               tpdo_dlc=STANDARD_TPDO_DLC, rpdo_dlc=STANDARD_RPDO_DLC,
               heartbeat_s: float = 0.1, samples: int = 2000, seed: int = 1) -> dict:
    """Bits per control cycle (SYNC + every node's TPDOs and RPDOs) without stuffing, with the
    stuffing of realistic data and with worst-case stuffing; the load at each rate (heartbeats
    of every node included) and the highest rate at which one cycle's frames fit the period
    (100 % load) and at which the SYNC and TPDO phase fits 50 % of it (the master's read
    deadline is 0.8 T and needs the rest for the controller and the RPDOs)."""
    check_bitrate(bitrate)
    tx = [d for _ in range(n_nodes) for d in tpdo_dlc]
    rx = [d for _ in range(n_nodes) for d in rpdo_dlc]
    nominal = nominal_bits(0) + sum(nominal_bits(d) for d in tx + rx)
    worst = worst_case_bits(0) + sum(worst_case_bits(d) for d in tx + rx)
    typical = _typical_cycle_bits(n_nodes, tpdo_dlc, rpdo_dlc, samples, seed)
    read_worst = worst_case_bits(0) + sum(worst_case_bits(d) for d in tx)
    hb_bits_s = n_nodes * worst_case_bits(1) / heartbeat_s if heartbeat_s > 0 else 0.0
    out = {"bitrate": bitrate, "nodes": n_nodes, "tpdo_dlc": list(tpdo_dlc),
           "rpdo_dlc": list(rpdo_dlc), "frames_per_cycle": 1 + len(tx) + len(rx),
           "bits_per_cycle": {"nominal": nominal, "typical": round(typical, 1), "worst": worst},
           "heartbeat_bits_per_s": hb_bits_s,
           "read_phase_us_worst": read_worst * 1e6 / bitrate, "rates": {}}
    for r in rates:
        out["rates"][f"{r:g}"] = {
            k: 100.0 * (v * r + hb_bits_s) / bitrate
            for k, v in (("nominal_pct", nominal), ("typical_pct", typical), ("worst_pct", worst))}
    out["max_rate_hz"] = {
        "100pct_worst": (bitrate - hb_bits_s) / worst,
        "100pct_typical": (bitrate - hb_bits_s) / typical,
        "read_phase_half_period_worst": bitrate / (2.0 * read_worst)}
    return out


def cycle_load(nodes, rate_hz: float, *, bitrate: int = 1_000_000) -> dict:
    """The bus load of one deployment: ``nodes`` = per node (tpdo DLCs, rpdo DLCs, heartbeat
    period in s or None for none; a DLC may be (DLC, N): a PDO on every N-th SYNC, its bits
    averaged over N cycles), one SYNC and every node's PDOs once per control cycle at
    ``rate_hz``, plus every node's heartbeat. ``nominal_pct``: the load without stuff bits,
    the least any data can take (over 100 %: the cycle cannot fit, whatever is sent);
    ``worst_pct``: with the maximum number of stuff bits (over 100 %: a cycle of unlucky
    data overruns the period)."""
    check_bitrate(bitrate)
    nominal, worst, hb = nominal_bits(0), worst_case_bits(0), 0.0
    for tx, rx, hb_s in nodes:
        for d in tuple(tx) + tuple(rx):
            if isinstance(d, tuple):        # (DLC, N): on every N-th SYNC, averaged
                nominal += nominal_bits(d[0]) / d[1]
                worst += worst_case_bits(d[0]) / d[1]
                continue
            nominal += nominal_bits(d)
            worst += worst_case_bits(d)
        if hb_s:
            hb += worst_case_bits(1) / hb_s
    return {"bitrate": bitrate, "nodes": len(nodes), "rate_hz": float(rate_hz),
            "bits_per_cycle": {"nominal": nominal, "worst": worst},
            "heartbeat_bits_per_s": hb,
            "nominal_pct": 100.0 * (nominal * rate_hz + hb) / bitrate,
            "worst_pct": 100.0 * (worst * rate_hz + hb) / bitrate,
            "max_rate_hz": {"nominal": (bitrate - hb) / nominal, "worst": (bitrate - hb) / worst}}


def main(argv=None) -> int:
    """``python -m drivers.can_timing [--rates 200,1000] [--bitrate 1000000] [--nodes 3]``: the bus
    budget of the standard mapping (JSON)."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m drivers.can_timing", description=main.__doc__)
    p.add_argument("--rates", default="200,1000")
    p.add_argument("--bitrate", type=int, default=1_000_000)
    p.add_argument("--nodes", type=int, default=3)
    a = p.parse_args(argv)
    try:
        rates = tuple(float(x) for x in a.rates.split(","))
        print(json.dumps(bus_budget(rates, bitrate=a.bitrate, n_nodes=a.nodes), indent=1))
    except (ConfigError, ValueError) as exc:
        print(f"can_timing: error: {exc}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
