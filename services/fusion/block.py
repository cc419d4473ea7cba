"""A processing pass's raw (kind R) samples of many sensors in one array, and what the common
case needs of each sensor, computed vectorised for all of them.

Sensor k owns rows `start:end` of the block: first the samples its reorder buffer held, from
row `new` on those that arrived in this pass. `BlockRow` says, on Python scalars, whether they
are in order, how the session clock sees them and how many the reorder window releases (the
same rule as `ReorderBuffer._release_count`), so that per sensor only scalar bookkeeping and
one VQF call on row slices remain (`filters.SensorStream.push_block`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from schemas.batches import IMU, T_HOST_NS_MAX, T_US_MAX
from services.fusion.imu_filter import VqfOut
from services.fusion.reorder import SEQ_MASK

_I64_MAX = np.iinfo(np.int64).max
IMU_SIZE = IMU.dtype.itemsize  # bytes per record


class BlockRow(NamedTuple):
    """One sensor of a pass block (µs of unit time, row numbers of the block)."""

    in_order: bool  # the new rows strictly increase in t_us
    t0: int  # first new t_us
    t_last: int  # last new t_us
    seq0: int  # first new record counter
    y_min: int  # the lowest host ns - 1000 t_us of the new rows (session clock)
    t_y_min: int  # the t_us where y_min first occurs
    start: int  # first row (held rows first)
    new: int  # first new row
    end: int  # one past the last row
    n_rel: int  # rows the reorder window releases, if all rows are in order
    t_rel0: int  # t_us of the first released row
    t_rel1: int  # t_us of the last released row
    seq_rel1: int  # record counter of the last released row


class BlockRows(NamedTuple):
    """Orientation output of one sensor straight from a pass block: rows a:b went through VQF
    (`ImuFilter.update_regular`), t_us t0 .. t1."""

    block: PassBlock
    a: int
    b: int
    out: VqfOut
    t0: int
    t1: int


class PassBlock:
    """The raw samples of many sensors for one pass, in one `schemas.batches.IMU` array.

    chunks: every sensor's records' buffers (arrays, or bytes such as `payload[HEADER_SIZE:]`)
    in sensor order, its held samples first; n_held, n_new, next_seq: per sensor, how many
    were held and how many are new, and the record counter that continues its stream
    (`ReorderBuffer.next_seq`); window_us: the reorder window, µs.

    Copied out once for all sensors: t (M,) int64 µs; acc, gyr, mag (M, 3) C-contiguous float64
    (row slices go to VQF without a copy); raw, the records' bytes; `rows`, one `BlockRow` per
    sensor; `finite`, no NaN, infinity or time out of range anywhere.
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
        self.finite = bool(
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
        # Reorder window: rows at or before newest - window go out, and the leading run of
        # consecutive record counters (ReorderBuffer._release_count).
        if window_us > 0:
            n_rel = np.add.reduceat(t <= np.repeat(t[last] - window_us, sizes), st)
            s64 = seq.astype(np.int64)
            step = np.empty(len(t), dtype=bool)
            step[1:] = (s64[1:] - s64[:-1]) & SEQ_MASK == 1
            ns = np.asarray(next_seq, dtype=np.int64)
            step[st] = (ns < 0) | (s64[st] == ns)
            first_bad = np.minimum.reduceat(np.where(step, _I64_MAX, np.arange(len(t))), st)
            n_rel = np.maximum(n_rel, np.minimum(first_bad, en) - st)
        else:
            n_rel = sizes
        i1 = st + np.maximum(n_rel - 1, 0)
        self.rows: list[BlockRow] = list(
            map(
                BlockRow._make,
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
                ),
            )
        )

    def __len__(self) -> int:
        return len(self.rows)
