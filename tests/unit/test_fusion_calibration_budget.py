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


def test_a_late_tick_has_the_budget_of_the_intervals_it_missed(monkeypatch) -> None:
    """A fake CPU clock: each window costs `cost_s`; the next tick comes `gap_s` after the
    previous one ended (20 ms: on time; more: a busy loop). 10 ms per 20 ms interval."""

    def most_per_tick(gap_s: float, cost_s: float) -> tuple[int, int]:
        clock = [0.0]
        evaluate, tick = beds_mod.Beds._evaluate, beds_mod.Beds.tick
        evaluated = [0, 0]  # this tick, most in a tick

        def costly(self, *args):
            clock[0] += cost_s
            evaluated[0] += 1
            evaluated[1] = max(evaluated[1], evaluated[0])
            return evaluate(self, *args)

        def later(self, now_ns):
            clock[0] += gap_s
            evaluated[0] = 0
            tick(self, now_ns)

        monkeypatch.setattr(beds_mod.Beds, "cpu_clock", staticmethod(lambda: clock[0]))
        monkeypatch.setattr(beds_mod.Beds, "_evaluate", costly)
        monkeypatch.setattr(beds_mod.Beds, "tick", later)
        first, _ = _run(10.0, monkeypatch)
        monkeypatch.setattr(beds_mod.Beds, "tick", tick)
        return evaluated[1], len(first)

    # On time: 10 ms, so windows start at 0, 4.5 and 9 ms of it (3); late by 60 ms: 40 ms,
    # every bed's window (6 of the 9 it allows).
    assert most_per_tick(0.02, 0.0045) == (3, BEDS)
    assert most_per_tick(0.08, 0.0045) == (BEDS, BEDS)
    # Capped at 4 intervals (40 ms: windows at 0, 9, ..., 36 ms), however late the tick.
    assert most_per_tick(0.02, 0.009) == (2, BEDS)
    assert most_per_tick(1.0, 0.009) == (5, BEDS)
