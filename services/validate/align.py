"""Align the IMU and optical time bases, then resample the reference onto the IMU times.

The two systems start separately and their clocks run at slightly different rates (crystal
error, tens of ppm), so the map from IMU time to Motive time is a line:

    t_ref = offset_s + rate * t_imu          (t_imu seconds from the IMU session's first sample)

1. coarse lag: cross-correlation of the (demeaned) flexion signals on a uniform grid;
2. drift: the local lag of overlapping windows (cross-correlation with sub-sample peak
   interpolation) fitted by a robust straight line -> offset and rate;
3. refine: least squares of the angle difference over (offset, rate), all motions together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal

from services.validate.errors import AlignmentError


@dataclass(frozen=True)
class Alignment:
    """`t_ref = offset_s + rate * t_imu`. Diagnostics: `coarse_lag_s` (t_ref - t_imu from step 1),
    `peak_corr` normalised correlation at that lag, per-window `window_t_s` (K,) IMU seconds and
    `window_lag_s` (K,) local lags, `window_used` (K,) bool (kept by the robust fit)."""

    offset_s: float
    rate: float
    coarse_lag_s: float
    peak_corr: float
    window_t_s: np.ndarray
    window_lag_s: np.ndarray
    window_used: np.ndarray
    refined: bool = False

    @property
    def drift_ppm(self) -> float:
        """How much faster the reference clock runs than the IMU clock, ppm."""
        return (self.rate - 1.0) * 1e6

    @property
    def window_rms_ms(self) -> float:
        """RMS of the kept windows' lags about the fitted line, ms: how well the line holds."""
        if not np.any(self.window_used):
            return float("nan")
        t, lag = self.window_t_s[self.window_used], self.window_lag_s[self.window_used]
        r = lag - (self.offset_s + (self.rate - 1.0) * t)
        return float(np.sqrt(np.mean(r * r)) * 1e3)

    def to_reference(self, t_imu_s: np.ndarray) -> np.ndarray:
        return self.offset_s + self.rate * np.asarray(t_imu_s, dtype=np.float64)


def _as_2d(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def _uniform(t: np.ndarray, x: np.ndarray, grid: np.ndarray, *, max_gap_s: float) -> np.ndarray:
    """Linear resampling of x(t) onto `grid`, NaN in gaps longer than `max_gap_s` and outside."""
    ok = np.isfinite(x) & np.isfinite(t)
    out = np.full(len(grid), np.nan)
    if ok.sum() < 2:
        return out
    tv, xv = t[ok], x[ok]
    pos = np.searchsorted(tv, grid)
    inside = (pos > 0) & (pos < len(tv))
    exact = (pos < len(tv)) & (tv[np.minimum(pos, len(tv) - 1)] == grid)
    gap = np.full(len(grid), np.inf)
    p = pos[inside]
    gap[inside] = tv[p] - tv[p - 1]
    use = (inside & (gap <= max_gap_s)) | exact
    out[use] = np.interp(grid[use], tv, xv)
    return out


def _zero_mean(x: np.ndarray) -> np.ndarray:
    y = x - np.nanmean(x) if np.isfinite(x).any() else np.zeros_like(x)
    return np.where(np.isfinite(y), y, 0.0)


def _parabolic(c: np.ndarray, i: int) -> float:
    """Sub-sample position of the peak of `c` at index i (parabola through 3 points)."""
    if 0 < i < len(c) - 1:
        a, b, d = c[i - 1], c[i], c[i + 1]
        den = a - 2 * b + d
        if den < 0:
            return i + 0.5 * (a - d) / den
    return float(i)


def coarse_lag(
    t_imu_s: np.ndarray,
    x_imu: np.ndarray,
    t_ref_s: np.ndarray,
    x_ref: np.ndarray,
    *,
    grid_hz: float = 50.0,
    max_lag_s: float | None = None,
) -> tuple[float, float]:
    """Lag L (s) with x_ref(t + L) ~ x_imu(t), and the normalised correlation at the peak.

    Inputs (N,), (N,), (M,), (M,): seconds and degrees, NaN allowed."""
    dt = 1.0 / grid_hz
    ga = np.arange(t_imu_s[0], t_imu_s[-1], dt)
    gb = np.arange(t_ref_s[0], t_ref_s[-1], dt)
    a = _zero_mean(_uniform(t_imu_s, x_imu, ga, max_gap_s=0.5))
    b = _zero_mean(_uniform(t_ref_s, x_ref, gb, max_gap_s=0.5))
    norm = float(np.sqrt(np.sum(a * a) * np.sum(b * b)))
    if norm == 0 or len(a) < 4 or len(b) < 4:
        raise AlignmentError("cannot align: a signal is flat or too short")
    c = signal.correlate(b, a, mode="full", method="fft") / norm
    lags = signal.correlation_lags(len(b), len(a), mode="full")
    lag_s = gb[0] - ga[0] + lags * dt
    if max_lag_s is not None:
        c = np.where(np.abs(lag_s) <= max_lag_s, c, -np.inf)
    i = int(np.argmax(c))
    frac = _parabolic(np.where(np.isfinite(c), c, -1.0), i)
    return float(gb[0] - ga[0] + (lags[0] + frac) * dt), float(c[i])


def window_lags(
    t_imu_s: np.ndarray,
    x_imu: np.ndarray,
    t_ref_s: np.ndarray,
    x_ref: np.ndarray,
    *,
    lag_s: float,
    window_s: float = 8.0,
    search_s: float = 0.25,
    grid_hz: float = 200.0,
    min_std_deg: float = 3.0,
    min_corr: float = 0.9,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local lags of half-overlapping windows around the coarse `lag_s`.

    Returns window centres (K,) IMU seconds, lags (K,) seconds, normalised correlation (K,);
    windows with too little motion (`min_std_deg`) or a poor match (`min_corr`) are left out."""
    dt = 1.0 / grid_hz
    centres, lags, corrs = [], [], []
    start = t_imu_s[0]
    while start + window_s <= t_imu_s[-1] + 1e-9:
        ga = np.arange(start, start + window_s, dt)
        a = _uniform(t_imu_s, x_imu, ga, max_gap_s=0.1)
        start += window_s / 2
        if np.isnan(a).mean() > 0.1 or np.nanstd(a) < min_std_deg:
            continue
        gb = np.arange(ga[0] + lag_s - search_s, ga[-1] + lag_s + search_s + dt / 2, dt)
        b = _uniform(t_ref_s, x_ref, gb, max_gap_s=0.1)
        if np.isnan(b).mean() > 0.1:
            continue
        a0 = _zero_mean(a)
        b = np.where(np.isfinite(b), b, np.nanmean(b))
        # Normalised cross-correlation over every shift of a inside b ('valid' mode).
        m = len(a0)
        c = signal.correlate(b, a0, mode="valid", method="fft")
        s1 = np.convolve(b, np.ones(m), mode="valid")
        s2 = np.convolve(b * b, np.ones(m), mode="valid")
        var_b = np.maximum(s2 - s1 * s1 / m, 1e-12)
        ncc = c / np.sqrt(var_b * np.sum(a0 * a0))
        i = int(np.argmax(ncc))
        if ncc[i] < min_corr or i in (0, len(ncc) - 1):
            continue
        k = _parabolic(ncc, i)
        centres.append(ga[0] + window_s / 2)
        lags.append(gb[0] + k * dt - ga[0])
        corrs.append(float(ncc[i]))
    return np.array(centres), np.array(lags), np.array(corrs)


def _robust_line(t: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray]:
    """y = p0 + p1 t by least squares, dropping points beyond 3 robust sigmas (twice)."""
    use = np.ones(len(t), dtype=bool)
    p1, p0 = 0.0, float(np.median(y))
    for _ in range(3):
        if use.sum() >= 2:
            p1, p0 = np.polyfit(t[use], y[use], 1)
        elif use.any():
            p1, p0 = 0.0, float(np.mean(y[use]))
        r = y - (p0 + p1 * t)
        mad = float(np.median(np.abs(r[use]))) if use.any() else 0.0
        keep = np.abs(r) <= max(3 * 1.4826 * mad, 2e-4)
        if np.array_equal(keep, use):
            break
        use = keep
    return float(p0), float(p1), use


def _refine(
    t_imu_s: np.ndarray,
    x_imu: np.ndarray,
    t_ref_s: np.ndarray,
    x_ref: np.ndarray,
    *,
    offset_s: float,
    rate: float,
    bound_s: float,
) -> tuple[float, float] | None:
    """Least squares of x_imu(t) - x_ref(offset + rate t) over all columns; None if it fails."""
    t0 = float(np.mean(t_imu_s))  # fit about the middle: offset and rate decorrelate
    cols = []
    for j in range(x_imu.shape[1]):
        ok = np.isfinite(x_ref[:, j])
        if ok.sum() >= 2:
            cols.append((j, t_ref_s[ok], x_ref[ok, j]))
    if not cols:
        return None
    tq0 = offset_s + rate * t_imu_s
    masks = []
    for j, tv, _ in cols:
        inside = (tq0 > tv[0] + bound_s) & (tq0 < tv[-1] - bound_s)
        masks.append(inside & np.isfinite(x_imu[:, j]))
    n_used = sum(int(m.sum()) for m in masks)
    if n_used < 20:
        return None
    mid0 = offset_s + rate * t0

    def resid(p: np.ndarray) -> np.ndarray:
        mid, ppm = p
        r = 1.0 + ppm * 1e-6
        tq = mid + r * (t_imu_s - t0)
        out = [
            x_imu[m, j] - np.interp(tq[m], tv, xv)
            for (j, tv, xv), m in zip(cols, masks, strict=True)
        ]
        return np.concatenate(out)

    p0 = np.array([mid0, (rate - 1.0) * 1e6])
    try:
        sol = optimize.least_squares(
            resid,
            p0,
            x_scale=np.array([1e-3, 10.0]),
            diff_step=np.array([1e-9, 1e-4]),
            bounds=([mid0 - bound_s, p0[1] - 500.0], [mid0 + bound_s, p0[1] + 500.0]),
        )
    except ValueError:
        return None
    if not sol.success:
        return None
    mid, ppm = sol.x
    r = 1.0 + ppm * 1e-6
    return float(mid - r * t0), float(r)


def align(
    t_imu_s: np.ndarray,
    x_imu: np.ndarray,
    t_ref_s: np.ndarray,
    x_ref: np.ndarray,
    *,
    max_lag_s: float | None = None,
    window_s: float = 8.0,
    refine: bool = True,
) -> Alignment:
    """Map IMU time to reference time.

    `t_imu_s` (N,) seconds (e.g. from the session's first sample), `x_imu` (N,) or (N, C)
    degrees; `t_ref_s` (M,) Motive seconds, `x_ref` (M,) or (M, C) degrees, same columns (the
    first, flexion, drives steps 1-2; all drive step 3). NaN allowed. `max_lag_s` bounds the
    coarse search; `window_s` the drift windows.
    """
    t_imu_s = np.asarray(t_imu_s, dtype=np.float64)
    t_ref_s = np.asarray(t_ref_s, dtype=np.float64)
    xi, xr = _as_2d(x_imu), _as_2d(x_ref)
    if xi.shape[0] != len(t_imu_s) or xr.shape[0] != len(t_ref_s) or xi.shape[1] != xr.shape[1]:
        raise AlignmentError("signal and time shapes do not match")
    if len(t_imu_s) < 10 or len(t_ref_s) < 10:
        raise AlignmentError("cannot align: fewer than 10 samples")
    lag, corr = coarse_lag(t_imu_s, xi[:, 0], t_ref_s, xr[:, 0], max_lag_s=max_lag_s)
    wt, wl, _ = window_lags(t_imu_s, xi[:, 0], t_ref_s, xr[:, 0], lag_s=lag, window_s=window_s)
    if len(wt) >= 2:
        p0, p1, used = _robust_line(wt, wl)
        offset, rate = p0, 1.0 + p1
    else:
        used = np.ones(len(wt), dtype=bool)
        offset, rate = (float(wl[0]) if len(wt) else lag), 1.0
    refined = False
    if refine:
        out = _refine(t_imu_s, xi, t_ref_s, xr, offset_s=offset, rate=rate, bound_s=0.1)
        if out is not None:
            offset, rate = out
            refined = True
    return Alignment(
        offset_s=offset,
        rate=rate,
        coarse_lag_s=lag,
        peak_corr=corr,
        window_t_s=wt,
        window_lag_s=wl,
        window_used=used,
        refined=refined,
    )


def resample(
    alignment: Alignment,
    t_imu_s: np.ndarray,
    t_ref_s: np.ndarray,
    x_ref: np.ndarray,
    *,
    max_gap_s: float = 0.05,
) -> np.ndarray:
    """The reference (M,) degrees at the IMU times (N,) seconds: (N,) degrees, NaN outside the
    take and across tracking gaps longer than `max_gap_s`."""
    tq = alignment.to_reference(t_imu_s)
    return _uniform(np.asarray(t_ref_s, float), np.asarray(x_ref, float), tq, max_gap_s=max_gap_s)
