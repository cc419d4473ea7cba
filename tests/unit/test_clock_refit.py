"""The session clock's Python-float refit against the numpy one it replaced, bit for bit.

`OldClock` is the clock with the refit, replan and mapping of 949261e (numpy arrays; its fit is
`fit_lower_envelope`, which the offline clock still uses), copied here as the reference; both
clocks take the same observation sequences (drift beyond the bound, host clock steps, gaps,
reboots, reordering, duplicates, late samples, zero jitter, points on a grid) and must hold
the same model, the same mapping pieces and issue the same session times.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.fusion.clock import (
    SessionClock,
    _fit_lists,
    _lower_hull,
    _lower_hull_lists,
    _minmax,
    _np_sum,
    fit_lower_envelope,
)

HOST0 = 1_700_000_000_000_000_000


class OldClock(SessionClock):
    __slots__ = ()

    def _refit(self) -> bool:
        origin = self._t_origin or 0
        pts = np.array(list(self._buckets.values()), dtype=np.int64)
        c, s = fit_lower_envelope(
            (pts[:, 1] - origin).astype(np.float64),
            pts[:, 0].astype(np.float64),
            max_slope=self.max_slope,
            min_span_us=self.min_span_us,
        )
        self._c, self._s = c, s
        return self._replan()

    def _replan(self) -> bool:
        if self._max_issued is None or len(self._p_start) == 0:
            start = int(min(v[1] for v in self._buckets.values()))
            self._set_pieces([start], [int(self.model_ns(start))], [1000.0 + self._s])
            return False
        tb = self._max_issued
        nb = int(self.map(np.array([tb], dtype=np.int64), _issue=False)[0])
        err = float(self.model_ns(tb)) - nb
        if abs(err) > self.step_ns:
            self._set_pieces([tb], [int(self.model_ns(tb))], [1000.0 + self._s])
            self.resets += 1
            return True
        target = float(self.model_ns(int(tb + self.slew_us)))
        rate = float(np.clip((target - nb) / self.slew_us, 500.0, 2000.0))
        keep = self._p_start >= tb - self.history_us
        keep[-1] = True
        self._set_pieces(
            [*self._p_start[keep].tolist(), tb],
            [*self._p_ns[keep].tolist(), nb],
            [*self._p_rate[keep].tolist(), rate],
        )
        return False

    def _set_pieces(self, start: list[int], ns: list[int], rate: list[float]) -> None:
        self._p_start = np.asarray(start, dtype=np.int64)
        self._p_ns = np.asarray(ns, dtype=np.int64)
        self._p_rate = np.asarray(rate, dtype=np.float64)
        self._l_start, self._l_ns, self._l_rate = int(start[-1]), int(ns[-1]), float(rate[-1])

    def map(self, t_us: np.ndarray, *, _issue: bool = True) -> np.ndarray:
        t = np.asarray(t_us, dtype=np.int64)
        if self._l_start is None:
            raise RuntimeError("SessionClock.map called before any observation")
        if len(t) == 0:
            return np.zeros(0, dtype=np.int64)
        tmin, tmax = _minmax(t)
        if tmin >= self._l_start:
            out = np.rint((t - self._l_start) * self._l_rate).astype(np.int64)
            out += self._l_ns
        else:
            i = np.clip(np.searchsorted(self._p_start, t, side="right") - 1, 0, None)
            out = self._p_ns[i] + np.rint((t - self._p_start[i]) * self._p_rate[i]).astype(np.int64)
        if _issue and (self._max_issued is None or tmax > self._max_issued):
            self._max_issued = tmax
        return out


def state(clock: SessionClock) -> tuple:
    """Everything a refit sets, as Python values (arrays or lists alike)."""
    return (
        clock._c,
        clock._s,
        [int(v) for v in clock._p_start],
        [int(v) for v in clock._p_ns],
        [float(v) for v in clock._p_rate],
        clock._l_start,
        clock._l_ns,
        clock._l_rate,
        clock._max_issued,
        clock.resets,
    )


def test_np_sum_is_numpy_mean_bit_for_bit():
    rng = np.random.default_rng(7)
    for n in [*range(1, 140), 200, 257, 300, 1000]:
        for scale in (1.0, 1e6, 6e7, 1e13):
            a = (rng.random(n) * scale).tolist()
            assert _np_sum(a, 0, n) / n == float(np.mean(np.array(a))), (n, scale)
    # Bucket times: µs offsets that float sums round differently in different orders.
    for n in range(2, 130):
        a = [float(k * 1_000_000 + int(v)) for k, v in enumerate(rng.integers(0, 999_999, n))]
        assert _np_sum(a, 0, n) / n == float(np.mean(np.array(a))), n


def point_sets():
    """(t, y) bucket minima: random, drifting, collinear, steps, ties at the mean, clipped."""
    rng = np.random.default_rng(3)
    for _ in range(400):
        n = int(rng.integers(1, 70))
        t = np.sort(rng.choice(np.arange(0, 80_000_000, 1000), n, replace=False)).astype(float)
        drift = rng.choice([0.0, 40e-3, -90e-3, 0.7, -2.0])  # ns/µs; beyond 0.5 is clipped
        y = HOST0 + 400_000 + drift * t + rng.exponential(4e6, n).round()
        yield t, y
        yield t, HOST0 + drift * t  # collinear: every hull test is a tie
        step = y.copy()
        step[n // 2 :] += 2e9  # host clock step in the window
        yield t, step
    for n in range(2, 12):
        t = np.arange(n) * 1e6  # on a grid: the mean time lands on a vertex for odd n
        yield t, HOST0 + np.abs(t - t[n // 2])
        yield t, HOST0 - np.abs(t - t[n // 2])
        yield t, np.full(n, float(HOST0))
    yield np.array([0.0, 1e6]), np.array([float(HOST0), float(HOST0)])  # below min span
    yield np.array([5e6]), np.array([float(HOST0)])


def test_lower_hull_lists_equals_numpy_hull():
    sizes = set()
    for t, y in point_sets():
        hull = _lower_hull_lists(t.tolist(), y.tolist())
        assert hull == _lower_hull(t, y)
        sizes.add(len(hull))
    assert {1, 2, 3} <= sizes and max(sizes) > 5  # collinear, tents and noisy hulls met


@pytest.mark.parametrize("min_span_us", [2e6, 0.0])
def test_fit_lists_equals_numpy_fit(min_span_us):
    count = 0
    for t, y in point_sets():
        old = fit_lower_envelope(t, y, max_slope=0.5, min_span_us=min_span_us)
        assert _fit_lists(t.tolist(), y.tolist(), 0.5, min_span_us) == old
        count += 1
    assert count > 1000


def sequences(seed: int):
    """Observation batches of one unit: (t_us, host ns) arrays and how to feed them."""
    rng = np.random.default_rng(seed)
    drift = rng.choice([0.0, 40.0, -100.0, 700.0])  # ppm; 700 is past the 500 ppm bound
    jitter = rng.choice([0.0, 4e6])  # 0: every bucket minimum on one line
    t_unit, t_host = 7_000_000, HOST0
    batches = []
    for _ in range(int(rng.integers(2500, 4500))):  # 20 ms passes: 50 to 90 s
        event = rng.random()
        if event < 0.003:
            t_host += int(2e9)  # host clock step
        elif event < 0.006:
            gap = int(rng.integers(2, 30)) * 1_000_000  # a hole in the data
            t_unit, t_host = t_unit + gap, t_host + gap * 1000
        elif event < 0.007:
            t_unit = int(rng.integers(0, 3_000_000))  # reboot
        k = int(rng.integers(1, 3))
        t = t_unit + np.arange(k) * 16_667
        h = t_host + (np.arange(k) * 16_667 * 1000 * (1 - drift * 1e-6)).astype(np.int64)
        h = h + 400_000 + rng.exponential(jitter, k).astype(np.int64)  # jitter 0: zeros
        if rng.random() < 0.03:
            h = h + int(rng.random() * 250e6)  # WiFi stall
        batches.append((t.astype(np.int64), h.astype(np.int64)))
        if rng.random() < 0.05:
            batches.append(batches[-1])  # another sensor of the unit: the same pairs
        t_unit += 20_000
        t_host += int(20_000 * 1000 * (1 - drift * 1e-6))
    for i in np.flatnonzero(rng.random(len(batches) - 1) < 0.05):  # reordered batches
        batches[i], batches[i + 1] = batches[i + 1], batches[i]
    for i in np.flatnonzero(rng.random(len(batches)) < 0.02):  # a late sample with a batch
        j = max(0, i - int(rng.integers(1, 400)))
        t = np.concatenate([batches[j][0][:1], batches[i][0]])
        h = np.concatenate([batches[j][1][:1] + 30_000_000, batches[i][1]])
        batches[i] = (t, h)
    return batches


# The defaults restart the mapping before a slew saturates; the second set slews a 2 s host step
# at the rate bound and keeps 1 s of pieces.
KWARGS = [{}, {"step_s": 5.0, "slew_s": 0.5, "history_s": 1.0, "window_s": 20.0}]


@pytest.mark.parametrize("kwargs", KWARGS)
@pytest.mark.parametrize("seed", range(6))
def test_clock_equals_numpy_clock(seed, kwargs):
    new, old = SessionClock(**kwargs), OldClock(**kwargs)
    refits = 0
    for t, h in sequences(seed):
        use_row = len(t) == 1 or bool(np.all(np.diff(t) > 0))
        outs = []
        for clock in (new, old):
            before = clock._c, clock._s, clock._l_start
            r = None
            if use_row:
                y = h - t * 1000
                i = int(y.argmin())
                r = clock.observe_row(int(t[0]), int(t[-1]), int(y[i]), int(t[i]))
            if r != 0:
                clock.observe(t, h, jumped=None if r is None else False)
            outs.append(clock.map(t))
            outs.append(clock.map(t - 3_000_000))  # older pieces (the slow path)
            outs.append(clock.map(t - 12_000_000))  # before the kept pieces
            refits += before != (clock._c, clock._s, clock._l_start)
        assert state(new) == state(old)
        for a, b in zip(outs[:3], outs[3:], strict=True):
            np.testing.assert_array_equal(a, b)
    assert refits > 2 * 100  # both clocks refitted, many times
    assert new.resets == old.resets
