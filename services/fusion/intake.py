"""Intake: ingest bundles into per-sensor inboxes that wait for the next pass.

A bundle (`schemas.bundles`) holds the imu, device_quat and device_euler streams of many units.
Each stream is looked up once per (unit, sensor name) in a bounded cache: a `Route` of this
worker, another worker's sensor (skipped), no bed's (counted as unassigned, by worker 0 only:
every worker sees every unit), or a name that is no sensor number (a decode error). The records
join the inbox as they are (bytes, no array per stream). A bad bundle is dropped whole and
counted, never raised.

A bundle costs per stream, and at clinic scale a stream is one or two samples (ingest drains
every few ms), so the common case takes one loop over the stream headers: every stream's
identity (its header's kind code, lengths, owner and name bytes) was met before, checked by
`schemas.bundles.iter_raw`, and maps straight to its route and record size. Any other bundle
(a new identity, a fault anywhere) goes through `iter_raw` whole, with the same outcome.
"""

from __future__ import annotations

from operator import itemgetter
from typing import TYPE_CHECKING, Any

import numpy as np

from schemas.batches import (
    DEVICE_EULER,
    DEVICE_QUAT,
    IMU,
    ORIENTATION,
    SEGMENT,
    T_HOST_NS_MAX,
    T_US_MAX,
    BatchKind,
)
from schemas.bundles import RawStream, iter_raw, known_streams, stream_head
from schemas.errors import KinestreamError
from services.fusion.assignment import Slot
from services.fusion.beds import conj_bytes

if TYPE_CHECKING:
    from services.fusion.beds import BedState, Ring
    from services.fusion.clock import SessionClock
    from services.fusion.filters import SensorStream

MAX_ROUTE_KEYS = 100_000  # the route cache's bound: stream names come from the network
_ITEM_SIZE = itemgetter(2)  # of a `_known` value (route, kind, item size, owner, name)


# Samples of one sensor waiting for the pass: `n` records of `kind` (`records`: the bundle's
# bytes, or an array). The bundle's stream itself: no record of fusion's own per stream.
Part = RawStream


class Route:
    """One assigned (unit, sensor): its slot and what a pass needs of it, looked up once per
    assignment (routes hash by identity: cheaper than (unit, sensor) tuples, per message).

    conj: R_AS⁻¹ of the nominal mount (w x y z); ring, stream, clock: the sensor's calibration
    ring, filter stream and its unit's session clock, None until they exist; arrival: host ns
    of its newest input; ori_head, seg_head: its orientation and segment streams' headers in
    the output bundles (`schemas.bundles.stream_head`)."""

    __slots__ = (
        "arrival", "bed", "bed_id", "clock", "conj", "key", "ori_head", "ring", "seg_head",
        "segment", "sensor", "sensor_name", "slot", "stream", "unit",
    )  # fmt: skip

    def __init__(
        self,
        slot: Slot,
        bed: BedState,
        ring: Ring | None,
        stream: SensorStream | None,
        clock: SessionClock | None,
    ) -> None:
        self.key = (slot.unit, slot.sensor)
        self.unit, self.sensor, self.slot = slot.unit, slot.sensor, slot
        self.sensor_name = str(slot.sensor)  # its stream name in bundles
        self.bed_id, self.segment, self.bed = slot.bed, slot.segment, bed
        self.conj = conj_bytes(slot.mount)
        self.ring, self.stream, self.clock = ring, stream, clock
        self.arrival = 0
        self.ori_head = stream_head(ORIENTATION, self.unit, self.sensor_name)
        self.seg_head = stream_head(SEGMENT, self.bed_id, self.segment)


Inbox = dict[Route, list[Part]]


def _values_block(kind: BatchKind) -> tuple[int, int]:
    """(byte offset, count) of a record's float64 values, which are adjacent (acc, gyr, mag;
    quat; euler): one strided view checks them all at once."""
    names = {IMU: ("acc", "gyr", "mag"), DEVICE_QUAT: ("quat",), DEVICE_EULER: ("euler",)}[kind]
    fields = kind.dtype.fields
    assert fields is not None
    offset, end = fields[names[0]][1], fields[names[-1]][1] + fields[names[-1]][0].itemsize
    return offset, (end - offset) // 8


_VALUES = {k: _values_block(k) for k in (IMU, DEVICE_QUAT, DEVICE_EULER)}


def finite_rows(kind: BatchKind, a: np.ndarray) -> np.ndarray | None:
    """Mask of the records whose values are all finite and whose times are in range
    (`schemas.batches.T_US_MAX`, `T_HOST_NS_MAX`); None if all are (the usual case)."""
    offset, k = _VALUES[kind]
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    v = np.ndarray((len(a), k), dtype="<f8", buffer=a, offset=offset, strides=(a.itemsize, 8))
    t, h = a["t_us"], a["t_host_ns"]
    times_ok = bool(
        (t >= 0).all() and (t < T_US_MAX).all() and (h > 0).all() and (h < T_HOST_NS_MAX).all()
    )
    if times_ok and np.isfinite(v).all():
        return None
    ok = np.isfinite(v).all(axis=1)
    if not times_ok:
        ok &= (t >= 0) & (t < T_US_MAX) & (h > 0) & (h < T_HOST_NS_MAX)
    return ok


def arrays(parts: list[Part]) -> list[tuple[BatchKind, np.ndarray]]:
    """An inbox's parts as (kind, structured array)."""
    return [
        (
            p.kind,
            p.records
            if isinstance(p.records, np.ndarray)
            else np.frombuffer(p.records, dtype=p.kind.dtype),
        )
        for p in parts
    ]


_UNKNOWN = object()  # not in the route cache
_OTHER = object()  # a sensor of another worker's bed
_BAD = object()  # a raw stream name that is no sensor number


class Intake:
    """Bundles in, per-sensor inboxes out (`take`), with the counts of what was not kept."""

    def __init__(self, *, worker: int) -> None:
        self.worker = worker
        self.samples_in = 0
        self.unassigned = 0
        self.unassigned_units: set[str] = set()
        self.decode_errors = 0
        self._inbox: Inbox = {}
        self._routes: dict[tuple[str, int], Route] = {}
        self._claimed: set[tuple[str, int]] = set()
        # (unit, sensor name) -> route; None: no bed claims it; _OTHER: another worker's
        self._keys: dict[tuple[str, str], Any] = {}
        # A stream header's identity bytes (kind code, lengths, owner, name), checked before ->
        # (route, None or _OTHER as in _keys; kind; record size; owner; name): the common
        # case's one lookup per stream (`_known_bundle`).
        self._known: dict[bytes, tuple[Any, BatchKind, int, str, str]] = {}

    @property
    def has_input(self) -> bool:
        """Data waits for a pass."""
        return bool(self._inbox)

    def take(self) -> Inbox:
        """Everything that waits, per route in arrival order; the inboxes start empty."""
        inbox, self._inbox = self._inbox, {}
        return inbox

    def reroute(self, routes: dict[tuple[str, int], Route], claimed: set[tuple[str, int]]) -> None:
        """A new assignment: its routes (this worker's sensors) and every sensor a bed of the
        site claims. What waits follows the new routes, or is counted unassigned."""
        self._routes, self._claimed = routes, claimed
        self._keys.clear()
        self._known.clear()
        self.unassigned_units.clear()  # refilled by what still arrives unclaimed
        inbox, self._inbox = self._inbox, {}
        for r, parts in inbox.items():
            nr = routes.get(r.key)
            if nr is None:
                self.unassigned += sum(p.n for p in parts)
                self.unassigned_units.add(r.unit)
            else:
                nr.arrival = r.arrival
                self._inbox[nr] = parts

    def bundle(self, payload: bytes, *, now_ns: int) -> None:
        """One ingest bundle, host receive time `now_ns`."""
        if self._known and self._known_bundle(payload, now_ns):
            return
        try:
            streams = list(iter_raw(payload))  # all or nothing, as every receiver has it
        except KinestreamError:
            self.decode_errors += 1
            return
        for s in streams:
            self._stream(s, now_ns)

    def _known_bundle(self, payload: bytes, now_ns: int) -> bool:
        """`bundle` when every stream's identity is known and the bundle is whole (what
        `iter_raw` checks besides the identities: header, counts, sizes); False, having
        changed nothing, for anything else."""
        walked = known_streams(payload, self._known, _ITEM_SIZE)
        if walked is None:
            return False
        raw, streams = walked
        inbox, new, samples = self._inbox, tuple.__new__, 0
        for (r, kind, _, owner, name), b, end, n in streams:
            if r.__class__ is Route:
                samples += n
                part = new(Part, (kind, owner, name, raw[b:end], n))
                box = inbox.get(r)
                if box is None:
                    inbox[r] = [part]
                else:
                    box.append(part)
                r.arrival = now_ns
            elif r is None and self.worker == 0:
                self.unassigned += n
                if len(self.unassigned_units) < 1000:
                    self.unassigned_units.add(owner)
        self.samples_in += samples
        return True

    def _stream(self, s: RawStream, now_ns: int) -> None:
        kind = s.kind
        if kind is not IMU and kind is not DEVICE_QUAT and kind is not DEVICE_EULER:
            self.decode_errors += 1
            return
        rk = (s.owner, s.name)
        r = self._keys.get(rk, _UNKNOWN)
        if r is _UNKNOWN:
            r = self._route_of(s.owner, s.name)
            if len(self._keys) >= MAX_ROUTE_KEYS:
                self._keys.clear()
                self._known.clear()
            self._keys[rk] = r
        if r is not _BAD:
            head = stream_head(kind, s.owner, s.name)  # as in the bundle
            if head not in self._known:
                self._known[head] = (r, kind, kind.dtype.itemsize, s.owner, s.name)
        if r is None or r is _OTHER or r is _BAD:
            if r is _BAD:
                self.decode_errors += 1
            elif r is None and self.worker == 0:
                self.unassigned += s.n
                if len(self.unassigned_units) < 1000:
                    self.unassigned_units.add(s.owner)
            return
        n = s.n
        self.samples_in += n
        box = self._inbox.get(r)
        if box is None:
            self._inbox[r] = [s]
        else:
            box.append(s)
        r.arrival = now_ns

    def _route_of(self, unit: str, name: str) -> Route | object | None:
        """This worker's route of a stream; _OTHER for another worker's bed; None: no bed;
        _BAD: the name is no sensor number in its one spelling (0-15, no leading zero)."""
        if not name.isdigit() or str(int(name)) != name:
            return _BAD
        key = (unit, int(name))
        r = self._routes.get(key)
        if r is None and key in self._claimed:
            return _OTHER
        return r
