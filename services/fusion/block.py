"""A processing pass's raw (kind R) samples of many sensors in one array, and what the common
case needs of each sensor, computed vectorised for all of them.

Sensor k owns rows `start[k]:end[k]` of the block: first the samples its reorder buffer held,
from row `new[k]` on those that arrived in this pass. The block's columns (one list of Python
scalars per quantity, item k for sensor k) say whether they are in order, how the session
clock sees them and how many the reorder window releases (the same rule as
`ReorderBuffer._release_count`), so that per sensor only scalar bookkeeping and one VQF call
on row slices remain (`filters.SensorStream.push_block`). Columns, not a record per sensor: a
pass reads a few items of each, and a thousand records per pass cost more to build.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from schemas.batches import IMU, T_HOST_NS_MAX, T_US_MAX
from services.fusion.imu_filter import VqfColumns
from services.fusion.reorder import SEQ_MASK

_I64_MAX = np.iinfo(np.int64).max
IMU_SIZE = IMU.dtype.itemsize  # bytes per record


class PassBlock:
    """The raw samples of many sensors for one pass, in one `schemas.batches.IMU` array.

    chunks: every sensor's records' buffers (arrays, or bytes such as `payload[HEADER_SIZE:]`)
    in sensor order, its held samples first; n_held, n_new, next_seq: per sensor, how many
    were held and how many are new, and the record counter that continues its stream
    (`ReorderBuffer.next_seq`); window_us: the reorder window, µs.

    Copied out once for all sensors: t (M,) int64 µs; acc, gyr, mag (M, 3) C-contiguous float64
    (row slices go to VQF without a copy); raw, the records' bytes; `finite`, no NaN, infinity
    or time out of range anywhere. Per sensor (lists, µs of unit time and row numbers of the
    block):

    - in_order: its new rows strictly increase in t_us;
    - t0, t_last, seq0: first and last new t_us, first new record counter;
    - y_min, t_y_min: the lowest host ns - 1000 t_us of the new rows (session clock) and the
      t_us where it first occurs;
    - start, new, end: its first row (held rows first), first new row, one past its last row;
    - n_rel: rows the reorder window releases (if all are in order), t_rel0 and t_rel1 the t_us
      of the first and last released row, seq_rel1 the record counter of the last;
    - starts, released_ends: start and start + n_rel as arrays;
    - vqf: VQF's output of the sensors whose released rows went through VQF as they are
      (`ImuFilter.update_regular`, item k for sensor k).
    """

    __slots__ = (
        "acc", "end", "finite", "gyr", "in_order", "mag", "n_rel", "new", "raw", "rec",
        "released_ends", "seq0", "seq_rel1", "start", "starts", "t", "t0", "t_last", "t_rel0",
        "t_rel1", "t_y_min", "vqf", "y_min",
    )  # fmt: skip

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
        self.in_order: list[bool] = in_order.tolist()
        self.t0: list[int] = t[nw].tolist()
        self.t_last: list[int] = t[last].tolist()
        self.seq0: list[int] = seq[nw].tolist()
        self.y_min: list[int] = ymin.tolist()
        self.t_y_min: list[int] = t[hit[np.searchsorted(hit, st)]].tolist()
        self.start: list[int] = st.tolist()
        self.new: list[int] = nw.tolist()
        self.end: list[int] = en.tolist()
        self.n_rel: list[int] = n_rel.tolist()
        self.t_rel0: list[int] = t[st].tolist()
        self.t_rel1: list[int] = t[i1].tolist()
        self.seq_rel1: list[int] = seq[i1].tolist()
        self.starts = st
        self.released_ends = st + n_rel
        self.vqf = VqfColumns(len(st))

    def __len__(self) -> int:
        return len(self.start)
