"""Orientation per sensor: a bank of VQF filters (kind R) and device converters (kinds Q, E).

Per sensor, samples go through
1. a reorder buffer: samples are held for `reorder_window_s` of unit time so that late ones
   (UDP reordering) are sorted in; a sample older than the newest one released is dropped and
   counted; duplicates (same t_us) are dropped;
2. reboot detection: t_us going back by more than `reboot_back_s`, or seq disagreeing with t_us
   by more than `seq_restart` records (loss moves both alike), resets the sensor;
3. (kind R) the sample period from t_us: median interval of the first samples, snapped to
   30/60/120 Hz if within 5 %, else the measured mean interval;
4. (kind R) VQF, fed with `updateBatch` (3x cheaper per sample than `update`). A hole of a few
   samples (up to `resync_gap_s`) is filled by linear interpolation so the filter always steps
   by its period (the filled steps are not published); a longer hole re-synchronises the filter
   (`resetState`, then the bias estimate is restored) instead of feeding one wrong, long step.

`FilterBank.push` runs one sensor's batch through these steps. The fusion engine runs a whole
processing pass at once: `PassBlock` joins every sensor's held and new samples into one array
and computes, vectorised over all sensors, what the common case needs (order, clock minima,
how many samples the reorder window releases); `SensorStream.push_block` then does per sensor
only scalar bookkeeping and one `updateBatch` on row slices of the block, and returns `Fed`
(rows of the block plus VQF's output) instead of building `Orientations`. Whatever is not the
common case goes through `push`, so both give the same numbers bit for bit.
"""

from __future__ import annotations

import bisect
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import vqf

from schemas.batches import (
    DEVICE_EULER,
    DEVICE_QUAT,
    FLAG_DEVICE,
    FLAG_MAG_DIST,
    FLAG_REST,
    FLAG_RESYNC,
    IMU,
    T_HOST_NS_MAX,
    T_US_MAX,
    BatchKind,
)
from services.fusion.device import euler_to_quat, normalize_quat, pseudo_imu

NOMINAL_RATES_HZ = (30.0, 60.0, 120.0)


def cat_records(parts: list[np.ndarray]) -> np.ndarray:
    """Concatenate structured arrays of one dtype (read-only result).

    np.concatenate on structured dtypes costs ~10 µs per call (field promotion); joining the
    raw bytes costs ~0.4 µs, which matters at one call per sensor per batch.
    """
    if len(parts) == 1:
        return parts[0]
    return np.frombuffer(b"".join(p.tobytes() for p in parts), dtype=parts[0].dtype)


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


_EMPTY_IMU = IMU.empty(0)
_SEQ_MASK = (1 << 32) - 1  # record counters wrap at 2^32


def consecutive_run(seq: np.ndarray, first: int) -> int:
    """How many leading samples have consecutive record counters (mod 2^32), the first equal to
    `first` (-1: any first). seq: (N,) uint32."""
    if not len(seq) or (first >= 0 and int(seq[0]) != first):
        return 0
    s = seq.astype(np.int64)
    bad = np.flatnonzero((s[1:] - s[:-1]) & _SEQ_MASK != 1)
    return int(bad[0]) + 1 if len(bad) else len(s)


@dataclass
class Released:
    """Samples leaving a reorder buffer in t_us order; `reset` means a reboot came before."""

    samples: np.ndarray
    reset: bool = False


class ReorderBuffer:
    """Holds samples `window_us` of unit time so late ones sort in; detects unit reboots.

    window_us: hold time, µs (0: release at once); reboot_back_us: t_us going back by more
    than this is a reboot; seq_restart: |seq step - t_us step| above this many records is a
    counter restart (a reboot too).
    """

    # Slots: a pass touches this state for every sensor; compact objects stay in cache.
    __slots__ = (
        "_held", "_held_last", "_held_n", "_last_seq", "_last_t", "duplicates", "last_arrival_ns",
        "late_dropped", "period_us", "reboot_back_us", "reboots", "seq_restart", "window_us",
    )  # fmt: skip

    def __init__(
        self, *, window_us: int, reboot_back_us: int = 1_000_000, seq_restart: int = 8
    ) -> None:
        self.window_us = int(window_us)
        self.reboot_back_us = int(reboot_back_us)
        self.seq_restart = int(seq_restart)
        self.period_us: float | None = None  # set by the filter once known (seq check)
        # Held samples, t_us ascending: an array, or (from a pass block) a memoryview of their
        # IMU records, made an array only when needed; their count and newest t_us.
        self._held: Any = None
        self._held_n = 0
        self._held_last: int | None = None
        self._last_t: int | None = None  # newest released t_us
        self._last_seq: int | None = None
        self.last_arrival_ns = 0
        self.late_dropped = 0
        self.duplicates = 0
        self.reboots = 0

    @property
    def _newest(self) -> int | None:
        """Newest t_us seen in this epoch (held or released)."""
        return self._held_last if self._held_n else self._last_t

    @property
    def _pending(self) -> np.ndarray | None:
        """The held samples as an array (None or empty: nothing held)."""
        h = self._held
        if h is not None and not isinstance(h, np.ndarray):
            h = self._held = np.frombuffer(h, dtype=IMU.dtype)
        return h

    def hold(self, records: Any, n: int, newest: int | None) -> None:
        """Replace what is held: `n` samples (array or IMU records' buffer), newest t_us."""
        self._held, self._held_n, self._held_last = records, n, newest

    def _is_reboot(self, t0: int, seq0: int) -> bool:
        newest = self._newest
        if newest is not None and t0 < newest - self.reboot_back_us:
            return True
        if self._last_t is None or self._last_seq is None or not self.period_us:
            return False
        if t0 <= self._last_t:
            return False
        steps = (t0 - self._last_t) / self.period_us
        dseq = (seq0 - self._last_seq) % (1 << 32)
        if dseq >= 1 << 31:
            dseq -= 1 << 32  # behind
        return abs(dseq - steps) > max(self.seq_restart, 0.1 * steps)

    def push(self, x: np.ndarray, *, now_ns: int | None = None) -> list[Released]:
        """Add a batch (structured array with `t_us`, `seq`); returns what may go on now."""
        n = len(x)
        if n == 0:
            return []
        self.last_arrival_ns = int(now_ns if now_ns is not None else x["t_host_ns"][-1])
        tv: list[int] = x["t_us"].tolist()
        in_order = all(a < b for a, b in itertools.pairwise(tv))
        newest = self._newest
        if in_order and (newest is None or tv[0] > newest):
            # The common case: the batch continues the stream, after everything held.
            out: list[Released] = []
            if self._is_reboot(tv[0], int(x["seq"][0])):
                out += self._restart()
            if self._held_n:
                p = self._pending
                merged, mt = cat_records([p, x]), p["t_us"].tolist() + tv
            else:
                merged, mt = x, tv
            return out + self._release_upto(merged, mt)
        return self._push_careful(x, tv, now_ns)

    def _push_careful(self, x: np.ndarray, tv: list[int], now_ns: int | None) -> list[Released]:
        """Out of order, duplicates, late samples or a reboot."""
        out: list[Released] = []
        for i in range(1, len(tv)):
            if tv[i] < tv[i - 1] - self.reboot_back_us:
                # A reboot inside the batch: the samples before it belong to the old epoch.
                out += self.push(x[:i], now_ns=now_ns)
                return out + self.push(x[i:], now_ns=now_ns)
        i0 = int(np.argmin(x["t_us"]))
        if self._is_reboot(tv[i0], int(x["seq"][i0])):
            out += self._restart()
        if self._last_t is not None:
            late = x["t_us"] <= self._last_t
            if late.any():
                self.late_dropped += int(late.sum())
                x = x[~late]
                if len(x) == 0:
                    return out
        merged = cat_records([self._pending, x]) if self._held_n else x
        merged = merged[np.argsort(merged["t_us"], kind="stable")]
        mt = merged["t_us"]
        dup = np.flatnonzero(mt[1:] == mt[:-1])
        if len(dup):
            self.duplicates += len(dup)
            merged = np.delete(merged, dup + 1)
        return out + self._release_upto(merged, merged["t_us"].tolist())

    def _restart(self) -> list[Released]:
        out = self.flush()
        self.hold(None, 0, None)
        self._last_t, self._last_seq = None, None
        self.reboots += 1
        return [*out, Released(_EMPTY_IMU, reset=True)]

    @property
    def next_seq(self) -> int:
        """The record counter that continues the stream (-1: none released yet)."""
        return -1 if self._last_seq is None else (self._last_seq + 1) & _SEQ_MASK

    def _release_upto(self, merged: np.ndarray, mt: list[int]) -> list[Released]:
        """Release the samples older than newest - window, and the run of consecutive record
        counters that continues the stream (nothing is missing before them, so waiting could
        sort nothing in); hold the rest."""
        n_out = len(mt) if self.window_us == 0 else bisect.bisect_right(mt, mt[-1] - self.window_us)
        if n_out < len(mt):
            n_out = max(n_out, consecutive_run(merged["seq"], self.next_seq))
        held = len(mt) - n_out
        self.hold(merged[n_out:], held, mt[-1] if held else None)
        if n_out == 0:
            return []
        r = merged[:n_out] if n_out < len(mt) else merged
        self._last_t = mt[n_out - 1]
        self._last_seq = int(r["seq"][-1])
        return [Released(r)]

    def flush(self) -> list[Released]:
        """Release everything held (end of stream, or a stale buffer)."""
        if not self._held_n:
            return []
        r = self._pending
        assert r is not None
        self._last_t = self._held_last
        self._last_seq = int(r["seq"][-1])
        self.hold(None, 0, None)
        return [Released(r)]

    @property
    def pending(self) -> int:
        """Samples held."""
        return self._held_n

    @property
    def held_records(self) -> Any:
        """The held samples as they are kept: an array, or their IMU records' buffer."""
        return self._held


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


def _contig(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


_I64_MAX = np.iinfo(np.int64).max
_IMU_SIZE = IMU.dtype.itemsize  # bytes per record


class PassBlock:
    """The raw (kind R) samples of many sensors for one processing pass, in one array.

    Sensor i owns rows [start, end) of `rec` (`schemas.batches.IMU`): first the n_held[i]
    samples its reorder buffer held, from row `new` on the n_new[i] that arrived in this pass.
    `chunks`: all those records' buffers (arrays, or bytes like `payload[HEADER_SIZE:]`) in that
    order; `window_us`: the reorder window, µs.

    Copied out once for all sensors: t (M,) int64 µs; acc, gyr, mag (M, 3) C-contiguous float64
    (row slices go to VQF without a copy); raw, the records' bytes. `rows[i]`, Python scalars
    computed vectorised for all sensors: (in_order, t0, tl, seq0, ymin, t_ymin, start, new,
    end, n_rel, t_rel0, t_rel1, seq_rel1): the new rows strictly increasing in t_us; first and
    last new t_us, first new seq; the lowest host - 1000 t_us (ns) of the new rows and the t_us
    of its first occurrence (session clock); the row range; how many rows have t_us <= tl -
    window_us (what the reorder buffer releases, if all rows are sorted); t_us of the first and
    of the last released row, seq of the last.
    """

    def __init__(
        self,
        chunks: list[Any],
        n_held: list[int],
        n_new: list[int],
        next_seq: list[int],
        *,
        window_us: int,
    ) -> None:
        self.raw = memoryview(b"".join(chunks))
        self.rec = rec = np.frombuffer(self.raw, dtype=IMU.dtype)
        t = self.t = np.ascontiguousarray(rec["t_us"])
        self.acc = np.ascontiguousarray(rec["acc"])
        self.gyr = np.ascontiguousarray(rec["gyr"])
        self.mag = np.ascontiguousarray(rec["mag"])
        # One NaN would corrupt a filter's state for good (the engine drops such records).
        h = rec["t_host_ns"]
        self.finite = bool(  # and times in range: the engine drops the records otherwise
            np.isfinite(self.acc).all() and np.isfinite(self.gyr).all()
            and np.isfinite(self.mag).all() and (t >= 0).all() and (t < T_US_MAX).all()
            and (h > 0).all() and (h < T_HOST_NS_MAX).all()
        )  # fmt: skip
        nh = np.asarray(n_held, dtype=np.intp)
        sizes = nh + np.asarray(n_new, dtype=np.intp)
        en = np.cumsum(sizes)
        st = en - sizes
        nw = st + nh
        seq = rec["seq"]
        last = en - 1
        # In order: no step <= 0 among rows new .. end-1 (cumulative count of bad steps).
        bad = np.zeros(len(t), dtype=np.intp)
        np.cumsum(t[1:] <= t[:-1], out=bad[1:])
        in_order = bad[last] == bad[nw]
        # Clock: the lowest y = host - unit time over the new rows only (held rows masked).
        y = rec["t_host_ns"] - t * 1000
        if nh.any():
            runs = np.stack([nh, sizes - nh], axis=1).ravel()
            y[np.repeat(np.tile(np.array([True, False]), len(st)), runs)] = _I64_MAX
        ymin = np.minimum.reduceat(y, st)
        hit = np.flatnonzero(y == np.repeat(ymin, sizes))
        # Reorder window: rows at or before newest - window go out, and (as in
        # ReorderBuffer._release_upto) the leading run of consecutive record counters.
        if window_us > 0:
            n_rel = np.add.reduceat(t <= np.repeat(t[last] - window_us, sizes), st)
            s64 = seq.astype(np.int64)
            step = np.empty(len(t), dtype=bool)
            step[1:] = (s64[1:] - s64[:-1]) & _SEQ_MASK == 1
            ns = np.asarray(next_seq, dtype=np.int64)
            step[st] = (ns < 0) | (s64[st] == ns)
            first_bad = np.minimum.reduceat(np.where(step, _I64_MAX, np.arange(len(t))), st)
            n_rel = np.maximum(n_rel, np.minimum(first_bad, en) - st)
        else:
            n_rel = sizes
        i1 = st + np.maximum(n_rel - 1, 0)
        self.rows = list(
            zip(
                in_order.tolist(),
                t[nw].tolist(),
                t[last].tolist(),
                seq[nw].tolist(),
                ymin.tolist(),
                t[hit[np.searchsorted(hit, st)]].tolist(),
                st.tolist(),
                nw.tolist(),
                en.tolist(),
                n_rel.tolist(),
                t[st].tolist(),
                t[i1].tolist(),
                seq[i1].tolist(),
                strict=True,
            )
        )

    def __len__(self) -> int:
        return len(self.rows)


# Orientation output of one sensor straight from a pass block (`SensorStream.push_block`):
# (block, a, b, out, flag0, t0, t1): rows a..b-1 of the block went through VQF, `out` is
# updateBatch's result as bytes (quat (M, 4) and bias (M, 3) float64, restDetected and
# magDistDetected (M,) bool; the last b"" in 6D), `flag0` is OR-ed into the first sample's
# flags (FLAG_RESYNC or 0), t0/t1 the first and last t_us. A plain tuple: it is made once per
# sensor and pass.
Fed = tuple


class ImuFilter:
    """One VQF state for one sensor (kind R).

    mode9d: use the magnetometer (9D) or not (6D); resync_gap_us: longer holes resync, µs;
    vqf_params: VQF parameter overrides (None: VQF's defaults).
    """

    __slots__ = (
        "_f", "_flag_next", "_last_i", "_last_rec", "_last_t", "_period_us", "_startup", "filled",
        "mode9d", "period_s", "resets", "resync_gap_us", "resyncs", "too_close", "vqf_params",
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
        self._startup: list[np.ndarray] = []  # samples held until the period is known
        # The last sample fed (t_us, acc, gyr, mag): row _last_i of _last_rec.
        self._last_rec: np.ndarray | None = None
        self._last_i = 0
        self._last_t: int | None = None
        self._period_us = 0.0
        self._flag_next = FLAG_RESYNC

    @property
    def running(self) -> bool:
        """The period is known and the filter runs (samples go straight to VQF)."""
        return self._f is not None

    def reset(self) -> None:
        """Unit reboot: forget the filter and the period (re-measured from the new stream)."""
        self._f = None
        self.period_s = None
        self._period_us = 0.0
        self._startup = []
        self._last_rec = None
        self._last_t = None
        self._flag_next = FLAG_RESYNC
        self.resets += 1

    def feed(self, samples: np.ndarray) -> Orientations | None:
        """Filter IMU samples (structured `schemas.batches.IMU`, t_us ascending, newer than any
        fed before); returns their orientations (None while the period is being measured)."""
        if self._f is None:
            self._startup.append(samples)
            held = cat_records(self._startup)
            period = estimate_period(held["t_us"])
            if period is None:
                return None
            self.period_s = period
            self._period_us = period * 1e6
            self._f = vqf.VQF(period, **self.vqf_params)
            self._startup = []
            samples = held
        n = len(samples)
        if n == 0:
            return None
        t = samples["t_us"]
        p = self._period_us
        last_t = self._last_t
        # Steps the batch spans, counting the one from the previous sample. Duplicates are gone
        # (reorder buffer), so a span of exactly one period per sample means nothing was lost.
        if last_t is None:
            span, expect = int(t[-1]) - int(t[0]), n - 1
        else:
            span, expect = int(t[-1]) - last_t, n
            d0 = int(t[0]) - last_t
            if not 0.5 * p < d0 < 1.5 * p:
                expect = -1
        if expect >= 0 and abs(span - expect * p) < 0.5 * p:
            # The common case: one period per sample, nothing lost.
            acc, gyr, mag = samples["acc"], samples["gyr"], samples["mag"]
            out = self._f.updateBatch(
                _contig(gyr), _contig(acc), _contig(mag) if self.mode9d else None
            )
            rest = out["restDetected"].view(np.uint8)
            if self.mode9d:
                flags = rest * np.uint8(FLAG_REST) | out["magDistDetected"].view(
                    np.uint8
                ) * np.uint8(FLAG_MAG_DIST)
                quat = out["quat9D"]
            else:
                flags = rest * np.uint8(FLAG_REST)
                quat = out["quat6D"]
            resync_at = -1
            if self._flag_next:
                flags[0] |= self._flag_next
                self._flag_next = 0
                resync_at = 0
            self._last_rec, self._last_i = samples, n - 1
            self._last_t = int(t[-1])
            return Orientations(t, quat, out["bias"], flags, acc, gyr, mag, resync_at)
        dt = np.empty(n, dtype=np.int64)
        dt[1:] = t[1:] - t[:-1]
        dt[0] = int(p) if last_t is None else int(t[0]) - last_t
        return self._feed_irregular(samples, dt)

    def _feed_irregular(self, samples: np.ndarray, dt: np.ndarray) -> Orientations | None:
        """Lost samples (fill), long holes (resync) or too-close samples (drop)."""
        p = self._period_us
        steps = np.rint(dt / p).astype(np.int64)
        keep = steps >= 1
        if not keep.all():
            # Closer than half a period to the previous sample: not a real frame step.
            self.too_close += int((~keep).sum())
            samples = samples[keep]
            if len(samples) == 0:
                return None
            t = samples["t_us"]
            dt = np.empty(len(t), dtype=np.int64)
            dt[1:] = t[1:] - t[:-1]
            dt[0] = int(p) if self._last_t is None else int(t[0]) - self._last_t
            steps = np.maximum(np.rint(dt / p).astype(np.int64), 1)
        resync = dt > self.resync_gap_us
        n = len(samples)
        quat = np.empty((n, 4))
        bias = np.empty((n, 3))
        flags = np.zeros(n, dtype=np.uint8)
        cuts = [0, *np.flatnonzero(resync).tolist(), n]
        resync_at = -1
        for a, b in itertools.pairwise(cuts):
            if a == b:
                continue
            if resync[a]:
                self._resync()
            if self._flag_next:
                resync_at = a
            flags[a] |= self._flag_next
            self._flag_next = 0
            st = steps[a:b].copy()
            if resync[a]:
                st[0] = 1  # a fresh start: nothing to interpolate from
            self._run(samples[a:b], st, resync[a], quat[a:b], bias[a:b], flags[a:b])
            self._last_rec, self._last_i = samples, b - 1
            self._last_t = int(samples["t_us"][b - 1])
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
        steps: np.ndarray | None,
        after_resync: bool,
        quat: np.ndarray,
        bias: np.ndarray,
        flags: np.ndarray,
    ) -> None:
        """Feed VQF; `steps` (M,) filter steps per sample (None: all 1)."""
        assert self._f is not None
        acc, gyr, mag = _contig(s["acc"]), _contig(s["gyr"]), _contig(s["mag"])
        real = None
        if steps is not None and (steps > 1).any():
            acc, gyr, mag, real = self._fill(s, steps, acc, gyr, mag)
            self.filled += int(steps.sum() - len(steps))
        out = self._f.updateBatch(gyr, acc, mag if self.mode9d else None)
        q = out["quat9D"] if self.mode9d else out["quat6D"]
        fl = out["restDetected"].astype(np.uint8) * np.uint8(FLAG_REST)
        if self.mode9d:
            fl |= out["magDistDetected"].astype(np.uint8) * np.uint8(FLAG_MAG_DIST)
        b = out["bias"]
        if real is not None:
            q, fl, b = q[real], fl[real], b[real]
        quat[:] = q
        bias[:] = b
        flags |= fl

    def _fill(
        self, s: np.ndarray, steps: np.ndarray, acc: np.ndarray, gyr: np.ndarray, mag: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Expand to one row per filter step, interpolating lost samples linearly."""
        pos = np.cumsum(steps) - 1  # index of each real sample in the expanded arrays
        total = int(pos[-1]) + 1
        j = np.arange(total)
        i = np.searchsorted(pos, j)  # the real sample at or after each step
        frac = 1.0 - (pos[i] - j) / steps[i]
        out = []
        for name, cur in (("acc", acc), ("gyr", gyr), ("mag", mag)):
            prev = np.empty_like(cur)
            prev[1:] = cur[:-1]
            prev[0] = cur[0] if self._last_rec is None else self._last_rec[name][self._last_i]
            out.append(_contig(prev[i] + frac[:, None] * (cur[i] - prev[i])))
        return out[0], out[1], out[2], pos


class DeviceConverter:
    """Kinds Q/E of one sensor: the unit's orientation as `Orientations` (FLAG_DEVICE)."""

    def __init__(self, kind: BatchKind) -> None:
        self.kind = kind
        self.resets = 0
        self._prev: np.ndarray | None = None
        self._flag_next = FLAG_RESYNC

    def reset(self) -> None:
        self._prev = None
        self._flag_next = FLAG_RESYNC
        self.resets += 1

    def feed(self, samples: np.ndarray) -> Orientations | None:
        if len(samples) == 0:
            return None
        if self.kind is DEVICE_QUAT:
            q = normalize_quat(samples["quat"])
        else:
            q = euler_to_quat(samples["euler"])
        t = samples["t_us"].astype(np.int64)
        acc, gyr, mag = pseudo_imu(q, t, prev_quat=self._prev)
        flags = np.full(len(q), FLAG_DEVICE, dtype=np.uint8)
        resync_at = 0 if self._flag_next else -1
        flags[0] |= self._flag_next
        self._flag_next = 0
        self._prev = q[-1]
        return Orientations(t, q, np.zeros((len(q), 3)), flags, acc, gyr, mag, resync_at)


@dataclass(slots=True)
class SensorStream:
    """Reorder buffer + filter (or device converter) of one (unit, sensor)."""

    kind: BatchKind
    buffer: ReorderBuffer
    filt: ImuFilter | DeviceConverter
    samples_in: int = 0

    def push(self, x: np.ndarray, *, now_ns: int | None = None) -> list[Orientations]:
        self.samples_in += len(x)
        return self._run(self.buffer.push(x, now_ns=now_ns))

    def flush(self) -> list[Orientations]:
        return self._run(self.buffer.flush())

    def _run(self, released: list[Released]) -> list[Orientations]:
        outs: list[Orientations] = []
        for r in released:
            if r.reset:
                self.filt.reset()
            if len(r.samples):
                o = self.filt.feed(r.samples)
                if isinstance(self.filt, ImuFilter) and self.filt.period_s:
                    self.buffer.period_us = self.filt.period_s * 1e6
                if o is not None and len(o):
                    outs.append(o)
        return outs

    def push_block(self, b: PassBlock, row: tuple, *, now_ns: int) -> Any:
        """`push` of one sensor's new rows of a pass block (`row`: one of `b.rows`) for the
        common case: in order, after everything held, no reboot. Returns the one output (`Fed`
        where one filter period per sample, else `Orientations`), None if the reorder window
        released nothing, or False, having changed nothing, when the batch is not the common
        case: then call `push`. The block must hold this buffer's current held samples.
        """
        ok, t0, tl, seq0, _, _, s, na, e, n, tr0, t1, seq1 = row
        buf = self.buffer
        newest = buf._held_last if buf._held_n else buf._last_t
        if not ok or (newest is not None and t0 <= newest):
            return False
        last_seq = buf._last_seq
        if last_seq is not None and buf.period_us and buf._last_t is not None:
            # ReorderBuffer._is_reboot's counter check (t0 is after everything, see above).
            steps = (t0 - buf._last_t) / buf.period_us
            dseq = (seq0 - last_seq) % (1 << 32)
            if dseq >= 1 << 31:
                dseq -= 1 << 32
            d = abs(dseq - steps)
            if d > buf.seq_restart and d > 0.1 * steps:  # > max(seq_restart, 0.1 * steps)
                return False
        self.samples_in += e - na
        buf.last_arrival_ns = now_ns
        # ReorderBuffer._release_upto on the merged rows (sorted here).
        if not buf.window_us:
            n = e - s
        c = s + n
        if c < e:
            buf._held, buf._held_n, buf._held_last = b.raw[c * _IMU_SIZE : e * _IMU_SIZE], e - c, tl
        else:
            buf._held, buf._held_n, buf._held_last = None, 0, None
        if n == 0:
            return None
        buf._last_t = t1
        buf._last_seq = seq1
        # ImuFilter.feed's regular case, on row slices of the block.
        f: ImuFilter = self.filt  # type: ignore[assignment]
        p = f._period_us
        last_t = f._last_t
        if last_t is None:
            span, expect = t1 - tr0, n - 1
        else:
            span, expect = t1 - last_t, n
            if not 0.5 * p < tr0 - last_t < 1.5 * p:
                expect = -1
        if expect >= 0 and abs(span - expect * p) < 0.5 * p:
            # VQF's output arrays become bytes at once (the pass joins them as bytes anyway): a
            # thousand sensors' output dicts alive until the end of the pass cost ~3 µs per
            # sensor more in allocation than arrays freed right away (numpy's small-array cache).
            if f.mode9d:
                out = f._f.updateBatch(b.gyr[s:c], b.acc[s:c], b.mag[s:c])  # type: ignore[union-attr]
                res = (
                    out["quat9D"].tobytes(),
                    out["bias"].tobytes(),
                    out["restDetected"].tobytes(),
                    out["magDistDetected"].tobytes(),
                )
            else:
                out = f._f.updateBatch(b.gyr[s:c], b.acc[s:c], None)  # type: ignore[union-attr]
                res = (
                    out["quat6D"].tobytes(),
                    out["bias"].tobytes(),
                    out["restDetected"].tobytes(),
                    b"",
                )
            flag0 = f._flag_next
            f._flag_next = 0
            f._last_rec, f._last_i, f._last_t = b.rec, c - 1, t1
            return (b, s, c, res, flag0, tr0, t1)
        o = f.feed(b.rec[s:c])
        return o if o is not None and len(o) else None


@dataclass
class FilterBank:
    """One `SensorStream` per (unit, sensor), created on the first batch.

    mode9d: 9D (magnetometer) or 6D; resync_gap_s: s; reorder_window_s: s;
    vqf_params: VQF parameter overrides.
    """

    mode9d: bool = True
    resync_gap_s: float = 0.5
    reorder_window_s: float = 0.05
    vqf_params: dict[str, Any] = field(default_factory=dict)
    streams: dict[tuple[str, int], SensorStream] = field(default_factory=dict)

    def _stream(self, key: tuple[str, int], kind: BatchKind) -> SensorStream:
        s = self.streams.get(key)
        if s is None or s.kind is not kind:
            # A new sensor, or its firmware switched kind: start it afresh.
            filt: ImuFilter | DeviceConverter
            if kind is IMU:
                filt = ImuFilter(
                    mode9d=self.mode9d,
                    resync_gap_us=int(self.resync_gap_s * 1e6),
                    vqf_params=self.vqf_params,
                )
            elif kind in (DEVICE_QUAT, DEVICE_EULER):
                filt = DeviceConverter(kind)
            else:
                raise ValueError(f"fusion does not take {kind.name} batches")
            s = SensorStream(kind, ReorderBuffer(window_us=int(self.reorder_window_s * 1e6)), filt)
            self.streams[key] = s
        return s

    def push(
        self, unit: str, sensor: int, kind: BatchKind, x: np.ndarray, *, now_ns: int | None = None
    ) -> list[Orientations]:
        """Samples of one sensor in; orientations of the samples now released out."""
        return self._stream((unit, sensor), kind).push(x, now_ns=now_ns)

    def flush_stale(self, now_ns: int, *, after_ns: int | None = None) -> dict:
        """Release buffers whose last batch arrived more than `after_ns` (default: the reorder
        window) before `now_ns` (host ns): a unit that stopped sending keeps nothing back."""
        after = int(self.reorder_window_s * 1e9) if after_ns is None else after_ns
        out: dict[tuple[str, int], list[Orientations]] = {}
        for key, s in self.streams.items():
            buf = s.buffer
            if buf._held_n and now_ns - buf.last_arrival_ns > after:
                o = s.flush()
                if o:
                    out[key] = o
        return out

    def flush(self, unit: str, sensor: int) -> list[Orientations]:
        s = self.streams.get((unit, sensor))
        return s.flush() if s is not None else []

    def drop(self, unit: str, sensor: int) -> None:
        self.streams.pop((unit, sensor), None)

    # --- counters ------------------------------------------------------------------------------
    def counters(self) -> dict[str, int]:
        c = {"resyncs": 0, "resets": 0, "late_dropped": 0}
        for s in self.streams.values():
            c["resets"] += s.buffer.reboots
            c["late_dropped"] += s.buffer.late_dropped
            if isinstance(s.filt, ImuFilter):
                c["resyncs"] += s.filt.resyncs
                c["late_dropped"] += s.filt.too_close
        return c
