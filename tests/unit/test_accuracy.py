"""Accuracy regression: the simulator's Table 4 session at 60 Hz with ±3° mounting error.

Elbow flexion and forearm pronation RMSE against the simulator's truth, static calibration
alone and with the functional calibration, for (1) ideal sensor orientations and (2) the raw
IMU samples through fusion's engine (VQF, session clock, auto static calibration) and the
kinematics pipeline. The figures themselves come from `benchmarks/accuracy.py` (same code).
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.accuracy import ideal, session, through_fusion

PAPER = (3.82, 3.46)  # the paper's flexion and pronation RMSE against optical capture
SEEDS = (0, 1, 2, 3)


def mean(rs, attr: str) -> np.ndarray:
    return np.mean([getattr(r, attr) for r in rs], axis=0)


@pytest.mark.parametrize("arm", ["right", "left"])
def test_ideal_orientations_functional_removes_the_mounting_error(arm: str) -> None:
    rs = [ideal(session(misalign=3.0, seed=k, arm=arm)) for k in SEEDS]
    st, fu = mean(rs, "static"), mean(rs, "functional")
    assert st[1] > 0.5  # the static frames leave a pronation error (heading about the long axis)
    assert fu[1] < 0.6 * st[1]
    assert any(r.estimate.ok for r in rs)
    for r in rs:
        assert r.functional[0] <= r.static[0] + 1e-6 and r.functional[1] <= r.static[1] + 1e-6
        if r.estimate.ok:  # perfect orientations: an accepted estimate is exact
            assert max(r.functional) < 0.01


def test_fusion_path_3deg_static_and_functional() -> None:
    pytest.importorskip("services.fusion.engine")
    rs = [through_fusion(session(misalign=3.0, seed=k)) for k in SEEDS]
    st, fu = mean(rs, "static"), mean(rs, "functional")
    # Static-only: VQF-limited flexion, pronation with the mounting error; far below the paper.
    assert st[0] < 1.0 and st[1] < 1.5
    assert st[0] < PAPER[0] and st[1] < PAPER[1]
    # Functional: pronation clearly lower, flexion no worse; never worse per session.
    assert fu[1] < 0.85 * st[1] and fu[1] < 0.9
    assert fu[0] <= st[0] + 0.02
    assert any(r.estimate.ok for r in rs)
    for r in rs:
        assert r.functional[1] <= r.static[1] + 0.02
        assert r.functional[0] <= r.static[0] + 0.05
        assert r.live_accepted == r.estimate.ok  # the live pipeline takes the same decision
        # The live pipeline's analytics count the protocol exactly.
        assert r.live_counts == {"flexion_90": 5, "flexion_max": 5, "pronation": 5}


def test_fusion_path_well_mounted_is_never_made_worse() -> None:
    pytest.importorskip("services.fusion.engine")
    for k in (0, 3):
        r = through_fusion(session(misalign=0.0, seed=k))
        assert max(r.static) < 1.0
        assert r.functional[0] <= r.static[0] + 1e-9 and r.functional[1] <= r.static[1] + 1e-9
