"""Auto-calibration is budgeted per timer tick: a clinic whose beds all hold still at once
(every bed's first window ready in the same tick) spreads the evaluations over ticks, so no
tick holds up the passes of every bed, and each bed still calibrates on the same window."""

from __future__ import annotations

import numpy as np

from schemas.batches import IMU
from schemas.config import parse_clinic_config
from services.fusion import beds as beds_mod
from services.fusion.engine import CalibrationOut, FusionEngine
from services.fusion.settings import FusionSettings
from services.simulator.core import simulate_session
from tests.fusion_support import SITE, bed, feed, messages

BEDS = 6


def _run(budget_ms: float, monkeypatch) -> tuple[dict[str, object], list[int]]:
    """Every bed's first accepted calibration, and the windows evaluated per tick."""
    evaluate = beds_mod.Beds._evaluate
    evaluated = [0]  # since the last tick (evaluations happen in ticks only)

    def counted(self, *args):
        evaluated[0] += 1
        return evaluate(self, *args)

    monkeypatch.setattr(beds_mod.Beds, "_evaluate", counted)
    sim = simulate_session(seed=11, duration_s=8.0)  # the same still start on every bed,
    msgs = sorted(  # the same arrival times too
        (
            m
            for b in range(BEDS)
            for m in messages(sim, f"u{b}", kind=IMU, rng=np.random.default_rng(3))
        ),
        key=lambda m: m[0],
    )
    cfg = parse_clinic_config(
        {"site": SITE, "beds": [bed(b + 1, f"u{b}", "right") for b in range(BEDS)]}
    )
    eng = FusionEngine(cfg, FusionSettings(site=SITE, auto_calibration_ms_per_tick=budget_ms))
    first: dict[str, object] = {}
    counts: list[int] = []
    for drained in feed(eng, msgs):
        counts.append(evaluated[0])
        evaluated[0] = 0
        for o in drained:
            if isinstance(o, CalibrationOut) and o.msg.ok:
                first.setdefault(o.msg.bed, o.msg)
    monkeypatch.setattr(beds_mod.Beds, "_evaluate", evaluate)
    return first, counts


def test_beds_still_at_once_take_turns_and_calibrate_on_the_same_windows(monkeypatch) -> None:
    free, free_counts = _run(1000.0, monkeypatch)
    budgeted, counts = _run(0.0, monkeypatch)  # one window per tick
    assert len(free) == len(budgeted) == BEDS  # every bed calibrated either way
    assert max(free_counts) >= BEDS  # unbudgeted: every bed's window in one tick
    assert max(counts) == 1  # budgeted: one evaluation per tick, the beds in turn
    for b, cal in free.items():
        other = budgeted[b]
        assert (other.window_start_ns, other.window_end_ns) == (
            cal.window_start_ns,
            cal.window_end_ns,
        ), b
        assert [s.sensor_to_segment for s in other.sensors] == [
            s.sensor_to_segment for s in cal.sensors
        ], b
