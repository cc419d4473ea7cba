"""A site-wide health report cut to what concerns one bed, for that bed's file (pure core).

Health goes to every open session (`sessions.ALL_ACTIVE`), but some reports list the whole
site: ingest's `sensors` (every sensor heard: 500 entries, ~72 kB, at 250 beds), kinematics'
`calibration_grades` (one per "<bed>/<joint>"), a recorder's `failing_beds`. Written whole,
250 files a second each got the same big report (half the bytes of every bed's file, all
compressed). Each bed's file gets the same message, a valid instance of the same model, with
those lists cut to the bed's own entries; everything else (the site-wide totals: datagrams,
rx_dropped, queue_dropped, ...) as published. A report that holds nothing of another bed is
written byte for byte as it came. docs/encoding.md (recordings) says what a file holds.
"""

from __future__ import annotations

from collections.abc import Mapping

import pydantic_core

from schemas.messages import IngestHealth, KinematicsHealth, Message, RecorderHealth

Sensor = tuple[str, int]  # (unit, sensor)
# The field of each report that lists the whole site, and whether it is a dict.
_SITE_WIDE: dict[type[Message], tuple[str, bool]] = {
    IngestHealth: ("sensors", False),
    KinematicsHealth: ("calibration_grades", True),
    RecorderHealth: ("failing_beds", False),
}


class BedShare:
    """One report and its payload as received; `payload(bed)` is what that bed's file gets.
    The report is indexed and its entries serialised once; each bed's cut is the report less
    the field, serialised once, with the bed's entries spliced in: the same bytes as
    `to_bytes()` of the cut model (checked: else that is what is written)."""

    def __init__(
        self,
        msg: Message,
        payload: bytes,
        *,
        sensors: Mapping[str, tuple[Sensor, ...]] | None,
    ) -> None:
        """sensors: bed -> its (unit, sensor) pairs by the assignment in force; None without
        one (which sensors are a bed's is not known: ingest's report is written whole)."""
        self.msg, self.raw, self.sensors = msg, payload, sensors
        self._field, self._is_dict = _SITE_WIDE.get(type(msg), ("", False))
        self._entries: list = []  # the field's entries, in order
        self._index: dict = {}  # (unit, sensor) or bed -> [positions]
        if isinstance(msg, IngestHealth):
            self._entries = list(msg.sensors)
            for i, c in enumerate(msg.sensors):
                self._index.setdefault((c.unit, c.sensor), []).append(i)
        elif isinstance(msg, KinematicsHealth):
            self._entries = list(msg.calibration_grades.items())
            for i, k in enumerate(msg.calibration_grades):
                self._index.setdefault(k.partition("/")[0], []).append(i)
        elif isinstance(msg, RecorderHealth):
            self._entries = list(msg.failing_beds)
            for i, b in enumerate(msg.failing_beds):
                self._index.setdefault(b, []).append(i)
        self._json: list[bytes | None] = [None] * len(self._entries)
        self._frame: tuple[bytes, bytes] | None = None  # the cut's bytes around its entries
        self._cuts: dict[tuple[int, ...], bytes] = {}  # the entries kept -> payload

    def payload(self, bed: str) -> bytes:
        if not self._field:
            return self.raw
        if isinstance(self.msg, IngestHealth):
            if self.sensors is None:
                return self.raw
            kept = sorted(i for p in self.sensors.get(bed, ()) for i in self._index.get(p, ()))
        else:
            kept = self._index.get(bed, [])
        if len(kept) == len(self._entries):  # nothing of another bed in it: as published
            return self.raw
        key = tuple(kept)
        out = self._cuts.get(key)
        if out is None:
            out = self._cuts[key] = self._splice(kept)
        return out

    def _cut(self, kept: list[int]) -> Message:
        """The report with only the entries `kept` (positions) in its site-wide field."""
        part = [self._entries[i] for i in kept]
        return self.msg.model_copy(update={self._field: dict(part) if self._is_dict else part})

    def _splice(self, kept: list[int]) -> bytes:
        if self._frame is None:
            empty = self._cut([]).to_bytes()
            tail = b"{}}" if self._is_dict else b"[]}"
            if not empty.endswith(b'"' + self._field.encode() + b'":' + tail):
                self._frame = (b"", b"")  # not the last field: serialised whole, each cut
            else:
                self._frame = (empty[:-2], empty[-2:])
        head, end = self._frame
        if not head:
            return self._cut(kept).to_bytes()
        parts = []
        for i in kept:
            j = self._json[i]
            if j is None:
                e = self._entries[i]
                # pydantic's own serialiser, as in to_bytes (a dict entry: its "key":value)
                j = self._json[i] = (
                    pydantic_core.to_json({e[0]: e[1]})[1:-1]
                    if self._is_dict
                    else pydantic_core.to_json(e)
                )
            parts.append(j)
        return head + b",".join(parts) + end
