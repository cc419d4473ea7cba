"""Session clock: unit t_us -> host ns under drift, one-sided jitter, reordering and reboots."""

from __future__ import annotations

import numpy as np
import pytest

from services.fusion.clock import SessionClock, fit_lower_envelope

HOST0 = 1_700_000_000_000_000_000
MIN_DELAY_NS = 400_000  # the smallest network delay: the clock estimates sample time + this


def stream(*, drift_ppm: float, seconds: float = 90.0, fs: float = 60.0, seed: int = 0):
    """True host times of the samples, unit t_us, and receive times with jitter."""
    rng = np.random.default_rng(seed)
    n = int(seconds * fs)
    t_true = np.arange(n) / fs
    t_us = (7_000_000 + t_true * 1e6 * (1 + drift_ppm * 1e-6)).astype(np.int64)
    h_true = HOST0 + (t_true * 1e9).astype(np.int64)
    delay = MIN_DELAY_NS + rng.exponential(4e6, n).astype(np.int64)  # mean 4 ms, one-sided
    spikes = rng.random(n) < 0.03
    delay[spikes] += (rng.random(spikes.sum()) * 250e6).astype(np.int64)  # WiFi stalls
    return t_true, t_us, h_true, h_true + delay


def reorder(n: int, *, p: float, seed: int) -> np.ndarray:
    idx = np.arange(n)
    rng = np.random.default_rng(seed)
    for i in np.flatnonzero(rng.random(n - 1) < p):
        idx[i], idx[i + 1] = idx[i + 1], idx[i]
    return idx


def run(clock: SessionClock, t_us, h, order, batch=3):
    out = np.zeros(len(t_us), dtype=np.int64)
    for k in range(0, len(order), batch):
        j = order[k : k + batch]
        clock.observe(t_us[j], h[j])
        out[j] = clock.map(t_us[j])
    return out


@pytest.mark.parametrize("drift_ppm", [100.0, -100.0])
def test_drift_jitter_and_reordering_stay_within_a_millisecond(drift_ppm: float) -> None:
    t_true, t_us, h_true, h = stream(drift_ppm=drift_ppm)
    order = reorder(len(t_us), p=0.1, seed=1)
    clock = SessionClock()
    out = run(clock, t_us, h, order)
    err_ms = (out - (h_true + MIN_DELAY_NS)) / 1e6
    # From the first second the error is bounded by the jitter floor; after the drift fit has
    # a few seconds of data it is sub-millisecond (100 ppm alone would be 9 ms over 90 s).
    assert np.abs(err_ms[t_true > 1]).max() < 3.0
    assert np.abs(err_ms[t_true > 10]).max() < 1.0
    assert clock.drift_ppm == pytest.approx(-drift_ppm, abs=5)  # unit fast: host/unit slope < 0


def test_mapping_is_monotonic_and_the_same_for_every_sensor_of_a_unit() -> None:
    _, t_us, _, h = stream(drift_ppm=80.0, seconds=30)
    clock = SessionClock()
    a = np.zeros(len(t_us), dtype=np.int64)
    b = np.zeros(len(t_us), dtype=np.int64)
    order = reorder(len(t_us), p=0.2, seed=3)
    for k in range(0, len(t_us), 4):
        j = order[k : k + 4]
        # Sensor 0 then sensor 1 of the same frames (same t_us, same receive times).
        clock.observe(t_us[j], h[j])
        a[j] = clock.map(t_us[j])
        clock.observe(t_us[j], h[j])
        b[j] = clock.map(t_us[j])
    assert np.array_equal(a, b)
    s = np.argsort(t_us)
    assert np.all(np.diff(a[s]) > 0)


def test_a_model_update_never_moves_an_issued_time() -> None:
    _, t_us, _, h = stream(drift_ppm=100.0, seconds=20)
    clock = SessionClock()
    clock.observe(t_us[:60], h[:60])
    first = clock.map(t_us[:60])
    clock.observe(t_us[60:600], h[60:600])  # many refits later
    assert np.array_equal(clock.map(t_us[:60]), first)


def test_lower_envelope_ignores_delayed_points() -> None:
    t = np.arange(30) * 1e6  # one point per second, µs
    y = 5e6 + 0.1 * t  # 100 ppm
    y_jit = y + np.where(np.arange(30) % 3 == 0, 80e6, 0.0)  # every third point 80 ms late
    c, s = fit_lower_envelope(t, y_jit, max_slope=0.5, min_span_us=2e6)
    assert s == pytest.approx(0.1, rel=1e-6)
    assert c == pytest.approx(5e6, abs=1.0)


def test_reboot_restarts_the_clock() -> None:
    _, t_us, _, h = stream(drift_ppm=0.0, seconds=10)
    clock = SessionClock()
    clock.observe(t_us, h)
    clock.map(t_us)
    t2 = np.arange(60, dtype=np.int64) * 16_667 + 1000  # unit rebooted: t_us near 0
    h2 = h[-1] + 2_000_000_000 + np.arange(60) * 16_666_667
    assert clock.restarts_with(t2, h2)
    assert clock.observe(t2, h2) is True
    out = clock.map(t2)
    assert abs(out[0] - h2[0]) < 1_000_000  # anchored on the new receive times


def test_forward_jump_of_the_unit_clock_restarts_it() -> None:
    _, t_us, _, h = stream(drift_ppm=0.0, seconds=10)
    clock = SessionClock()
    clock.observe(t_us, h)
    t2 = t_us[-1] + 3_600_000_000 + np.arange(30, dtype=np.int64) * 16_667  # +1 h unit time
    h2 = h[-1] + 1_000_000_000 + np.arange(30) * 16_666_667  # +1 s host time
    assert clock.restarts_with(t2, h2)
    assert clock.observe(t2, h2) is True
    assert abs(clock.map(t2)[0] - h2[0]) < 1_000_000
    # An ordinary next batch is no restart.
    assert not clock.restarts_with(t2 + 500_000, h2 + 500_000_000)
