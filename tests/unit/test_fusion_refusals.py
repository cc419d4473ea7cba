"""Fusion counts what it refuses by reason in its health and logs each reason at most once per
period, not once per message with pydantic's many lines (fuzz finding 4)."""

from __future__ import annotations

import logging

from schemas.config import parse_clinic_config
from schemas.messages import FusionHealth, SessionCommand, from_bytes
from services.fusion import control
from services.fusion.engine import FusionEngine
from services.fusion.settings import FusionSettings
from tests.unit.test_fusion_fastpath import SITE, bed


def test_control_plane_refusals_are_counted_by_reason_and_logged_once(caplog) -> None:
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})
    eng = FusionEngine(cfg, FusionSettings(site=SITE))
    caplog.set_level(logging.INFO, logger="kinestream.fusion")
    for i in range(100):
        control.session_command(eng, "bed-1", b'{"action": %d}' % i, now_ns=1)
    for _ in range(7):
        assert control.calibrate(eng, "bed-1", b"[1, 2]", now_ns=1, token=None)
        a = control.answer(eng, "get", b"{}", now_ns=1)  # a payload on the read-only key
        assert not a.reply.ok and a.changed is None
        a = control.answer(eng, "set", b'{"site": "x"}', now_ns=1)
        assert not a.reply.ok and a.changed is None
    eng.intake.bundle(b"junk", now_ns=1)
    good = SessionCommand(action="start").to_bytes()
    control.session_command(eng, "bed-1", good, now_ns=1)  # accepted: not counted
    h = from_bytes(FusionHealth, eng.health(1, failures=3).to_bytes())
    assert h.rejected == {
        "assignment": 14,
        "bundle": 1,
        "calibrate_request": 7,
        "command": 100,
        "error": 3,
    }
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 3  # one per control-plane reason
    assert all("\n" not in r.getMessage() for r in warnings)
    assert warnings[0].getMessage().startswith("rejected 1 message(s) [command], e.g. for bed-1")
    assert eng.assignment is not None and sorted(eng.assignment.beds) == ["bed-1"]
