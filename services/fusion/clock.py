"""Session clock: one unit's microsecond clock mapped onto the host clock (docs/clock.md).

Every sample carries the unit time `t_us` and the host receive time `t_host_ns`. The receive
time is the sample time plus a one-sided network delay (never negative), and the unit clock
drifts against the host clock (crystal tolerance, up to ~100 ppm). With
`y = t_host_ns - 1000 * t_us` (ns), the points lie on or above the line
`y = c + s * t_us` (offset c, drift s in ns/µs); the delay only pushes points up. So the
estimate is the lower envelope: the minimum `y` per bucket of unit time (default 1 s) over a
sliding window (default 60 s), and the line supporting the lower convex hull of those minima at
their mean time (the classic convex-hull skew estimator). Arrival order does not matter (minima
per bucket), so reordering is harmless, and a delayed sample cannot drag the estimate.

The output mapping is piecewise linear and continuous: a model update never moves the mapping of
times already issued, it starts a new piece at the newest issued time whose rate slews onto the
new model over `slew_s`. So the output is monotonic in `t_us`, and two sensors of one unit (same
`t_us`) always get the same session time, whatever order their batches come in. Only a reboot
(t_us back by more than `reboot_back_s`) or an error beyond `step_s` restarts the mapping.
"""

from __future__ import annotations

import itertools

import numpy as np

_NS_PER_US = 1000.0


def _minmax(t: np.ndarray) -> tuple[int, int]:
    """min, max as ints; via a list for small arrays (cheaper than two numpy reductions)."""
    if len(t) <= 64:
        v = t.tolist()
        return min(v), max(v)
    return int(t.min()), int(t.max())


def _lower_hull(t_arr: np.ndarray, y_arr: np.ndarray) -> list[int]:
    """Indices of the lower convex hull of points sorted by t (Andrew's monotone chain)."""
    t, y = t_arr.tolist(), y_arr.tolist()  # Python floats: cheaper to index than numpy
    hull: list[int] = []
    for i in range(len(t)):
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # Drop b if it lies on or above the chord a -> i (not a lower-hull vertex).
            if (y[b] - y[a]) * (t[i] - t[a]) >= (y[i] - y[a]) * (t[b] - t[a]):
                hull.pop()
            else:
                break
        hull.append(i)
    return hull


def _lower_hull_lists(t: list[float], y: list[float]) -> list[int]:
    """`_lower_hull` on Python lists with the top two hull points in locals: the same
    comparisons on the same floats in the same order, so the same hull."""
    n = len(t)
    if n < 3:
        return list(range(n))
    hull = [0, 1]
    ta, ya, tb, yb = t[0], y[0], t[1], y[1]  # hull[-2], hull[-1]
    for i in range(2, n):
        ti = t[i]
        yi = y[i]
        while (yb - ya) * (ti - ta) >= (yi - ya) * (tb - ta):
            hull.pop()
            tb, yb = ta, ya
            if len(hull) == 1:
                break
            j = hull[-2]
            ta, ya = t[j], y[j]
        hull.append(i)
        ta, ya, tb, yb = tb, yb, ti, yi
    return hull


def _np_sum(a: list[float], lo: int, n: int) -> float:
    """`np.sum` of a[lo:lo + n] in numpy's own order (pairwise: 8 running sums in blocks of up
    to 128), so that `_np_sum(a, 0, n) / n` is bit for bit `np.mean` (tests/unit/test_clock_refit.py
    checks it against the installed numpy)."""
    if n < 8:
        r = 0.0
        for i in range(lo, lo + n):
            r += a[i]
        return r
    if n <= 128:
        r0, r1, r2, r3, r4, r5, r6, r7 = a[lo : lo + 8]
        end = lo + n - n % 8
        for j in range(lo + 8, end, 8):
            r0 += a[j]
            r1 += a[j + 1]
            r2 += a[j + 2]
            r3 += a[j + 3]
            r4 += a[j + 4]
            r5 += a[j + 5]
            r6 += a[j + 6]
            r7 += a[j + 7]
        r = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        for j in range(end, lo + n):
            r += a[j]
        return r
    n2 = n // 2
    n2 -= n2 % 8
    return _np_sum(a, lo, n2) + _np_sum(a, lo + n2, n - n2)


def _fit_lists(
    t: list[float], y: list[float], max_slope: float, min_span_us: float
) -> tuple[float, float]:
    """`fit_lower_envelope` on Python floats already sorted by t (no numpy for ~60 points: the
    live refit's cost); the same operations in the same order, so the same (c, s) bit for bit."""
    s = 0.0
    n = len(t)
    if n >= 2 and t[-1] - t[0] >= min_span_us:
        hull = _lower_hull_lists(t, y)
        tm = _np_sum(t, 0, n) / n
        for a, b in itertools.pairwise(hull):
            if t[a] <= tm <= t[b]:
                s = (y[b] - y[a]) / (t[b] - t[a])
                break
        s = min(max(s, -max_slope), max_slope)  # np.clip
    return min([yi - s * ti for ti, yi in zip(t, y, strict=True)]), s


def fit_lower_envelope(
    t_us: np.ndarray, y_ns: np.ndarray, *, max_slope: float, min_span_us: float
) -> tuple[float, float]:
    """Line `y = c + s * t` under all points, supporting their lower hull at the mean time.

    t_us: (K,) bucket times, µs (any origin); y_ns: (K,) bucket minima of host - unit time, ns.
    max_slope: |s| bound, ns/µs (1e-3 * ppm); min_span_us: below this span s = 0.
    Returns (c, s) with c in ns at t = 0 of `t_us`'s origin.
    """
    order = np.argsort(t_us, kind="stable")
    t, y = t_us[order].astype(np.float64), y_ns[order].astype(np.float64)
    s = 0.0
    if len(t) >= 2 and t[-1] - t[0] >= min_span_us:
        hull = _lower_hull(t, y)
        tm = float(np.mean(t))
        for a, b in itertools.pairwise(hull):
            if t[a] <= tm <= t[b]:
                s = (y[b] - y[a]) / (t[b] - t[a])
                break
        s = float(np.clip(s, -max_slope, max_slope))
    # The line must stay under every point: it touches the lowest one for this slope.
    c = float(np.min(y - s * t))
    return c, s


class SessionClock:
    """Maps one unit's `t_us` to session time (host clock, ns since the Unix epoch).

    Keyword arguments:
      window_s: drift fit window, s of unit time; bucket_s: minimum-per-bucket length, s;
      slew_s: model corrections are spread over this, s; max_drift_ppm: drift bound, ppm;
      min_drift_span_s: shorter fits assume no drift; step_s: larger mapping errors restart the
      mapping (host clock stepped, unit clock jumped); reboot_back_s: t_us going back by more
      than this is a unit reboot; history_s: how far back late samples map on the same pieces.
    """

    __slots__ = (
        "_buckets", "_c", "_fit_cache", "_l_ns", "_l_rate", "_l_start", "_last_bucket",
        "_max_issued", "_max_obs", "_p_arr", "_p_ns", "_p_rate", "_p_start", "_s", "_t_origin",
        "bucket_us", "history_us", "max_slope", "min_span_us", "reboot_back_us", "resets",
        "slew_us", "step_ns", "window_buckets",
    )  # fmt: skip

    def __init__(
        self,
        *,
        window_s: float = 60.0,
        bucket_s: float = 1.0,
        slew_s: float = 2.0,
        max_drift_ppm: float = 500.0,
        min_drift_span_s: float = 2.0,
        step_s: float = 1.0,
        reboot_back_s: float = 1.0,
        history_s: float = 10.0,
    ) -> None:
        self.bucket_us = int(bucket_s * 1e6)
        self.window_buckets = max(2, round(window_s / bucket_s))
        self.slew_us = slew_s * 1e6
        self.max_slope = max_drift_ppm * 1e-6 * _NS_PER_US
        self.min_span_us = min_drift_span_s * 1e6
        self.step_ns = step_s * 1e9
        self.reboot_back_us = int(reboot_back_s * 1e6)
        self.history_us = history_s * 1e6
        self.resets = 0  # reboots and steps
        self.reset()
        self.resets = 0

    def reset(self) -> None:
        """Forget everything (unit reboot): the next observation starts a new mapping."""
        self._buckets: dict[int, tuple[int, int]] = {}  # bucket -> (min y ns, t_us at min)
        self._t_origin: int | None = None  # µs; fit times are relative to it (float precision)
        # The last refit's bucket values and their floats (same origin): a window that slid or
        # whose newest minimum dropped converts only the buckets that changed.
        self._fit_cache: tuple[list, list[float], list[float]] | None = None
        self._c = 0.0  # model offset at t_origin, ns
        self._s = 0.0  # model drift, ns/µs
        self._max_obs: int | None = None
        self._max_issued: int | None = None
        self._last_bucket: int | None = None
        # Mapping pieces: start t_us, session ns at start, rate ns/µs (Python lists: a replan
        # edits a handful; `_pieces` makes the arrays when a late time needs an older piece).
        self._p_start: list[int] = []
        self._p_ns: list[int] = []
        self._p_rate: list[float] = []
        self._p_arr: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._l_start: int | None = None  # the newest piece as Python scalars (fast path)
        self._l_ns = 0
        self._l_rate = 1000.0
        self.resets += 1

    # --- model ---------------------------------------------------------------------------------
    @property
    def drift_ppm(self) -> float:
        """Estimated unit-clock drift against the host clock, ppm (host runs faster if > 0)."""
        return self._s / _NS_PER_US * 1e6

    def model_ns(self, t_us: np.ndarray | int) -> np.ndarray:
        """The current estimate (not slewed): host time at which unit time t_us happened + the
        minimum network delay, ns."""
        t = np.asarray(t_us, dtype=np.int64)
        dt = (t - (self._t_origin or 0)).astype(np.float64)
        return t * 1000 + np.rint(self._c + self._s * dt).astype(np.int64)

    def restarts_with(self, t_us: np.ndarray, t_host_ns: np.ndarray) -> bool:
        """Would `observe(t_us, t_host_ns)` restart the clock? True for a reboot (t_us back by
        more than `reboot_back_s`) or a forward jump of the unit clock against the host clock
        by more than `step_s` (another boot, or a clock set). Callers map what they still hold
        of the old epoch before observing."""
        if self._max_obs is None or len(t_us) == 0:
            return False
        tmin, tmax = _minmax(np.asarray(t_us))
        if tmin < self._max_obs - self.reboot_back_us:
            return True
        if tmax <= self._max_obs + self.reboot_back_us:
            return False  # the common case: a short step forward
        y = np.asarray(t_host_ns, dtype=np.int64) - np.asarray(t_us, dtype=np.int64) * 1000
        i = int(y.argmin())
        expect = self._c + self._s * float(int(t_us[i]) - (self._t_origin or 0))
        return float(y[i]) < expect - self.step_ns

    def observe_row(self, tmin: int, tmax: int, ymin: int, t_ymin: int) -> int | None:
        """`restarts_with` then `observe(..., jumped=False)` for a batch in t_us order given by
        its first and last t_us (µs), its lowest host - 1000 t_us (ns) and the t_us where that
        occurs first (a `filters.PassBlock` row), on Python scalars.

        Returns 0: observed; 1: not a restart, but `observe(t_us, t_host_ns, jumped=False)`
        must still be called with the arrays; None: a restart, or `restarts_with` needs the
        arrays (nothing changed: use `restarts_with` and `observe`).
        """
        m = self._max_obs
        if m is not None:
            if tmin < m - self.reboot_back_us or tmax > m + self.reboot_back_us:
                return None
            if tmax <= m:
                return 0  # nothing new (see `observe`)
            if tmin <= m:
                return 1
        b1 = tmax // self.bucket_us
        if tmin // self.bucket_us != b1:
            return 1
        if self._t_origin is None:
            self._t_origin = tmin
        # `_add_min` and `_observed`, inline (once per unit and pass); tmax > _max_obs here.
        buckets = self._buckets
        cur = buckets.get(b1)
        if cur is None:
            buckets[b1] = (ymin, t_ymin)
            changed = len(buckets) == 1
        elif ymin < cur[0]:
            buckets[b1] = (ymin, t_ymin)
            changed = cur[0] - ymin > 500_000
        else:
            changed = False
        self._max_obs = tmax
        if self._last_bucket is None or b1 > self._last_bucket:
            self._last_bucket = b1
            for old in [k for k in buckets if k <= b1 - self.window_buckets]:
                del buckets[old]
            changed = True
        if changed:
            self._refit()
        return 0

    def observe(
        self, t_us: np.ndarray, t_host_ns: np.ndarray, *, jumped: bool | None = None
    ) -> bool:
        """Add (unit time µs, host receive time ns) pairs, shape (N,), any order.

        jumped: the caller's `restarts_with` answer for these arrays (None: find out here).
        Returns True if this observation restarted the clock (unit reboot or a step).
        """
        t = np.asarray(t_us, dtype=np.int64)
        h = np.asarray(t_host_ns, dtype=np.int64)
        if len(t) == 0:
            return False
        tmin, tmax = _minmax(t)
        restarted = False
        if self._max_obs is not None:
            if tmin < self._max_obs - self.reboot_back_us:
                # Reboot: keep only the samples from the first one that went back.
                first = int(np.argmax(t < self._max_obs - self.reboot_back_us))
                t, h = t[first:], h[first:]
                tmin, tmax = _minmax(t)
                self.reset()
                restarted = True
            elif self.restarts_with(t, h) if jumped is None else jumped:
                # The unit clock jumped forward against the host clock: a new epoch.
                new = t > self._max_obs
                t, h = t[new], h[new]
                tmin, tmax = _minmax(t)
                self.reset()
                restarted = True
            elif tmax <= self._max_obs:
                # Nothing new: the other sensors of a unit repeat the same (t_us, host) pairs,
                # and a late (reordered) sample was delayed, so it cannot lower the envelope.
                return False
            elif tmin <= self._max_obs:
                new = t > self._max_obs
                t, h = t[new], h[new]
                tmin = int(t.min())
        if self._t_origin is None:
            self._t_origin = tmin
        y = h - t * 1000
        b0, b1 = tmin // self.bucket_us, tmax // self.bucket_us
        if b0 == b1:
            changed = self._add(b0, y, t)
        else:
            b = t // self.bucket_us
            changed = False
            for bi in np.unique(b):
                m = b == bi
                changed |= self._add(int(bi), y[m], t[m])
        return self._observed(tmax, b1, changed, restarted)

    def _observed(self, tmax: int, b1: int, changed: bool, restarted: bool) -> bool:
        """The end of `observe`: newest time and bucket, window expiry, refit if needed."""
        self._max_obs = tmax if self._max_obs is None else max(self._max_obs, tmax)
        if self._last_bucket is None or b1 > self._last_bucket:
            self._last_bucket = b1
            for old in [k for k in self._buckets if k <= b1 - self.window_buckets]:
                del self._buckets[old]
            changed = True
        if changed:
            restarted |= self._refit()
        return restarted

    def _add(self, bucket: int, y: np.ndarray, t: np.ndarray) -> bool:
        i = int(y.argmin())
        return self._add_min(bucket, int(y[i]), int(t[i]))

    def _add_min(self, bucket: int, ymin: int, tmin: int) -> bool:
        """A bucket's candidate minimum y (ns) at t_us `tmin`; True if the fit should change."""
        cur = self._buckets.get(bucket)
        if cur is None:
            self._buckets[bucket] = (ymin, tmin)
            return len(self._buckets) == 1
        if ymin < cur[0]:
            self._buckets[bucket] = (ymin, tmin)
            # Refit only for a notable improvement (a refit costs far more than this check).
            return cur[0] - ymin > 500_000
        return False

    def _refit(self) -> bool:
        # Python floats, not numpy: ~60 points, where numpy's per-call overhead dominates. The
        # same float operations in the same order as `fit_lower_envelope` (same bits).
        origin = self._t_origin or 0
        vals = list(self._buckets.values())
        t, y = self._fit_floats(vals, origin)
        self._fit_cache = vals, t, y
        if sorted(t) != t:
            # Buckets are made in time order (only times past the newest open one), so this
            # stable sort (argsort's order) is a safeguard.
            order = sorted(range(len(t)), key=t.__getitem__)
            t, y = [t[i] for i in order], [y[i] for i in order]
        self._c, self._s = _fit_lists(t, y, self.max_slope, self.min_span_us)
        return self._replan()

    def _fit_floats(self, vals: list, origin: int) -> tuple[list[float], list[float]]:
        """Bucket times (µs from `origin`) and minima (ns) as floats: the last refit's floats
        where its buckets are still there (a bucket's floats depend only on its values)."""
        m, k = 0, 0
        if self._fit_cache is not None and vals:
            pv, pt, py = self._fit_cache
            if vals[0] in pv:
                k = pv.index(vals[0])  # expired buckets before it
                m = min(len(pv) - k, len(vals))
                if pv[k : k + m] != vals[:m]:
                    m -= 1  # the previous newest bucket's minimum dropped since
                    if m <= 0 or pv[k : k + m] != vals[:m]:
                        m = 0
        t = [float(v[1] - origin) for v in vals[m:]]
        y = [float(v[0]) for v in vals[m:]]
        if m:
            t = pt[k : k + m] + t
            y = py[k : k + m] + y
        return t, y

    def _model_at(self, t_us: int) -> int:
        """`model_ns` of one time, on Python scalars (rint is round: both round half to even)."""
        return t_us * 1000 + round(self._c + self._s * float(t_us - (self._t_origin or 0)))

    def _replan(self) -> bool:
        """Start a new mapping piece at the newest issued time, slewing onto the model."""
        if self._max_issued is None or not self._p_start:
            start = int(min(v[1] for v in self._buckets.values()))
            self._set_pieces([start], [self._model_at(start)], [1000.0 + self._s])
            return False
        tb = self._max_issued
        if tb >= self._l_start:
            nb = round((tb - self._l_start) * self._l_rate) + self._l_ns  # `map`'s fast path
        else:
            nb = int(self.map(np.array([tb], dtype=np.int64), _issue=False)[0])
        err = float(self._model_at(tb)) - nb
        if abs(err) > self.step_ns:
            # Far off (host clock stepped, unit clock jumped): restart the mapping there.
            self._set_pieces([tb], [self._model_at(tb)], [1000.0 + self._s])
            self.resets += 1
            return True
        target = float(self._model_at(int(tb + self.slew_us)))
        rate = min(max((target - nb) / self.slew_us, 500.0), 2000.0)  # np.clip
        lo = tb - self.history_us
        ps = self._p_start
        # The piece in force at tb (the last) stays, so tb maps continuously.
        keep = [i for i in range(len(ps) - 1) if ps[i] >= lo]
        keep.append(len(ps) - 1)
        self._set_pieces(
            [*(ps[i] for i in keep), tb],
            [*(self._p_ns[i] for i in keep), nb],
            [*(self._p_rate[i] for i in keep), rate],
        )
        return False

    def _set_pieces(self, start: list[int], ns: list[int], rate: list[float]) -> None:
        self._p_start, self._p_ns, self._p_rate = start, ns, rate
        self._p_arr = None
        self._l_start, self._l_ns, self._l_rate = int(start[-1]), int(ns[-1]), float(rate[-1])

    def _pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mapping pieces as arrays (start int64, session ns int64, rate float64)."""
        if self._p_arr is None:
            self._p_arr = (
                np.asarray(self._p_start, dtype=np.int64),
                np.asarray(self._p_ns, dtype=np.int64),
                np.asarray(self._p_rate, dtype=np.float64),
            )
        return self._p_arr

    # --- mapping ---------------------------------------------------------------------------------
    def newest_piece(self, t0_us: int) -> tuple[int, int, float] | None:
        """(start µs, session ns at start, rate ns/µs) of the newest mapping piece if every
        time from `t0_us` on maps on it (the caller's vectorised fast path), else None.
        Whoever maps with it must `issue` the largest time mapped."""
        if self._l_start is None or t0_us < self._l_start:
            return None
        return self._l_start, self._l_ns, self._l_rate

    def newest_piece_issued(self, t0_us: int, t1_us: int) -> tuple[int, int, float] | None:
        """`newest_piece(t0_us)` for times t0_us..t1_us, and `issue(t1_us)` if it is not None
        (one call per sensor and pass)."""
        ls = self._l_start
        if ls is None or t0_us < ls:
            return None
        if self._max_issued is None or t1_us > self._max_issued:
            self._max_issued = t1_us
        return ls, self._l_ns, self._l_rate

    def issue(self, t_max_us: int) -> None:
        """Record that times up to `t_max_us` have been mapped (they never move again)."""
        if self._max_issued is None or t_max_us > self._max_issued:
            self._max_issued = t_max_us

    def map(self, t_us: np.ndarray, *, _issue: bool = True) -> np.ndarray:
        """Session time (ns since the Unix epoch), shape (N,) int64, for unit times t_us (N,) µs.

        Monotonic in t_us; the same t_us always maps to the same value until a restart.
        Call `observe` with at least one sample first.
        """
        t = np.asarray(t_us, dtype=np.int64)
        if self._l_start is None:
            raise RuntimeError("SessionClock.map called before any observation")
        if len(t) == 0:
            return np.zeros(0, dtype=np.int64)
        tmin, tmax = _minmax(t)
        if tmin >= self._l_start:
            # The newest piece (the common case), with Python scalars.
            out = np.rint((t - self._l_start) * self._l_rate).astype(np.int64)
            out += self._l_ns
        else:
            p_start, p_ns, p_rate = self._pieces()
            i = np.clip(np.searchsorted(p_start, t, side="right") - 1, 0, None)
            out = p_ns[i] + np.rint((t - p_start[i]) * p_rate[i]).astype(np.int64)
        if _issue and (self._max_issued is None or tmax > self._max_issued):
            self._max_issued = tmax
        return out
