"""Per sensor of kind R: the sample period from t_us, then VQF, with lost samples filled.

The period is the median interval of the first samples, snapped to 30/60/120 Hz if within 5 %,
else the measured mean interval. VQF is fed with `updateBatch` (far cheaper per sample than
`update`). A hole of a few samples (up to `resync_gap_s`) is filled by linear interpolation so
the filter always steps by its period (the filled steps are not published); a longer hole
re-synchronises the filter (`resetState`, then the bias estimate is restored) instead of
feeding one wrong, long step.

`ImuFilter.feed` takes samples as an array; a pass block takes the common case (one period per
sample) straight to `update_regular` on row slices of its arrays. `feed` tries
`update_regular` first too, so both give the same numbers bit for bit.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import vqf

from schemas.batches import FLAG_MAG_DIST, FLAG_REST, FLAG_RESYNC, IMU, concat

NOMINAL_RATES_HZ = (30.0, 60.0, 120.0)


def estimate_period(
    t_us: np.ndarray, *, snap_hz: tuple[float, ...] = NOMINAL_RATES_HZ, snap_tol: float = 0.05
) -> float | None:
    """Sample period in seconds from unit times (N,) µs, or None if they do not tell yet.

    The median interval rejects lost samples; the mean of the intervals within 20 % of it is the
    measured period (precise for rates such as BROAD's 285.714 Hz). Snapped to a nominal rate
    within `snap_tol` (relative).
    """
    dt = np.diff(np.asarray(t_us, dtype=np.float64))
    dt = dt[dt > 0]
    if len(dt) < 4:
        return None
    med = float(np.median(dt))
    good = dt[np.abs(dt - med) <= 0.2 * med]
    if len(good) < 4:
        return None
    period = float(np.mean(good)) * 1e-6
    for f in snap_hz:
        if abs(1.0 / period - f) <= snap_tol * f:
            return 1.0 / f
    return period


@dataclass
class Orientations:
    """Orientation output of one sensor for the samples released, in t_us order.

    t_us (M,) µs; quat (M, 4) `w, x, y, z` sensor -> ENU; bias (M, 3) rad/s; flags (M,) FLAG_*;
    acc, gyr, mag (M, 3): the raw (kind R) or pseudo (Q/E, see device.pseudo_imu) readings in
    the sensor frame (m/s², rad/s, µT or unit), for the calibration window.
    """

    t_us: np.ndarray
    quat: np.ndarray
    bias: np.ndarray
    flags: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray
    resync_at: int = -1  # index of the last FLAG_RESYNC sample, -1 if none

    def __len__(self) -> int:
        return len(self.t_us)


class VqfColumns:
    """VQF's output of many `ImuFilter.update_regular` calls as bytes, item `at` of each list
    for the call given `at` (a pass block's sensor k; b"" and 0 where none was made): a pass
    joins them as bytes, with no record per sensor (a thousand output arrays or records alive
    until the end of a pass cost more in allocation than bytes in lists)."""

    __slots__ = ("bias", "flag0", "mag_dist", "quat", "rest")

    def __init__(self, n: int) -> None:
        self.quat: list[bytes] = [b""] * n  # (M, 4) float64, w x y z
        self.bias: list[bytes] = [b""] * n  # (M, 3) float64, rad/s
        self.rest: list[bytes] = [b""] * n  # (M,) bool, restDetected
        self.mag_dist: list[bytes] = [b""] * n  # (M,) bool, magDistDetected (b"" in 6D)
        # OR-ed into the first sample's flags (FLAG_RESYNC after a start, else 0)
        self.flag0: list[int] = [0] * n


def _contig(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


_fields = IMU.dtype.fields
assert _fields is not None
_ACC_OFFSET = _fields["acc"][1]
assert _fields["gyr"][1] == _ACC_OFFSET + 24 and _fields["mag"][1] == _ACC_OFFSET + 48


def vqf_outputs(
    out: dict, *, mode9d: bool, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VQF's `updateBatch` output as (quat (N, 4), flags (N,) FLAG_REST | FLAG_MAG_DIST, gyro
    bias (N, 3)); only `rows` (the real samples among interpolated steps) when given. Live and
    offline both, so that they flag alike."""
    q = out["quat9D"] if mode9d else out["quat6D"]
    fl = out["restDetected"].astype(np.uint8) * np.uint8(FLAG_REST)
    if mode9d:
        fl |= out["magDistDetected"].astype(np.uint8) * np.uint8(FLAG_MAG_DIST)
    b = out["bias"]
    if rows is not None:
        q, fl, b = q[rows], fl[rows], b[rows]
    return q, fl, b


def raw_values(rec: np.ndarray) -> np.ndarray:
    """acc | gyr | mag of IMU records (adjacent in the record) as one (N, 9) float64 view: the
    irregular path interpolates them in one go (element by element, the same numbers)."""
    if not rec.flags.c_contiguous:
        rec = np.ascontiguousarray(rec)
    return np.ndarray(
        (len(rec), 9), dtype="<f8", buffer=rec, offset=_ACC_OFFSET, strides=(rec.itemsize, 8)
    )


class ImuFilter:
    """One VQF state for one sensor (kind R).

    mode9d: use the magnetometer (9D) or not (6D); resync_gap_us: longer holes resync, µs;
    vqf_params: VQF parameter overrides (None: VQF's defaults).

    `running` (read-only): the period is known and the filter runs (samples go straight to
    VQF); a plain attribute, as a pass reads it for every sensor.
    """

    __slots__ = (
        "_f", "_flag_next", "_last_i", "_last_rec", "_last_t", "_period_us", "_startup", "filled",
        "mode9d", "period_s", "resets", "resync_gap_us", "resyncs", "running", "too_close",
        "vqf_params",
    )  # fmt: skip

    def __init__(
        self, *, mode9d: bool = True, resync_gap_us: int = 500_000, vqf_params: dict | None = None
    ) -> None:
        self.mode9d = mode9d
        self.resync_gap_us = int(resync_gap_us)
        self.vqf_params = dict(vqf_params or {})
        self.period_s: float | None = None
        self.resyncs = 0
        self.resets = 0
        self.filled = 0  # interpolated steps fed for lost samples
        self.too_close = 0  # samples < half a period after the previous one (dropped)
        self._f: vqf.VQF | None = None
        self.running = False
        self._startup: list[np.ndarray] = []  # samples held until the period is known
        # The last sample fed (t_us, acc, gyr, mag): row _last_i of _last_rec.
        self._last_rec: np.ndarray | None = None
        self._last_i = 0
        self._last_t: int | None = None
        self._period_us = 0.0
        self._flag_next = FLAG_RESYNC

    def reset(self) -> None:
        """Unit reboot: forget the filter and the period (re-measured from the new stream)."""
        self._f = None
        self.running = False
        self.period_s = None
        self._period_us = 0.0
        self._startup = []
        self._last_rec = None
        self._last_t = None
        self._flag_next = FLAG_RESYNC
        self.resets += 1

    def update_regular(
        self,
        n: int,
        t_first: int,
        t_last: int,
        gyr: np.ndarray | None,
        acc: np.ndarray | None,
        mag: np.ndarray | None,
        rec: np.ndarray,
        last_i: int,
        into: VqfColumns,
        at: int,
    ) -> bool:
        """VQF on n samples from t_first to t_last (µs) if they are one period apart each,
        continuing the last one fed: then nothing was lost and VQF takes them as they are
        (duplicates are gone: reorder buffer), and its output is item `at` of `into`. Else
        False, nothing changed (`feed` fills or resyncs). gyr, acc, mag (n, 3) C-contiguous
        float64, or None: copied from the rows of `rec` (IMU records) that end at row
        `last_i`, the last sample (a later hole is interpolated from it). The filter must be
        running."""
        p = self._period_us
        last_t = self._last_t
        if last_t is None:
            span, expect = t_last - t_first, n - 1
        else:
            if not 0.5 * p < t_first - last_t < 1.5 * p:
                return False
            span, expect = t_last - last_t, n
        if not abs(span - expect * p) < 0.5 * p:
            return False
        f = self._f
        assert f is not None
        if gyr is None:  # `feed`: made only now that they go to VQF as they are
            v = raw_values(rec[last_i + 1 - n : last_i + 1])
            acc, gyr, mag = _contig(v[:, 0:3]), _contig(v[:, 3:6]), _contig(v[:, 6:9])
        if self.mode9d:
            out = f.updateBatch(gyr, acc, mag)
            into.quat[at] = out["quat9D"].tobytes()
            into.mag_dist[at] = out["magDistDetected"].tobytes()
        else:
            out = f.updateBatch(gyr, acc, None)
            into.quat[at] = out["quat6D"].tobytes()
        into.bias[at] = out["bias"].tobytes()
        into.rest[at] = out["restDetected"].tobytes()
        into.flag0[at] = self._flag_next
        self._flag_next = 0
        self._last_rec, self._last_i, self._last_t = rec, last_i, t_last
        return True

    def feed(self, samples: np.ndarray) -> Orientations | None:
        """Filter IMU samples (structured `schemas.batches.IMU`, t_us ascending, newer than any
        fed before); returns their orientations (None while the period is being measured)."""
        if self._f is None:
            self._startup.append(samples)
            held = concat(IMU, self._startup)
            period = estimate_period(held["t_us"])
            if period is None:
                return None
            self.period_s = period
            self._period_us = period * 1e6
            self._f = vqf.VQF(period, **self.vqf_params)
            self.running = True
            self._startup = []
            samples = held
        n = len(samples)
        if n == 0:
            return None
        t = samples["t_us"]
        out = VqfColumns(1)
        if self.update_regular(n, int(t[0]), int(t[-1]), None, None, None, samples, n - 1, out, 0):
            acc, gyr, mag = samples["acc"], samples["gyr"], samples["mag"]
            flags = np.frombuffer(out.rest[0], dtype=np.uint8) * np.uint8(FLAG_REST)
            if self.mode9d:
                flags |= np.frombuffer(out.mag_dist[0], dtype=np.uint8) * np.uint8(FLAG_MAG_DIST)
            resync_at = -1
            if out.flag0[0]:
                flags[0] |= out.flag0[0]
                resync_at = 0
            quat = np.frombuffer(out.quat[0], dtype=np.float64).reshape(-1, 4)
            bias = np.frombuffer(out.bias[0], dtype=np.float64).reshape(-1, 3)
            return Orientations(t, quat, bias, flags, acc, gyr, mag, resync_at)
        return self._feed_irregular(samples)

    def _feed_irregular(self, samples: np.ndarray) -> Orientations | None:
        """Lost samples (fill), long holes (resync) or too-close samples (drop). Batches are a
        few samples: the steps are reckoned on Python scalars (`round` is `np.rint`'s
        half-to-even on the same float quotient), the readings interpolated in one array."""
        p = self._period_us
        tv: list[int] = samples["t_us"].tolist()
        dt = self._intervals(tv, p)
        steps = [round(d / p) for d in dt]
        if min(steps) < 1:
            # Closer than half a period to the previous sample: not a real frame step.
            keep = [st >= 1 for st in steps]
            self.too_close += keep.count(False)
            samples = samples[np.array(keep)]
            if len(samples) == 0:
                return None
            tv = samples["t_us"].tolist()
            dt = self._intervals(tv, p)
            steps = [max(round(d / p), 1) for d in dt]
        gap = self.resync_gap_us
        n = len(samples)
        quat = np.empty((n, 4))
        bias = np.empty((n, 3))
        flags = np.zeros(n, dtype=np.uint8)
        cuts = [0, *[i for i, d in enumerate(dt) if d > gap], n]
        resync_at = -1
        for a, b in itertools.pairwise(cuts):
            if a == b:
                continue
            resync = dt[a] > gap
            if resync:
                self._resync()
            if self._flag_next:
                resync_at = a
                flags[a] |= self._flag_next
                self._flag_next = 0
            st = steps[a:b]
            if resync:
                st[0] = 1  # a fresh start: nothing to interpolate from
            self._run(samples[a:b], st, quat[a:b], bias[a:b], flags[a:b])
            self._last_rec, self._last_i = samples, b - 1
            self._last_t = tv[b - 1]
        return Orientations(
            t_us=samples["t_us"],
            quat=quat,
            bias=bias,
            flags=flags,
            acc=samples["acc"],
            gyr=samples["gyr"],
            mag=samples["mag"],
            resync_at=resync_at,
        )

    def _intervals(self, tv: list[int], period_us: float) -> list[int]:
        """µs from each sample to the one before (the first: to the last fed, or one period
        if none was)."""
        first = int(period_us) if self._last_t is None else tv[0] - self._last_t
        return [first, *[b - a for a, b in itertools.pairwise(tv)]]

    def _resync(self) -> None:
        assert self._f is not None
        b, sigma = self._f.getBiasEstimate()
        self._f.resetState()
        self._f.setBiasEstimate(b, sigma)
        self._flag_next = FLAG_RESYNC
        self.resyncs += 1

    def _run(
        self,
        s: np.ndarray,
        steps: list[int],
        quat: np.ndarray,
        bias: np.ndarray,
        flags: np.ndarray,
    ) -> None:
        """Feed VQF; `steps` (M,) filter steps per sample (lost samples in between: > 1)."""
        assert self._f is not None
        v = raw_values(s)
        real = None
        if max(steps) > 1:
            v, real = self._fill(v, steps)
            self.filled += sum(steps) - len(steps)
        acc, gyr, mag = _contig(v[:, 0:3]), _contig(v[:, 3:6]), _contig(v[:, 6:9])
        out = self._f.updateBatch(gyr, acc, mag if self.mode9d else None)
        q, fl, b = vqf_outputs(out, mode9d=self.mode9d, rows=real)
        quat[:] = q
        bias[:] = b
        flags |= fl

    def _fill(self, cur: np.ndarray, steps: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Expand readings (M, 9) to one row per filter step, interpolating lost samples
        linearly from the previous sample; and the row of each real sample."""
        # Per filter step: the real sample at or after it and how far it is from the previous
        # one (1.0 at the sample); small ints, so m / s is numpy's quotient exactly.
        rows: list[int] = []
        frac: list[float] = []
        for k, s in enumerate(steps):
            if s == 1:
                rows.append(k)
                frac.append(1.0)
            else:
                rows += [k] * s
                frac += [1.0 - m / s for m in range(s - 1, -1, -1)]
        i = np.array(rows)
        prev = np.empty_like(cur)
        prev[1:] = cur[:-1]
        prev[0] = cur[0] if self._last_rec is None else raw_values(self._last_rec)[self._last_i]
        p = prev[i]
        real = list(itertools.accumulate(steps, initial=-1))[1:]  # their rows when expanded
        return p + np.array(frac)[:, None] * (cur[i] - p), np.array(real)
