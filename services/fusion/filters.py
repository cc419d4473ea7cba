"""Orientation per sensor: one `SensorStream` per (unit, sensor), kept in a `FilterBank`.

A stream is a reorder buffer (`reorder.ReorderBuffer`: late samples sorted in, reboots
detected) followed by a VQF filter (`imu_filter.ImuFilter`, kind R) or a device converter
(`device.DeviceConverter`, kinds Q and E). `SensorStream.push` takes one batch through both;
`push_block` takes one sensor's rows of a pass block (`block.PassBlock`) when they are the
common case, with the decisions the block computed for all sensors at once, and otherwise
leaves them to `push`. Both end in the same methods of the buffer and of the filter.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.batches import DEVICE_EULER, DEVICE_QUAT, IMU, BatchKind
from services.fusion.block import IMU_SIZE, PassBlock
from services.fusion.device import DeviceConverter
from services.fusion.imu_filter import NOMINAL_RATES_HZ, ImuFilter, Orientations, estimate_period
from services.fusion.reorder import Released, ReorderBuffer

# Re-exported: what the offline path (services/fusion/offline.py) takes from here.
__all__ = [
    "NOMINAL_RATES_HZ",
    "FilterBank",
    "Orientations",
    "SensorStream",
    "estimate_period",
]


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

    def push_block(self, b: PassBlock, k: int, *, now_ns: int) -> Any:
        """`push` of sensor k's new rows of a pass block for the common case: in order, after
        everything held, no reboot. Returns the one output: True where one filter period per
        sample (VQF's output is item k of `b.vqf`), else `Orientations`; None if the reorder
        window released nothing, or False, having changed nothing, when the rows are not the
        common case: then call `push`. The block must hold this buffer's current held samples first
        (`ReorderBuffer.held_records`); the stream is of kind R, filter running.
        """
        if not b.in_order[k]:
            return False
        s, e, n = b.start[k], b.end[k], b.n_rel[k]
        c = s + n
        tail = b.raw[c * IMU_SIZE : e * IMU_SIZE] if c < e else None
        t1 = b.t_rel1[k] if n else None
        if not self.buffer.take_block(
            b.t0[k], b.seq0[k], tail, e - c, b.t_last[k], t1, b.seq_rel1[k], now_ns
        ):
            return False
        self.samples_in += e - b.new[k]
        if not n:
            return None
        f: ImuFilter = self.filt  # type: ignore[assignment]
        if f.update_regular(
            n, b.t_rel0[k], t1, b.gyr[s:c], b.acc[s:c], b.mag[s:c], b.rec, c - 1, b.vqf, k
        ):
            return True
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

    def stream(self, key: tuple[str, int], kind: BatchKind) -> SensorStream:
        """The sensor's stream for `kind`: a new sensor, or one whose firmware switched kind,
        starts afresh."""
        s = self.streams.get(key)
        if s is None or s.kind is not kind:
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
            buf = ReorderBuffer(window_us=int(self.reorder_window_s * 1e6), kind=kind)
            s = SensorStream(kind, buf, filt)
            self.streams[key] = s
        return s

    def push(
        self, unit: str, sensor: int, kind: BatchKind, x: np.ndarray, *, now_ns: int | None = None
    ) -> list[Orientations]:
        """Samples of one sensor in; orientations of the samples now released out."""
        return self.stream((unit, sensor), kind).push(x, now_ns=now_ns)

    def flush_stale(self, now_ns: int, *, after_ns: int | None = None) -> dict:
        """Release buffers whose last batch arrived more than `after_ns` (default: the reorder
        window) before `now_ns` (host ns): a unit that stopped sending keeps nothing back."""
        after = int(self.reorder_window_s * 1e9) if after_ns is None else after_ns
        out: dict[tuple[str, int], list[Orientations]] = {}
        for key, s in self.streams.items():
            # Most buffers hold nothing (no loss, nothing late): no call for those.
            if s.buffer.pending and s.buffer.is_stale(now_ns, after):
                o = s.flush()
                if o:
                    out[key] = o
        return out

    def flush(self, unit: str, sensor: int) -> list[Orientations]:
        s = self.streams.get((unit, sensor))
        return s.flush() if s is not None else []

    def counters(self) -> dict[str, int]:
        c = {"resyncs": 0, "resets": 0, "late_dropped": 0}
        for s in self.streams.values():
            c["resets"] += s.buffer.reboots
            c["late_dropped"] += s.buffer.late_dropped
            if isinstance(s.filt, ImuFilter):
                c["resyncs"] += s.filt.resyncs
                c["late_dropped"] += s.filt.too_close
        return c
