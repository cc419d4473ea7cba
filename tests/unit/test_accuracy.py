"""Accuracy regression: the simulator's Table 4 session at 60 Hz with 0, 3 and 6° mounting error.

Elbow flexion and forearm pronation RMSE against the simulator's truth, static calibration
alone and with the functional calibration, for (1) ideal sensor orientations and (2) the raw
IMU samples through fusion's engine (VQF, session clock, auto static calibration) and the
kinematics pipeline: offline (the estimate from the whole session applied to all of it) and
live (what the pipeline published, the estimate applied from its acceptance on). The figures
themselves come from `benchmarks/accuracy.py` (same code).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from benchmarks.accuracy import Result, ideal, session, through_fusion

PAPER = (3.82, 3.46)  # the paper's flexion and pronation RMSE against optical capture
SEEDS = (0, 1, 2, 3)


def mean(rs, attr: str) -> np.ndarray:
    return np.mean([getattr(r, attr) for r in rs], axis=0)


@cache
def fused(misalign: float) -> tuple[Result, ...]:
    """The fusion path of every seed (computed once for all the tests below)."""
    pytest.importorskip("services.fusion.engine")
    return tuple(through_fusion(session(misalign=misalign, seed=k)) for k in SEEDS)


@pytest.mark.parametrize("arm", ["right", "left"])
def test_ideal_orientations_functional_removes_the_mounting_error(arm: str) -> None:
    rs = [ideal(session(misalign=3.0, seed=k, arm=arm)) for k in SEEDS]
    st, fu = mean(rs, "static"), mean(rs, "functional")
    assert st[1] > 0.5  # the static frames leave a pronation error (heading about the long axis)
    assert fu[1] < 0.2 * st[1]
    assert sum(r.estimate.ok for r in rs) >= 3
    for r in rs:
        assert r.functional[0] <= r.static[0] + 1e-6 and r.functional[1] <= r.static[1] + 1e-6
        if r.estimate.ok:  # perfect orientations: an accepted estimate is exact
            assert max(r.functional) < 0.01


def test_fusion_path_3deg_static_and_functional() -> None:
    rs = fused(3.0)
    st, fu = mean(rs, "static"), mean(rs, "functional")
    # Static-only: VQF-limited flexion, pronation with the mounting error; far below the paper.
    assert st[0] < 1.0 and st[1] < 1.5
    assert st[0] < PAPER[0] and st[1] < PAPER[1]
    # Functional (whole session): pronation down to the filter's level, flexion no worse.
    assert fu[1] < 0.5 * st[1] and fu[1] < 0.4
    assert fu[0] <= st[0] + 0.02
    assert all(r.estimate.ok for r in rs)
    for r in rs:
        assert r.functional[1] <= r.static[1] + 0.02
        assert r.functional[0] <= r.static[0] + 0.05
        assert r.live_accepted == r.estimate.ok  # the live pipeline takes the same decision
        # The live pipeline's analytics count the protocol exactly.
        assert r.live_counts == {"flexion_90": 5, "flexion_max": 5, "pronation": 5}


@pytest.mark.parametrize("misalign", [3.0, 6.0])
def test_fusion_path_live_calibration_is_clearly_better(misalign: float) -> None:
    rs = fused(misalign)
    st, lv = mean(rs, "static"), mean(rs, "live")
    # Accepted from the flexions (~13-16 s into the session), applied live from then on.
    assert lv[1] <= 0.6 * st[1]
    assert lv[0] <= st[0] + 0.02
    for r in rs:
        assert r.live_accepted and r.live_accepted_s < 20.0
        assert r.live[1] < r.static[1] and r.live[0] <= r.static[0] + 0.05


def test_fusion_path_well_mounted_is_never_made_worse() -> None:
    rs = fused(0.0)
    st, fu, lv = mean(rs, "static"), mean(rs, "functional"), mean(rs, "live")
    assert max(st) < 1.0
    assert lv[1] <= st[1] + 0.05 and lv[0] <= st[0] + 0.02
    assert fu[1] <= st[1] + 0.02 and fu[0] <= st[0] + 0.02
    for r in rs:
        assert r.live[1] <= r.static[1] + 0.05 and r.live[0] <= r.static[0] + 0.02
        assert r.functional[1] <= r.static[1] + 0.02 and r.functional[0] <= r.static[0] + 0.02
