"""Warm-up before a real-time run: every kernel a cycle calls is compiled (or loaded from the
cache) on copies, without driver I/O, so the first real cycle runs at speed."""
from __future__ import annotations

import copy
import logging

import numpy as np

from firmware_py.controllers.base import Measurement, Reference
from firmware_py.executive.blend import blend_reference
from firmware_py.executive.cycle import load_reference
from firmware_py.executive.recorder import Recorder
from firmware_py.executive.report import TIMING_COLUMNS
from firmware_py.rt.ring import RingBuffer
from firmware_py.safety import SafetyLayer

log = logging.getLogger("firmware_py.executive")


def readonly_like(orig, dup, depth: int = 0) -> None:
    """Mark the copy's arrays read-only where the original's are: numba compiles a separate
    specialisation for read-only arrays, which a plain deepcopy would leave uncompiled."""
    d = getattr(orig, "__dict__", None)
    if d is None or depth > 4:
        return
    for k, v in d.items():
        cv = getattr(dup, k, None)
        if isinstance(v, np.ndarray):
            if not v.flags.writeable and isinstance(cv, np.ndarray):
                cv.flags.writeable = False
        elif hasattr(v, "__dict__") and not isinstance(v, type) and cv is not None:
            readonly_like(v, cv, depth + 1)


def warm_up(ex, cycles: int = 3) -> None:
    """See :meth:`firmware_py.executive.Executive.warmup`. Copies sized from the executive's
    joint count ``ex.n`` (3 for the thesis's arm, n for an arm from a URDF)."""
    n, T = ex.n, ex.period
    m, r = Measurement(n), Reference(n)
    m.q[:], m.qd[:] = ex.meas.q, ex.meas.qd
    load_reference(ex._tab, 0.0, r.q, r.qd, r.qdd)
    tau, out = np.zeros(n), np.zeros(n)
    for c in (ex.controller, ex.fallback):    # bind the fused steps (no I/O): the fallback's
        fast = getattr(c, "_fast", None)      # too, so taking over after an NN divergence
        if fast is not None and hasattr(fast, "prepare"):       # allocates nothing
            fast.prepare(ex.meas, ex.ref, ex.tau_raw)
    for c in (ex.controller, ex.fallback):
        if c is None:
            continue
        try:
            cc = copy.deepcopy(c)
        except Exception as e:    # a controller that cannot be copied compiles on cycle 1
            log.warning("warm-up skipped for %s: %s", getattr(c, "name", c), e)
            continue
        readonly_like(c, cc)
        cc.reset(m, r)
        for i in range(cycles):
            cc.update(i * T, T, m, r, tau)
    bs = np.zeros(3 + n)                  # [t0, duration, T, start q (n)]
    bs[1], bs[2] = 2.0, T
    blend_reference(ex._tab, 1.0, bs, np.zeros(n), np.zeros(n), np.zeros(n))  # the re-arm path
    s = SafetyLayer(ex.safety.config, T, 4)              # and the stop's own calls
    s.mark(0.0, 11, -1.0)
    s.end_cycle(0.0)
    if ex.fast:
        return
    s = SafetyLayer(ex.safety.config, T, 4)
    s.check_inputs(0.0, 1, m, -1.0, -2 if ex._fs is None else 1, 0)
    if ex._net is not None:
        s.check_nn(0.0, ex._net)
    s.filter(tau, out, m.q, r.q)
    s.sent(out)
    s.mark(0.0, 11, 0.0, 0.0)
    s.end_cycle(0.0)
    RingBuffer(2, len(TIMING_COLUMNS)).push(ex._tm)
    if ex.telemetry is not None:
        from firmware_py.telemetry import Telemetry

        Telemetry(ex.telemetry.n_nn, 2, joints=n).record(
            0.0, 0.0, m, r, out, tau, None if ex._net is None else ex._net.ws.phi,
            ex._tm, 0.0, 0.0, 1)
    if ex.recorder is not None:
        Recorder(1, n).push(0.0, m, r, tau)
