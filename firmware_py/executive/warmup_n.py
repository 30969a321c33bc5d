"""Warm-up of an n-joint executive (an arm from a URDF): :mod:`.warmup`'s steps on arrays of
the executive's joint count (warmup.py sizes its copies for the 3-link arm; until it sizes them
from ``ex.n``, :meth:`firmware_py.executive.Executive.warmup` calls this for n != 3)."""
from __future__ import annotations

import copy
import logging

import numpy as np

from firmware_py.controllers.base import Measurement, Reference
from firmware_py.executive.blend import blend_reference
from firmware_py.executive.cycle import load_reference
from firmware_py.executive.warmup import readonly_like
from firmware_py.safety import SafetyLayer

log = logging.getLogger("firmware_py.executive")


def warm_up_n(ex, cycles: int = 3) -> None:
    """Compile the controller's step (and its fallback's), the re-arm blend and the stop's
    safety calls on copies of ``ex``'s n-joint arrays, without driver I/O. The fast path's
    cycle kernels take only ints and floats: they are compiled once for every n."""
    n, T = ex.n, ex.period
    m, r = Measurement(n), Reference(n)
    m.q[:], m.qd[:] = ex.meas.q, ex.meas.qd
    load_reference(ex._tab, 0.0, r.q, r.qd, r.qdd)
    tau = np.zeros(n)
    for c in (ex.controller, ex.fallback):
        fast = getattr(c, "_fast", None)
        if fast is not None and hasattr(fast, "prepare"):
            fast.prepare(ex.meas, ex.ref, ex.tau_raw)
    for c in (ex.controller, ex.fallback):
        if c is None:
            continue
        try:
            cc = copy.deepcopy(c)
        except Exception as e:  # noqa: BLE001 - a controller that cannot be copied: cycle 1
            log.warning("warm-up skipped for %s: %s", getattr(c, "name", c), e)
            continue
        readonly_like(c, cc)
        cc.reset(m, r)
        for i in range(cycles):
            cc.update(i * T, T, m, r, tau)
    bs = np.zeros(3 + n)
    bs[1], bs[2] = 2.0, T
    blend_reference(ex._tab, 1.0, bs, np.zeros(n), np.zeros(n), np.zeros(n))
    s = SafetyLayer(ex.safety.config, T, 4)
    s.mark(0.0, 11, -1.0)
    s.end_cycle(0.0)
