"""A real `kinestream kinematics` process: a poor static calibration of a knee is said at once
(a `calibration_poor` event, its figure in the analytics and the health), and the figure follows
the knee's functional calibration once it is accepted."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest

from schemas import keys
from schemas.batches import FLAG_CALIBRATED
from schemas.messages import SessionEvent, from_bytes
from services.simulator.core import simulate_session
from tests.calibration_support import identity_static, long_axis_residual
from tests.conftest import wait_for
from tests.integration.test_kinematics import BED, SITE, T0_NS, publish, service  # noqa: F401

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def test_a_poor_knee_calibration_is_said_before_the_exercise(service, zsession) -> None:  # noqa: F811
    _, col = service("--max-wait-ms", "5000", "--analytics-period-s", "1")
    events: list[SessionEvent] = []
    lock = threading.Lock()

    def on_event(s) -> None:
        with lock:
            events.append(from_bytes(SessionEvent, s.payload.to_bytes()))

    sub = zsession.declare_subscriber(keys.bed_event(SITE, BED), on_event)
    s = simulate_session(joint="knee", seed=1, misalign_deg=0.0)
    quats = long_axis_residual(s.segment_quat)  # the knee's functional calibration corrects it
    static = identity_static(
        site=SITE,
        bed=BED,
        t_ns=T0_NS,
        segments=s.segments,
        spread_deg=0.5,
        spread_rms_deg=0.2,
        gravity_residual_deg=2.0,
        stillness_margin=0.17,
    )
    zsession.put(keys.bed_calibration(SITE, BED), static.to_bytes())
    assert wait_for(lambda: bool(col.health) and col.health[-1].beds == 1, timeout=10)
    # The calibration pose first (the session's first 4 s): the warning comes before the
    # exercise, from the static calibration alone.
    k = int(np.searchsorted(s.t_s, 4.0))
    head = SimpleNamespace(t_s=s.t_s[:k], segments=s.segments)
    publish(zsession, head, {g: q[:k] for g, q in quats.items()}, flags=FLAG_CALIBRATED)
    assert wait_for(lambda: any(e.kind == "calibration_poor" for e in events), timeout=20)
    ev = next(e for e in events if e.kind == "calibration_poor")
    assert ev.bed == BED and ev.detail.startswith("right_knee: poor, ±2.")
    assert "long axes not checked" in ev.detail
    assert not col.calibrations or all(c.method == "static" for c in col.calibrations)
    # Then the knee curls and rotations, 5 s of data at a time once the angles caught up (a
    # burst far ahead of a bed's newest samples may be refused as off its timeline).
    step = 300  # 5 s at 60 Hz
    for a in range(k, len(s.t_s), step):
        b = min(a + step, len(s.t_s))
        part = SimpleNamespace(t_s=s.t_s[a:b], segments=s.segments)
        publish(zsession, part, {g: q[a:b] for g, q in quats.items()}, flags=FLAG_CALIBRATED)
        assert wait_for(lambda b=b: len(col.joint("right_knee")) >= b - 1, timeout=20)
    # The figure in the analytics and the health: gravity 2.0° in both sensors, in quadrature.
    assert wait_for(lambda: any(a.calibration_quality for a in col.analytics), timeout=20)
    first = next(a.calibration_quality for a in col.analytics if a.calibration_quality)
    assert first.joint == "right_knee" and first.grade == "poor"
    assert first.gravity_deg == pytest.approx(2.0 * np.sqrt(2), abs=1e-6)
    assert first.stillness_deg == pytest.approx(0.2 * np.sqrt(2), abs=1e-6)
    assert wait_for(
        lambda: col.health[-1].calibration_grades == {f"{BED}/right_knee": "poor"}, timeout=10
    )
    # The knee curls: the functional calibration is accepted, the figure counts its σ.
    assert wait_for(
        lambda: any(c.method == "functional" and c.ok for c in col.calibrations), timeout=40
    )
    applied = lambda: [  # noqa: E731
        a.calibration_quality
        for a in col.analytics
        if a.calibration_quality and a.calibration_quality.functional == "applied"
    ]
    assert wait_for(lambda: bool(applied()), timeout=20)
    q = applied()[-1]
    assert 0.0 < q.functional_deg < 0.5
    assert q.uncertainty_deg == pytest.approx(
        np.sqrt(q.gravity_deg**2 + q.stillness_deg**2 + q.functional_deg**2), rel=1e-9
    )
    assert q.grade == "poor"  # the gravity residual stays: recalibrate
    with lock:
        assert [e.kind for e in events].count("calibration_poor") == 1  # said once
    sub.undeclare()
