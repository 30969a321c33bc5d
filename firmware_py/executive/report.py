"""The executive's non-real-time report: per-phase timing table and the run summary."""
from __future__ import annotations

import numpy as np

import firmware_py.executive.cycle as C

TIMING_COLUMNS = ("read_us", "update_us", "write_us", "cycle_us", "latency_us")


class Report:
    """Mixin of :class:`~firmware_py.executive.Executive`: what a run did, read after it."""

    def timing_table(self) -> np.ndarray:
        """(n, 5) array of the last cycles' [read, update, write, cycle, latency] in us,
        oldest first."""
        n = min(len(self.timing), self.cycles)
        out = np.zeros(n * len(TIMING_COLUMNS))
        if n:
            self.timing.history(out)
        return out.reshape(n, len(TIMING_COLUMNS))[::-1]

    def summary(self) -> dict:
        """Non-real-time report of the run: cycles, missed deadlines, latency and phase
        percentiles (us), loop thread CPU %, safety counts, telemetry drops, real-time setup."""
        tt = self.timing_table()

        def pct(a):
            if a.size == 0:
                return {}
            return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                    "p999": float(np.percentile(a, 99.9)), "max": float(a.max())}
        wall = getattr(self, "_wall_t1", 0.0) - getattr(self, "_wall_t0", 0.0)
        cpu = getattr(self, "_thread_t1", 0.0) - getattr(self, "_thread_t0", 0.0)
        pcpu = getattr(self, "_proc_t1", 0.0) - getattr(self, "_proc_t0", 0.0)
        lat = pct(tt[:, 4]) if tt.size else {}
        if lat:
            lat["max"] = max(lat["max"], float(self.ls[C.L_LATMAX]) * 1e6)
        out = {
            "period_s": self.period,
            "cycles": self.cycles,
            "next_cycle": self.k,
            "missed": self.missed,
            "overruns": int(self.ls[C.L_OVR]),
            "latency_us": lat,
            "phase_us": {name[:-3]: pct(tt[:, i]) for i, name in enumerate(TIMING_COLUMNS[:4])},
            "timing_window": int(tt.shape[0]),
            "loop_cpu_pct": 100.0 * cpu / wall if wall > 0 else None,
            "process_cpu_pct": 100.0 * pcpu / wall if wall > 0 else None,
            "safety": self.safety.summary(),
            "controller": getattr(self.active, "name", type(self.active).__name__),
            "stopped_reason": self.stopped_reason,
            "recoveries": [dict(r) for r in self.recoveries],
            "path": self._path.name,
        }
        if self.telemetry is not None:
            out["telemetry"] = {"pushed": self.telemetry.pushed, "dropped": self.telemetry.dropped}
        if self.rt_report is not None:
            out["realtime"] = self.rt_report
        return out
