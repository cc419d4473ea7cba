"""Functional calibration's kept repetitions as arrays: the same bits as the per-repetition
path they replace (each repetition's axis solved once, sums in the same order)."""

from __future__ import annotations

from collections import deque

import numpy as np

from services.kinematics.functional import (
    MAX_REPS,
    Z_AXIS,
    AxisEstimate,
    AxisRepetition,
    RepStack,
    _RepBuffer,
    axis_estimate,
)


def repetitions(n: int, *, seed: int = 0, odd_every: int = 0) -> list[AxisRepetition]:
    """`n` repetitions of 2 streams of increments about Z (0.5° noise); every `odd_every`-th
    about an axis 10° off (an outlier)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        scat, exc, cnt = np.zeros((2, 3, 3)), np.zeros(2), np.zeros(2, dtype=np.int64)
        for k in range(2):
            m = int(rng.integers(5, 40))
            axis = np.array([np.sin(np.deg2rad(10.0)), 0.0, np.cos(np.deg2rad(10.0))])
            axis = axis if odd_every and i % odd_every == 0 else Z_AXIS
            u = (axis + np.deg2rad(0.5) * rng.standard_normal((m, 3))) * rng.uniform(
                0.01, 0.1, (m, 1)
            )
            scat[k], exc[k], cnt[k] = u.T @ u, np.linalg.norm(u, axis=1).sum(), m
        out.append(AxisRepetition(scat, exc, cnt, 1_000_000 * (i + 1), 90.0))
    return out


def reference_axis_estimate(
    reps: list[AxisRepetition], stream: int, prior: np.ndarray, *, max_spread_deg: float
) -> AxisEstimate:
    """The per-estimate path: every repetition's eigenproblem again, Python sums."""
    s = np.stack([r.scatter[stream] for r in reps])
    rep_axes = np.linalg.eigh(s)[1][:, :, 2]
    keep = np.ones(len(reps), dtype=bool)
    for _ in range(2):
        w, v = np.linalg.eigh(s[keep].sum(axis=0))
        axis = v[:, 2] if v[:, 2] @ prior >= 0 else -v[:, 2]
        ratio = float(np.sqrt(max(w[1], 0.0) / w[2])) if w[2] > 0 else 1.0
        off = np.rad2deg(np.arccos(np.clip(np.abs(rep_axes @ axis), -1.0, 1.0)))
        keep = off <= max_spread_deg
        if not keep.any():
            keep = off <= off.min()
    rep_axes = rep_axes * np.where(rep_axes @ axis < 0, -1.0, 1.0)[:, None]
    used = [r for r, k in zip(reps, keep, strict=True) if k]
    return AxisEstimate(
        axis=axis,
        rep_axes=rep_axes[keep],
        excitation_deg=float(np.rad2deg(sum(r.excitation[stream] for r in used))),
        increments=int(sum(r.count[stream] for r in used)),
        axis_ratio=ratio,
        spread_deg=float(off[keep].max()),
        from_prior_deg=float(np.rad2deg(np.arccos(np.clip(abs(axis @ prior), -1.0, 1.0)))),
        outliers=int((~keep).sum()),
    )


def assert_same_bits(a: AxisEstimate, b: AxisEstimate) -> None:
    for name in ("axis", "rep_axes"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
    for name in ("excitation_deg", "increments", "axis_ratio", "spread_deg", "from_prior_deg"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.outliers == b.outliers


def test_the_buffer_keeps_the_newest_max_reps_in_order_past_its_capacity() -> None:
    reps = repetitions(2 * MAX_REPS + 17, seed=1)
    buf, done = _RepBuffer(2), deque(maxlen=MAX_REPS)
    for i, r in enumerate(reps):
        buf.append(r)
        done.append(r)
        if i % 37 == 0 or i >= 2 * MAX_REPS - 2:  # across the move to the front
            st, ref = buf.stack(), RepStack.of(list(done))
            assert len(st) == min(i + 1, MAX_REPS)
            for x, y in zip(st.fields(), ref.fields(), strict=True):
                assert np.array_equal(x, y)
    assert buf.stack().t_end_ns[0] == reps[-MAX_REPS].t_end_ns
    assert buf.stack().t_end_ns[-1] == reps[-1].t_end_ns


def test_axis_estimate_from_the_stack_has_the_per_estimate_bits() -> None:
    reps = repetitions(MAX_REPS, seed=2, odd_every=7)
    buf = _RepBuffer(2)
    for r in reps:
        buf.append(r)
    for stream in (0, 1):
        ref = reference_axis_estimate(reps, stream, Z_AXIS, max_spread_deg=2.0)
        assert ref.outliers == len(range(0, MAX_REPS, 7))  # the odd ones left out
        assert_same_bits(axis_estimate(reps, stream, Z_AXIS, max_spread_deg=2.0), ref)
        assert_same_bits(axis_estimate(buf.stack(), stream, Z_AXIS, max_spread_deg=2.0), ref)
    # A rising repetition after the completed ones (the stack plus one).
    head = RepStack.of(reps[:-1]).plus(reps[-1])
    assert_same_bits(
        axis_estimate(head, 0, Z_AXIS, max_spread_deg=2.0),
        reference_axis_estimate(reps, 0, Z_AXIS, max_spread_deg=2.0),
    )


def test_the_scatter_sum_adds_in_pythons_order() -> None:
    reps = repetitions(150, seed=3)
    got = RepStack.of(reps).scatter_sum(0)
    want = sum(r.scatter[0] for r in reps)
    assert got.tobytes() == want.tobytes()
    # pairwise (np.sum over a flattened axis) would not be guaranteed: the order matters
    assert np.allclose(got, np.stack([r.scatter[0] for r in reps]).sum(axis=0), rtol=1e-12)


def test_repeated_estimates_of_a_well_mounted_session_are_equal_and_independent() -> None:
    """Stage 1 of the hinge (nothing significant) is solved once and handed out as copies."""
    from scipy.spatial.transform import Rotation

    from schemas.quat import from_rotation
    from services.kinematics.functional import FunctionalCalibrator, corrections

    rate = 60.0
    tt = np.arange(0, 12.0, 1 / rate)
    flex = np.concatenate([np.zeros(120), 60.0 * (1 - np.cos(2 * np.pi * tt / 3.0))])
    rng = np.random.default_rng(2)
    r = Rotation.from_euler("ZXY", np.deg2rad(np.column_stack([flex, 0 * flex, 0 * flex])))
    r = r * Rotation.from_rotvec(np.deg2rad(0.3) * rng.standard_normal((len(r), 3)))
    t_ns, q = (np.arange(len(flex)) / rate * 1e9).astype(np.int64), from_rotation(r)
    cal = FunctionalCalibrator()
    results = []
    for i in range(0, len(t_ns), 30):
        cal.push(t_ns[i : i + 30], q[i : i + 30])
        if cal.has_news:
            results.append(cal.estimate())
    assert len(results) >= 3 and all(x.not_significant for x in results)
    kp, kd = corrections(Z_AXIS, Z_AXIS)
    for x in results:
        assert x.k_prox.tobytes() == kp.tobytes() and x.k_dist.tobytes() == kd.tobytes()
    results[0].k_prox[:] = np.nan  # one result's arrays are its own
    assert np.isfinite(cal.estimate().k_prox).all()
