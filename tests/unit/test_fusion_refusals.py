"""Fusion counts what it refuses by reason in its health and logs each reason at most once per
period, not once per message with pydantic's many lines (fuzz finding 4)."""

from __future__ import annotations

import logging
from collections import defaultdict

import numpy as np
import pytest

from schemas.batches import IMU
from schemas.config import parse_clinic_config
from schemas.messages import FusionHealth, SessionCommand, from_bytes
from services.fusion import control
from services.fusion.engine import FusionEngine, SegmentOut, expand
from services.fusion.settings import FusionSettings
from services.simulator.core import simulate_session
from tests.fusion_support import HOST0, SITE, bed, feed, messages


def test_control_plane_refusals_are_counted_by_reason_and_logged_once(caplog) -> None:
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})
    eng = FusionEngine(cfg, FusionSettings(site=SITE))
    caplog.set_level(logging.INFO, logger="kinestream.fusion")
    for i in range(100):
        control.command_bed(eng, "bed-1", b'{"action": %d}' % i, now_ns=1)
    for _ in range(7):
        assert control.calibrate(eng, "bed-1", b"[1, 2]", now_ns=1, token=None)
        a = control.answer(eng, "get", b"{}", now_ns=1)  # a payload on the read-only key
        assert not a.reply.ok and a.changed is None
        a = control.answer(eng, "set", b'{"site": "x"}', now_ns=1)
        assert not a.reply.ok and a.changed is None
    eng.intake.bundle(b"junk", now_ns=1)
    good = SessionCommand(action="start").to_bytes()
    control.command_bed(eng, "bed-1", good, now_ns=1)  # accepted: not counted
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


@pytest.mark.parametrize("t_host_ns", [HOST0 + 3600 * 10**9, (1 << 62) - 1, 1])
def test_one_forged_host_time_changes_no_output(t_host_ns: int) -> None:
    """Kinematics' finding 1 checked on fusion's raw intake: one record of a real unit with a
    far-off `t_host_ns` (in range, so not refused) changes no segment sample, bit for bit (the
    clock takes the lower envelope of host - unit time per second of unit time)."""
    rng = np.random.default_rng(4)
    msgs = sorted(
        messages(simulate_session(seed=81, duration_s=6.0), "ua", kind=IMU, rng=rng),
        key=lambda m: m[0],
    )
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})

    def segments(stream) -> dict:
        eng = FusionEngine(cfg, FusionSettings(site=SITE))
        got: dict = defaultdict(list)
        for drained in feed(eng, stream):
            for o in expand(drained):
                if isinstance(o, SegmentOut):
                    got[o.segment].append(o.data)
        return {s: np.concatenate(v).tobytes() for s, v in got.items()}

    forged = [list(m) for m in msgs]
    x = forged[len(forged) // 2][4].copy()
    x[0]["t_host_ns"] = t_host_ns
    forged[len(forged) // 2][4] = x
    clean = segments(msgs)
    assert len(clean) == 2 and segments(forged) == clean


def test_a_deeply_nested_assignment_request_is_refused_not_raised() -> None:
    """Fuzz finding 7: `[` x 100,000 on control/assignment/set made json.loads raise
    RecursionError, so the query was never answered and a traceback was logged each time."""
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right")]})
    eng = FusionEngine(cfg, FusionSettings(site=SITE))
    for deep in (b"[" * 100_000, b'{"a":' * 100_000):
        a = control.answer(eng, "set", deep, now_ns=1)
        assert not a.reply.ok and a.changed is None and a.reply.reason
    assert eng.refusals.counts["assignment"] == 2
    assert eng.assignment is not None and sorted(eng.assignment.beds) == ["bed-1"]
