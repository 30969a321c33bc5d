"""firmware_py._jit: the first-run compile helper and the locked numba cache saves."""
from __future__ import annotations

import os
import sys
import textwrap
import threading

import pytest

from firmware_py import _jit

numba = pytest.importorskip("numba")
pytestmark = pytest.mark.skipif(_jit.NOJIT, reason="FIRMWARE_PY_NOJIT=1: nothing is compiled")

MODULE = """
import numba
from numba import types
from firmware_py._jit import from_helper, jit


@jit
def twice(x):
    return 2.0 * x


@jit
def thrice(x):
    return 3.0 * x


HELPER_KERNELS = ((twice, (types.float64,)), (thrice, (types.float64,)))
for _k, _s in HELPER_KERNELS:
    from_helper(_k)
"""


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    """A private numba cache for this test, and an importable kernel module for the helper."""
    d = tmp_path / "cache"
    d.mkdir()
    src = tmp_path / "src"
    src.mkdir()
    name = f"jit_helper_mod_{os.getpid()}_{tmp_path.name}".replace("-", "_")
    (src / f"{name}.py").write_text(textwrap.dedent(MODULE))
    monkeypatch.setattr(numba.config, "CACHE_DIR", str(d))
    monkeypatch.syspath_prepend(str(src))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(src)] + sys.path))
    monkeypatch.setitem(_jit._helper, "proc", None)
    yield d, name
    _jit._stop_helper()
    sys.modules.pop(name, None)


def test_the_helper_fills_the_cache_once_and_the_host_loads_from_it(cache_dir):
    d, name = cache_dir
    assert _jit.start_helper(name) is True
    proc = _jit._helper["proc"]
    mod = __import__(name)
    assert mod.twice(1.5) == 3.0 and mod.thrice(1.0) == 3.0   # waits for the helper, then loads
    proc.wait(timeout=300)
    assert proc.returncode == 0
    marker = _jit._helper_marker(name)
    assert os.path.exists(marker)
    assert os.path.exists(marker + "." + name + ".twice")
    assert mod.twice.stats.cache_hits and mod.thrice.stats.cache_hits   # loaded, not compiled
    assert not mod.twice.stats.cache_misses
    _jit._helper["proc"] = None
    assert _jit.start_helper(name) is False        # the marker: a warm cache starts no helper


def test_no_helper_means_no_wait(cache_dir):
    d, name = cache_dir
    mod = __import__(name)
    assert mod.twice(2.0) == 4.0                   # compiled here, no helper to wait for
    assert mod.twice.stats.cache_misses


def test_a_cache_save_waits_for_the_index_lock(tmp_path):
    """Two processes saving different signatures of one function must not interleave (the
    index could map one signature to the other's data file): save takes an flock."""
    import fcntl

    from numba.core import caching

    assert getattr(caching.IndexDataCacheFile.save, "_locked", False)
    src = tmp_path / "k.py"
    src.write_text("def f(x):\n    return x\n")
    cf = caching.IndexDataCacheFile(str(tmp_path), "f-1", "stamp")
    fd = os.open(cf._index_path + ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)                 # another process saving right now
    t = threading.Thread(target=cf.save, args=(("sig",), b"data"))
    t.start()
    t.join(0.3)
    blocked = t.is_alive() and not os.path.exists(cf._index_path)
    os.close(fd)                                   # its save ends
    t.join(10)
    assert blocked
    assert cf.load(("sig",)) == b"data"
