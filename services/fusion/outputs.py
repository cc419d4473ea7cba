"""What the fusion engine produces (its outbox): one `BatchesOut` per pass with every sensor's
orientation and segment samples, calibrations and session events."""

from __future__ import annotations

from dataclasses import dataclass
from operator import attrgetter
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas import keys
from schemas.batches import ORIENTATION, SEGMENT, decode, encode_split
from schemas.bundles import join_streams
from schemas.messages import Calibration, SessionEvent

if TYPE_CHECKING:
    from services.fusion.intake import Route


_ori_head = attrgetter("ori_head")  # Route -> its stream headers in the output bundles
_seg_head = attrgetter("seg_head")


@dataclass(slots=True)
class OrientationOut:
    unit: str
    sensor: int
    payload: bytes  # the encoded schemas.batches.ORIENTATION batch

    @property
    def data(self) -> np.ndarray:
        """The batch as a (read-only) structured array."""
        return decode(self.payload, ORIENTATION)[1]


@dataclass(slots=True)
class SegmentOut:
    bed: str
    segment: str
    payload: bytes  # the encoded schemas.batches.SEGMENT batch

    @property
    def data(self) -> np.ndarray:
        return decode(self.payload, SEGMENT)[1]


@dataclass
class CalibrationOut:
    msg: Calibration
    token: Any = None  # the request's reply handle (a Zenoh query), None for auto


@dataclass
class EventOut:
    msg: SessionEvent


@dataclass(slots=True)
class BatchesOut:
    """The orientation and segment samples of every sensor of one pass: routes[k] (its unit,
    sensor, bed, segment) owns rows ends[k-1]:ends[k] of `orientation` and of `segment`."""

    routes: list[Route]
    orientation: np.ndarray  # (N,) schemas.batches.ORIENTATION
    segment: np.ndarray  # (N,) schemas.batches.SEGMENT
    ends: list[int]

    def bundles(self) -> tuple[bytes, bytes]:
        """The orientation and the segment bundle (`schemas.bundles`), as published: every
        sensor's stream at once (`join_streams`, the routes' stream headers made once)."""
        routes, ends = self.routes, self.ends
        return (
            join_streams(
                ORIENTATION, list(map(_ori_head, routes)), self.orientation.tobytes(), ends
            ),
            join_streams(SEGMENT, list(map(_seg_head, routes)), self.segment.tobytes(), ends),
        )

    def expand(self) -> list[OrientationOut | SegmentOut]:
        """As OrientationOut and SegmentOut, sensor by sensor."""
        o_pay = encode_split(ORIENTATION, self.orientation, self.ends)
        s_pay = encode_split(SEGMENT, self.segment, self.ends)
        out: list[OrientationOut | SegmentOut] = []
        for r, op, sp in zip(self.routes, o_pay, s_pay, strict=True):
            out.append(OrientationOut(r.unit, r.sensor, op))
            out.append(SegmentOut(r.bed_id, r.segment, sp))
        return out


Out = BatchesOut | CalibrationOut | EventOut


def publications(o: Out, *, site: str, instance: str) -> list[tuple[str, bytes]]:
    """What the edge puts for one output: a pass's orientation and segment bundles, a
    calibration, an event (a calibration's reply to its query, if any, is the edge's)."""
    if isinstance(o, BatchesOut):
        ori, seg = o.bundles()
        return [
            (keys.data(site, "orientation", instance), ori),
            (keys.data(site, "segment", instance), seg),
        ]
    if isinstance(o, CalibrationOut):
        return [(keys.bed_calibration(site, o.msg.bed), o.msg.to_bytes())]
    return [(keys.bed_event(site, o.msg.bed), o.msg.to_bytes())]


def expand(outs: list[Out]) -> list[OrientationOut | SegmentOut | CalibrationOut | EventOut]:
    """An outbox with each `BatchesOut` as its per-sensor outputs, in order (for readers that
    want one sensor at a time: tests, benchmarks/accuracy.py)."""
    out: list[OrientationOut | SegmentOut | CalibrationOut | EventOut] = []
    for o in outs:
        if isinstance(o, BatchesOut):
            out += o.expand()
        else:
            out.append(o)
    return out
