"""Progress bars (nnctl/progress.py): only on a terminal, never with --quiet, no-ops otherwise."""
from __future__ import annotations

import io
import sys

from nnctl import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_off_when_stdout_is_not_a_terminal_or_quiet(monkeypatch):
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    assert not progress.enabled()
    monkeypatch.setattr(sys, "stdout", _Tty())
    assert progress.enabled()
    assert not progress.enabled(quiet=True)


def test_a_bar_that_is_off_does_nothing():
    b = progress.Bar("x", 10, on=False)
    b(), b.set(5, 10), b.start(3, 1), b.close()
    with progress.watch(b, lambda: 1 / 0):      # never polled: no thread when off
        pass


def test_set_counts_to_done_on_stderr(monkeypatch):
    err = _Tty()
    monkeypatch.setattr(sys, "stderr", err)
    b = progress.Bar("run", on=True, unit="cycle")
    b.set(0, 40)
    b.set(25, 40)
    assert b._bar.n == 25 and b._bar.total == 40
    b.close()
    assert "cycle" in err.getvalue()
