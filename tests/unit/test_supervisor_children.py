"""children.Child's restart timing with a warm spare (kinestream run --standby)."""

from __future__ import annotations

import pytest

from services.supervisor.children import Child


class FakeProc:
    def __init__(self, rc: int | None = None) -> None:
        self.rc, self.returncode, self.pid = rc, rc, 4242

    def poll(self) -> int | None:
        return self.rc


def _died(c: Child, *, started_at: float) -> None:
    c.proc, c.started_at, c.restart_at = FakeProc(rc=-9), started_at, None


def test_a_ready_spare_restarts_at_once_and_a_crash_loop_still_backs_off() -> None:
    c = Child("ingest", ["ingest"], {}, standby=True)
    c.spare = FakeProc()  # imported and waiting
    _died(c, started_at=0.0)
    c.poll(100.0)  # after a healthy run: no back-off, the spare needs no Python start
    assert c.restart_at == 100.0
    _died(c, started_at=100.0)
    c.poll(100.5)  # dead again at once: the back-off grows as without a spare (0.2, 0.4, ...)
    assert c.restart_at == pytest.approx(100.9)
    _died(c, started_at=100.9)
    c.poll(101.0)
    assert c.restart_at == pytest.approx(101.8)


def test_without_a_ready_spare_the_first_restart_waits_the_base_delay(monkeypatch) -> None:
    made: list[Child] = []
    monkeypatch.setattr(Child, "_make_spare", lambda self: made.append(self))
    c = Child("ingest", ["ingest"], {}, standby=True)
    c.spare = FakeProc(rc=1)  # died before it was needed
    _died(c, started_at=0.0)
    c.poll(100.0)
    assert c.restart_at == pytest.approx(100.2) and c.spare_failures == 1
    assert made == [c]  # a new spare is on its way
