"""The fusion pipeline without I/O: batches in, orientation/segment batches and messages out.

`FusionEngine.handle_bundle` takes one ingest bundle as published, `handle` one decoded batch,
of one (unit, sensor); `tick` runs a processing pass and the timers (stale reorder buffers,
pending calibrations, auto-calibration); `request_calibration` starts a command; `set_config`
swaps the assignment at run time. Everything produced is appended to `outbox`: `drain()` gives
it as one OrientationOut/SegmentOut per sensor and pass (with the encoded payload; `.data`
decodes it), `drain_batches()` as the Zenoh edge (service.py) publishes it, one `BatchesOut`
per pass.

A pass costs per sensor what Python does per (sensor, pass), so the common case is vectorised
over all sensors of the pass: `filters.PassBlock` joins the kind-R data of every sensor, the
clock and the reorder buffer decide on Python scalars, VQF runs on row slices of the block, and
`_emit_all` computes session times, segment orientations and output arrays for all sensors at
once. Anything else (device data, reordering, reboots, gaps, a filter starting) takes the
per-sensor path, which gives the same numbers.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

import numpy as np

from schemas.batches import (
    DEVICE_EULER,
    DEVICE_QUAT,
    FLAG_CALIBRATED,
    FLAG_MAG_DIST,
    FLAG_REST,
    IMU,
    ORIENTATION,
    SEGMENT,
    T_HOST_NS_MAX,
    T_US_MAX,
    BatchKind,
    decode,
    encode_split,
)
from schemas.bundles import BundleWriter, RawStream, iter_raw
from schemas.config import ClinicConfig
from schemas.errors import KinestreamError
from schemas.messages import (
    CalibrateRequest,
    Calibration,
    FusionHealth,
    SessionEvent,
)
from services.fusion.assignment import Assignment, Slot, reference_segment
from services.fusion.calibration import SensorWindow, Thresholds, calibrate_bed
from services.fusion.clock import SessionClock
from services.fusion.filters import FilterBank, ImuFilter, PassBlock, SensorStream, cat_records
from services.fusion.segments import quat_conj, segment_quats
from services.fusion.settings import FusionSettings

INPUT_KINDS = (IMU, DEVICE_QUAT, DEVICE_EULER)
log = logging.getLogger("kinestream.fusion")


# --- outputs ---------------------------------------------------------------------------------
@dataclass(slots=True)
class OrientationOut:
    unit: str
    sensor: int
    payload: bytes  # the encoded schemas.batches.ORIENTATION batch, as published

    @property
    def data(self) -> np.ndarray:
        """The batch as a (read-only) structured array."""
        return decode(self.payload, ORIENTATION)[1]


@dataclass(slots=True)
class SegmentOut:
    bed: str
    segment: str
    payload: bytes  # the encoded schemas.batches.SEGMENT batch, as published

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


Out = OrientationOut | SegmentOut | CalibrationOut | EventOut


@dataclass(slots=True)
class BatchesOut:
    """The orientation and segment samples of every sensor of one pass: routes[k] (its unit,
    sensor, bed, segment) owns rows ends[k-1]:ends[k] of `orientation` and of `segment`."""

    routes: list[Route]
    orientation: np.ndarray  # (N,) schemas.batches.ORIENTATION
    segment: np.ndarray  # (N,) schemas.batches.SEGMENT
    ends: list[int]

    def bundles(self) -> tuple[bytes, bytes]:
        """The orientation and the segment bundle (`schemas.bundles`), as published."""
        ori, seg = BundleWriter(), BundleWriter()
        o_raw, s_raw = self.orientation.tobytes(), self.segment.tobytes()
        o_size, s_size = ORIENTATION.dtype.itemsize, SEGMENT.dtype.itemsize
        a = 0
        for r, e in zip(self.routes, self.ends, strict=True):
            ori.add_records(
                ORIENTATION, r.unit, r.sensor_name, o_raw[a * o_size : e * o_size], e - a
            )
            seg.add_records(SEGMENT, r.bed_id, r.segment, s_raw[a * s_size : e * s_size], e - a)
            a = e
        return ori.finish(), seg.finish()

    def expand(self) -> list[OrientationOut | SegmentOut]:
        """As OrientationOut and SegmentOut, sensor by sensor."""
        o_pay = encode_split(ORIENTATION, self.orientation, self.ends)
        s_pay = encode_split(SEGMENT, self.segment, self.ends)
        out: list[OrientationOut | SegmentOut] = []
        for r, op, sp in zip(self.routes, o_pay, s_pay, strict=True):
            out.append(OrientationOut(r.unit, r.sensor, op))
            out.append(SegmentOut(r.bed_id, r.segment, sp))
        return out


MAX_PENDING_CALIBRATIONS = 4  # per bed: more requests while those capture are refused
AUTO_STEP_NS = 250_000_000  # auto-calibration candidate windows end every 250 ms of session time
APPLY_DELAY_S = 0.5  # > the data one pass can carry past a window end (20 ms passes)


# --- per-sensor recent data (calibration windows) ---------------------------------------------
# One emitted batch: (newest t_ns, lo, hi, (t_ns, quat, bias), (acc, gyr, mag), off): rows
# lo..hi-1 of a pass's t_ns (N,) ns, quat (N, 4), bias (N, 3); the raw readings (., 3) of those
# samples from row `off` on (the pass block's, or the sensor's own arrays).
Chunk = tuple[int, int, int, tuple, tuple, int]


@dataclass(slots=True)
class Ring:
    """The recent orientation output of one sensor (chunks, trimmed by session time).

    Chunks are views of a pass's arrays (no copy per sensor and pass); `FusionEngine._trim`
    bounds how long they keep a pass alive."""

    chunks: deque[Chunk] = field(default_factory=deque)
    last_resync_ns: int = 0  # session time of the newest FLAG_RESYNC sample
    latest_ns: int | None = None

    def add(self, chunk: Chunk, resync_ns: int | None) -> None:
        last = chunk[0]
        if self.latest_ns is not None and last < self.latest_ns - 1_000_000_000:
            self.chunks.clear()  # the session time went back (clock restarted): a new epoch
        self.chunks.append(chunk)
        if resync_ns is not None:
            self.last_resync_ns = resync_ns
        self.latest_ns = last  # the newest chunk, not the maximum ever seen

    def trim(self, keep_from_ns: int) -> None:
        while self.chunks and self.chunks[0][0] < keep_from_ns:
            self.chunks.popleft()

    def times(self) -> list[np.ndarray]:
        """Session times (ns) of the chunks, oldest first."""
        return [c[3][0][c[1] : c[2]] for c in self.chunks]

    def window(self, slot: Slot, start_ns: int, end_ns: int, period_s: float) -> SensorWindow:
        parts = [c for c in self.chunks if c[0] >= start_ns and c[3][0][c[1]] <= end_ns]
        if parts:
            t = np.concatenate([c[3][0][c[1] : c[2]] for c in parts])
            m = (t >= start_ns) & (t <= end_ns)
            quat, bias = (np.concatenate([c[3][i][c[1] : c[2]] for c in parts])[m] for i in (1, 2))
            acc, gyr, mag = (
                np.concatenate([c[4][i][c[5] : c[5] + c[2] - c[1]] for c in parts])[m]
                for i in (0, 1, 2)
            )
            t = t[m]
        else:
            t = np.zeros(0, dtype=np.int64)
            quat = np.zeros((0, 4))
            acc = gyr = mag = bias = np.zeros((0, 3))
        return SensorWindow(
            slot.unit, slot.sensor, slot.segment, slot.mount, t, quat, acc, gyr, mag, bias, period_s
        )


@dataclass
class Pending:
    """A calibration being captured: window [start, end] session ns, answer by `deadline`."""

    start_ns: int
    end_ns: int
    deadline_ns: int
    trigger: str
    token: Any


@dataclass(slots=True)
class BedState:
    mounts: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # calibrated R_AS
    # The same, conjugated (R_AS⁻¹, w x y z), as the segment product wants them (`_conj`).
    conj: dict[tuple[str, int], bytes] = field(default_factory=dict)
    calibration: Calibration | None = None
    session_start_ns: int = 0
    last_data_ns: int | None = None
    auto_armed: bool = True
    auto_refusal_sent: bool = False
    # Auto-calibration windows end on a grid in session time (not when a check happens to
    # run), and an accepted one applies from `window end + APPLY_DELAY_S`, so a replay at any
    # speed calibrates the same samples as the live session did.
    auto_grid_ns: int | None = None
    staged_conj: dict[tuple[str, int], bytes] | None = None
    staged_mounts: dict[tuple[str, int], np.ndarray] | None = None
    staged_from_ns: int = 0
    pending: list[Pending] = field(default_factory=list)


def _conj(q: np.ndarray) -> bytes:
    """R_AS⁻¹ (w x y z) of a mount R_AS (4,) as float64 bytes: a pass joins one per sensor."""
    return np.ascontiguousarray(quat_conj(q), dtype=np.float64).tobytes()


class Route:
    """One assigned (unit, sensor): its slot and what a pass needs of it, looked up once per
    assignment (routes hash by identity: cheaper than (unit, sensor) tuples, per message).

    conj: R_AS⁻¹ of the nominal mount (w x y z); ring, stream, clock: the sensor's calibration
    ring, filter stream and its unit's session clock, None until they exist; arrival: host ns
    of its newest input."""

    __slots__ = (
        "arrival", "bed", "bed_id", "clock", "conj", "key", "ring", "segment", "sensor",
        "sensor_name", "slot", "stream", "unit",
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
        self.conj = _conj(slot.mount)
        self.ring, self.stream, self.clock = ring, stream, clock
        self.arrival = 0


def _arrays(parts: list[tuple[BatchKind, Any, int]]) -> list[tuple[BatchKind, np.ndarray]]:
    """An inbox's parts (kind, records buffer, count) as (kind, structured array)."""
    return [
        (k, b if isinstance(b, np.ndarray) else np.frombuffer(b, dtype=k.dtype))
        for k, b, _ in parts
    ]


def _values_block(kind: BatchKind) -> tuple[int, int]:
    """(byte offset, count) of a record's float64 values, which are adjacent (acc, gyr, mag;
    quat; euler): one strided view checks them all at once."""
    names = {IMU: ("acc", "gyr", "mag"), DEVICE_QUAT: ("quat",), DEVICE_EULER: ("euler",)}[kind]
    fields = kind.dtype.fields
    assert fields is not None
    offset, end = fields[names[0]][1], fields[names[-1]][1] + fields[names[-1]][0].itemsize
    return offset, (end - offset) // 8


_VALUES = {k: _values_block(k) for k in (IMU, DEVICE_QUAT, DEVICE_EULER)}


def _finite_rows(kind: BatchKind, a: np.ndarray) -> np.ndarray | None:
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


_UNKNOWN = object()  # not in the route cache
_OTHER = object()  # a sensor of another worker's bed
_BAD = object()  # a raw stream name that is no sensor number
_clock_of = attrgetter("clock")  # Route -> its SessionClock, for map() over a pass's routes
_newest_piece_issued = SessionClock.newest_piece_issued


class FusionEngine:
    """One fusion worker's state: filters, clocks, assignment, calibrations (no I/O)."""

    def __init__(self, config: ClinicConfig, settings: FusionSettings) -> None:
        self.settings = settings
        self.site = settings.site
        self.bank = FilterBank(
            mode9d=settings.mode == "9d",
            resync_gap_s=settings.resync_gap_s,
            reorder_window_s=settings.reorder_window_s,
        )
        self._window_us = int(settings.reorder_window_s * 1e6)  # as the reorder buffers have it
        self.th = Thresholds(
            gyr_rad_s=settings.still_gyr_rad_s,
            acc_std=settings.still_acc_std,
            spread_deg=settings.still_spread_deg,
            max_gap_s=settings.max_gap_s,
            max_tilt_deg=settings.max_tilt_deg,
        )
        self.clocks: dict[str, SessionClock] = {}
        self.rings: dict[tuple[str, int], Ring] = {}
        self.beds: dict[str, BedState] = {}
        self.outbox: list[Out | BatchesOut] = []
        self.samples_in = 0
        self.samples_out = 0
        self.unassigned = 0
        self.unassigned_units: set[str] = set()
        self.decode_errors = 0
        # Records with a NaN or infinite value, or a time out of range: dropped before any
        # filter or clock sees them.
        self.nonfinite = 0
        self._nonfinite_warned: set[tuple[str, int]] = set()
        # Per sensor: the parts (kind, records buffer, count) waiting for the pass.
        self._inbox: dict[Route, list[tuple[BatchKind, Any, int]]] = {}
        self._routes: dict[tuple[str, int], Route] = {}
        # (unit, sensor name) -> route; None: no bed claims it; _OTHER: another worker's
        self._keys: dict[tuple[str, str], Any] = {}
        self._next_trim_ns = 0
        self._apply_config(config)

    # --- configuration ---------------------------------------------------------------------------
    @property
    def auto(self) -> bool:
        s = self.settings.auto_calibrate
        return self.config.auto_calibrate if s is None else s

    def _apply_config(self, config: ClinicConfig) -> set[str]:
        new = Assignment(config, workers=self.settings.workers, worker=self.settings.worker)
        old = getattr(self, "assignment", None)
        changed = set(new.beds) if old is None else old.diff(new)
        self.config = config
        self.assignment = new
        for bid in changed:
            self.beds.pop(bid, None)
        for bid in new.beds:
            self.beds.setdefault(bid, BedState(auto_armed=self.auto))
        self._routes = {
            key: Route(
                slot,
                self.beds[slot.bed],
                self.rings.get(key),
                self.bank.streams.get(key),
                self.clocks.get(slot.unit),
            )
            for key, slot in new.slots.items()
        }
        self._claimed = {(s.unit, s.sensor) for b in config.beds for s in b.sensors}
        self._keys.clear()
        self.unassigned_units.clear()  # refilled by what still arrives unclaimed
        # What waits for the next pass follows the new assignment (or is counted unassigned).
        inbox, self._inbox = self._inbox, {}
        for r, parts in inbox.items():
            nr = self._routes.get(r.key)
            if nr is None:
                self.unassigned += sum(p[2] for p in parts)
                self.unassigned_units.add(r.unit)
            else:
                nr.arrival = r.arrival
                self._inbox[nr] = parts
        return changed

    def set_config(self, config: ClinicConfig, *, now_ns: int) -> set[str]:
        """Replace the assignment at run time; returns the bed ids whose setup changed (their
        calibration is dropped: segments go back to the nominal mounts until recalibrated)."""
        if config.site != self.site:
            raise ValueError(f"configuration is for site {config.site!r}, this is {self.site!r}")
        changed = self._apply_config(config)
        for bid in sorted(changed):
            if bid in self.assignment.beds:
                self._event(bid, "assignment", now_ns, "sensor assignment changed")
        return changed

    # --- data ------------------------------------------------------------------------------------
    def handle_bundle(self, payload: bytes, *, now_ns: int) -> None:
        """One ingest bundle (`schemas.bundles`: imu, device_quat and device_euler streams of
        units), host receive time `now_ns`.

        A bad bundle is counted in `decode_errors` and dropped whole, never raised; a raw
        stream whose name is no sensor number is counted there too. Streams of another worker's
        beds are skipped; of no bed, counted as unassigned (by worker 0 only: every worker sees
        every unit). The records
        join the pass block as they are (no array per stream).
        """
        try:
            streams = list(iter_raw(payload))  # all or nothing, as every receiver has it
        except KinestreamError:
            self.decode_errors += 1
            return
        for s in streams:
            self._intake(s, now_ns)

    def _intake(self, s: RawStream, now_ns: int) -> None:
        kind = s.kind
        if kind is not IMU and kind is not DEVICE_QUAT and kind is not DEVICE_EULER:
            self.decode_errors += 1
            return
        rk = (s.owner, s.name)
        r = self._keys.get(rk, _UNKNOWN)
        if r is _UNKNOWN:
            r = self._route_of(s.owner, s.name)
            if len(self._keys) >= 100_000:  # bounded: names come from the network
                self._keys.clear()
            self._keys[rk] = r
        if r is None or r is _OTHER or r is _BAD:
            if r is _BAD:
                self.decode_errors += 1
            elif r is None and self.settings.worker == 0:
                self.unassigned += s.n
                if len(self.unassigned_units) < 1000:
                    self.unassigned_units.add(s.owner)
            return
        n = s.n
        self.samples_in += n
        box = self._inbox.get(r)
        part = (kind, s.records, n)
        if box is None:
            self._inbox[r] = [part]
        else:
            box.append(part)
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

    def handle(
        self, unit: str, sensor: int, kind: BatchKind, data: np.ndarray, *, now_ns: int
    ) -> None:
        """One batch of one sensor (IMU, DEVICE_QUAT or DEVICE_EULER), host time `now_ns`.

        Cheap: the batch waits in the sensor's inbox until `process`, which runs every sensor's
        pipeline once per call on everything that arrived (fewer, larger VQF batches under load).
        """
        if kind not in INPUT_KINDS:
            raise ValueError(f"fusion does not take {kind.name} batches")
        r = self._routes.get((unit, sensor))
        if r is None:
            self.unassigned += len(data)
            self.unassigned_units.add(unit)
            return
        if len(data):
            if data.dtype != kind.dtype or not data.flags.c_contiguous:
                data = np.ascontiguousarray(data, dtype=kind.dtype)
            self.samples_in += len(data)
            self._inbox.setdefault(r, []).append((kind, data, len(data)))
            r.arrival = now_ns

    @property
    def has_input(self) -> bool:
        """Data waits for a pass."""
        return bool(self._inbox)

    def process(self, now_ns: int) -> int:
        """Run the pipeline of every sensor with data waiting (see `handle`); returns how many
        sensors the pass had."""
        inbox, self._inbox = self._inbox, {}
        if not inbox:
            return 0
        block, in_block = self._block(inbox)
        if block is not None and not block.finite:
            # Ingest never publishes NaN or infinity, but anyone on the site's bus can, and one
            # such sample would corrupt a filter's state for good: drop those records first.
            self._drop_nonfinite(inbox)
            block, in_block = self._block(inbox)
        rows: Iterator[tuple] = iter(block.rows) if block is not None else iter(())
        routes_in_block = iter([*in_block, None])  # in inbox order
        nxt = next(routes_in_block)
        results: list[tuple[Route, Any]] = []
        dirty: set[str] = set()  # units whose buffers a reboot flushed: their rows are stale
        for r, parts in inbox.items():
            now = r.arrival
            row = None
            if r is nxt:
                row = next(rows)
                nxt = next(routes_in_block)
            st, clock = r.stream, r.clock
            if (
                row is not None
                and row[0]
                and block is not None
                and st is not None
                and clock is not None
                and not (dirty and r.unit in dirty)
            ):
                c = clock.observe_row(row[1], row[2], row[4], row[5])
                if c is not None:  # not a reboot or a clock jump (`_run` maps those)
                    na, e = row[7], row[8]
                    if c:
                        clock.observe(block.t[na:e], block.rec["t_host_ns"][na:e], jumped=False)
                    o = st.push_block(block, row, now_ns=now)
                    if o is False:  # not the common case after all: the per-sensor push
                        reboots = st.buffer.reboots
                        for o in st.push(block.rec[na:e], now_ns=now):
                            results.append((r, o))
                        if st.buffer.reboots > reboots:
                            self._event(
                                r.bed_id, "reset", now, f"unit {r.unit} sensor {r.sensor} restarted"
                            )
                    elif o is not None:
                        results.append((r, o))
                    continue
            arrays = _arrays(parts)
            i = 0
            while i < len(arrays):
                # Consecutive parts of one kind go through together, unless the unit rebooted
                # between them (each epoch must meet its own clock).
                kind = arrays[i][0]
                j = i + 1
                while (
                    j < len(arrays)
                    and arrays[j][0] is kind
                    and int(arrays[j][1]["t_us"][0])
                    >= int(arrays[j - 1][1]["t_us"][-1]) - 1_000_000
                ):
                    j += 1
                data = cat_records([a[1] for a in arrays[i:j]])
                self._run(r, kind, data, now, results, dirty)
                i = j
        self._emit_all(results, now_ns)
        return len(inbox)

    def _count_nonfinite(self, r: Route, n: int) -> None:
        self.nonfinite += n
        if r.key not in self._nonfinite_warned:  # once per sensor: a flood must not fill the log
            self._nonfinite_warned.add(r.key)
            log.warning(
                "unit %s sensor %s: %d record(s) with NaN, infinity or an impossible time "
                "dropped (not from ingest, which rejects them: another publisher on the site?)",
                r.unit, r.sensor, n,
            )  # fmt: skip

    def _block(
        self, inbox: dict[Route, list[tuple[BatchKind, Any, int]]]
    ) -> tuple[PassBlock | None, list[Route]]:
        """The common case of every sensor at once: its held and new kind-R samples in one
        block; and the routes in it, in inbox order."""
        chunks: list[Any] = []
        n_held: list[int] = []
        n_new: list[int] = []
        next_seq: list[int] = []
        in_block: list[Route] = []
        for r, parts in inbox.items():
            st = r.stream
            # Can `push_block` take this sensor's data (kind R, filter running)?
            if not parts or st is None or st.kind is not IMU or not st.filt.running:  # type: ignore[union-attr]
                continue
            if len(parts) == 1:
                kind, buf, n = parts[0]
                if kind is not IMU:
                    continue
                held = st.buffer
                if held.pending:
                    chunks.append(held.held_records)
                chunks.append(buf)
            else:
                if any(p[0] is not IMU for p in parts):
                    continue
                held = st.buffer
                if held.pending:
                    chunks.append(held.held_records)
                chunks.extend(p[1] for p in parts)
                n = sum(p[2] for p in parts)
            n_held.append(held.pending)
            n_new.append(n)
            next_seq.append(held.next_seq)
            in_block.append(r)
        if not in_block:
            return None, in_block
        return PassBlock(chunks, n_held, n_new, next_seq, window_us=self._window_us), in_block

    def _drop_nonfinite(self, inbox: dict[Route, list[tuple[BatchKind, Any, int]]]) -> None:
        """Remove the records with a non-finite value from the inbox's parts; count them."""
        for r, parts in inbox.items():
            kept = []
            for kind, a in _arrays(parts):
                ok = _finite_rows(kind, a)
                if ok is not None:
                    self._count_nonfinite(r, len(a) - int(ok.sum()))
                    a = a[ok]
                if len(a):
                    kept.append((kind, a, len(a)))
            parts[:] = kept

    def _run(
        self,
        r: Route,
        kind: BatchKind,
        data: np.ndarray,
        now_ns: int,
        results: list[tuple[Route, Any]],
        dirty: set[str],
    ) -> None:
        """One sensor's new data through clock and filter; outputs appended to `results`."""
        ok = _finite_rows(kind, data)
        if ok is not None:  # see `process`
            self._count_nonfinite(r, len(data) - int(ok.sum()))
            data = data[ok]
            if not len(data):
                return
        unit, sensor = r.unit, r.sensor
        clock = self.clocks.get(unit)
        if clock is None:
            clock = self.clocks[unit] = SessionClock(
                window_s=self.settings.clock_window_s, slew_s=self.settings.clock_slew_s
            )
        jumped = clock.restarts_with(data["t_us"], data["t_host_ns"])
        if jumped:
            # A new clock epoch (reboot): everything of the old one, what this pass produced so
            # far and what the unit's buffers still hold, is mapped with the old clock first.
            dirty.add(unit)
            for key in [k for k in self.bank.streams if k[0] == unit]:
                s = self._routes.get(key)
                if s is not None:
                    results += [(s, o) for o in self.bank.flush(*key)]
            self._emit_all(results, now_ns)
            results.clear()
        clock.observe(data["t_us"], data["t_host_ns"], jumped=jumped)
        r.clock = clock
        stream = self.bank.streams.get((unit, sensor))
        reboots = stream.buffer.reboots if stream is not None else 0
        outs = self.bank.push(unit, sensor, kind, data, now_ns=now_ns)
        r.stream = self.bank.streams[(unit, sensor)]  # new, or replaced for another kind
        if r.stream.buffer.reboots > reboots:
            self._event(r.bed_id, "reset", now_ns, f"unit {unit} sensor {sensor} restarted")
        results += [(r, o) for o in outs]

    def _emit_all(self, results: list[tuple[Route, Any]], now_ns: int) -> None:
        """Session time, ORIENTATION and SEGMENT batches for every sensor of a pass at once.

        `results`: (route, `filters.Fed` or `Orientations`). One vectorised pass over all
        sensors' samples (rows gathered from the pass block, clock pieces, quaternion products,
        the structured arrays and their encoding); per sensor only one loop of bookkeeping and
        C-level transposes (zip, map): the per-sensor numpy call overhead, not the arithmetic,
        dominates small batches.
        """
        if not results:
            return
        routes_t, outs = zip(*results, strict=True)
        routes = list(routes_t)
        cols = None
        if set(map(type, outs)) == {tuple}:
            cols = self._columns_of_block(routes, outs)
        if cols is None:
            cols = self._columns(results)
        sizes, t_us, quat, bias, flags, pieces, srcs, offs, resync = cols
        rep = np.repeat
        sz = np.asarray(sizes)
        ends_a = np.cumsum(sz)
        n = int(ends_a[-1])
        ends = ends_a.tolist()
        starts = (ends_a - sz).tolist()
        # Session time: most sensors map on their clock's newest piece, the rest piece-wise.
        if None in pieces:
            slow = [k for k, p in enumerate(pieces) if p is None]
            pieces = [(0, 0, 0.0) if p is None else p for p in pieces]
        else:
            slow = []
        ps, pn, pr = zip(*pieces, strict=True)
        p_start = np.array(ps, dtype=np.int64)
        p_ns = np.array(pn, dtype=np.int64)
        p_rate = np.array(pr, dtype=np.float64)
        t_ns = rep(p_ns, sz) + np.rint((t_us - rep(p_start, sz)) * rep(p_rate, sz)).astype(np.int64)
        for k in slow:
            a, b = starts[k], ends[k]
            t_ns[a:b] = self.clocks[routes[k].unit].map(t_us[a:b])
        ori = np.empty(n, dtype=ORIENTATION.dtype)
        ori["t_us"] = t_us
        ori["t_ns"] = t_ns
        ori["quat"] = quat
        ori["bias"] = bias
        ori["flags"] = flags
        # One loop per sensor: its mount (calibrated if there is one), calibration ring
        # (`Ring.add`, inline), and whether its bed's session needs a look (below).
        pass_arrays = (t_ns, quat, bias)
        conj: list[bytes] = []
        calibrated: list[int] = []  # sensors with a calibrated mount
        staged: list[int] = []  # sensors of beds with a staged calibration
        beds_new: list[int] = []  # sensors of beds whose session starts or has no auto grid
        rings = self.rings
        idle = self.settings.session_idle_s * 1e9
        for k, (r, a, b, last, src, off) in enumerate(
            zip(routes, starts, ends, t_ns[ends_a - 1].tolist(), srcs, offs, strict=True)
        ):
            bed = r.bed
            if bed.conj and (m := bed.conj.get(r.key)) is not None:
                conj.append(m)
                calibrated.append(k)
            else:
                conj.append(r.conj)
            if bed.staged_conj is not None:
                staged.append(k)
            # A bed seen at this time already (with its auto grid set) needs nothing more; else
            # the common case, data going on within the session, just notes the time. What
            # starts a session waits for the end of the loop: mounts are read first.
            ld = bed.last_data_ns
            if ld != now_ns or bed.auto_grid_ns is None:
                if ld is None or now_ns - ld > idle or bed.auto_grid_ns is None:
                    beds_new.append(k)
                else:
                    bed.last_data_ns = now_ns
            ring = r.ring
            if ring is None:
                ring = r.ring = rings.setdefault(r.key, Ring())
            latest = ring.latest_ns
            if latest is not None and last < latest - 1_000_000_000:
                ring.chunks.clear()  # the session time went back (clock restarted): a new epoch
            ring.chunks.append((last, a, b, pass_arrays, src, off))
            ring.latest_ns = last
        # Segment: R_EA = R_ES * R_AS⁻¹, per sample.
        seg = np.empty(n, dtype=SEGMENT.dtype)
        seg["t_ns"] = t_ns
        q_sa = rep(np.frombuffer(b"".join(conj), dtype=np.float64).reshape(-1, 4), sz, axis=0)
        cal_rows = None
        if calibrated:
            cal = np.zeros(len(routes), dtype=np.uint8)
            cal[calibrated] = FLAG_CALIBRATED
            cal_rows = rep(cal, sz)
        for k in staged:
            r = routes[k]
            st = r.bed.staged_conj
            if st is not None and r.key in st:
                # An auto-calibration staged for a session time: the samples from then on.
                a, b = starts[k], ends[k]
                late = t_ns[a:b] >= r.bed.staged_from_ns
                if late.any():
                    q_sa[a:b][late] = np.frombuffer(st[r.key], dtype=np.float64)
                    if cal_rows is None:
                        cal_rows = np.zeros(n, dtype=np.uint8)
                    cal_rows[a:b][late] = FLAG_CALIBRATED
        seg["quat"] = segment_quats(quat, q_sa)
        seg["flags"] = flags if cal_rows is None else flags | cal_rows
        self.outbox.append(BatchesOut(routes, ori, seg, ends))
        # Sessions: data after a pause starts a new one (per bed, once).
        if beds_new:
            first: dict[int, int] | None = None
            for bid, bed in {routes[k].bed_id: routes[k].bed for k in beds_new}.items():
                if bed.last_data_ns is None or now_ns - bed.last_data_ns > idle:
                    self._new_session(bid, bed, now_ns)
                bed.last_data_ns = now_ns
                if bed.auto_grid_ns is None:  # the first window can end auto_window_s in
                    if first is None:  # each bed's earliest sample of the pass, in one loop
                        first = {}
                        for r, t in zip(routes, t_ns[ends_a - sz].tolist(), strict=True):
                            if t < first.get(id(r.bed), t + 1):
                                first[id(r.bed)] = t
                    bed.auto_grid_ns = first[id(bed)] + int(self.settings.auto_window_s * 1e9)
        for k, at in resync:
            rings[routes[k].key].last_resync_ns = int(t_ns[starts[k] + at])
        self.samples_out += n

    def _columns_of_block(self, routes: list[Route], outs: tuple) -> tuple | None:
        """`_columns` when every result is `Fed` from one pass block (None if not): C-level
        transposes (zip, map), one gather, and VQF's outputs joined as bytes (4x cheaper than
        np.concatenate for a thousand small arrays; the same values)."""
        blocks, a_t, c_t, res, flag0, t0, t1 = zip(*outs, strict=True)
        block = blocks[0]
        if blocks.count(block) != len(blocks):
            return None
        a = np.array(a_t)
        sz = np.array(c_t) - a
        ends = np.cumsum(sz)
        t_us = block.t[np.arange(int(ends[-1])) + np.repeat(a - (ends - sz), sz)]
        q, bi, rest, mag = zip(*res, strict=True)
        flags = np.frombuffer(b"".join(rest), dtype=np.uint8) * np.uint8(FLAG_REST)
        if self.bank.mode9d:
            flags |= np.frombuffer(b"".join(mag), dtype=np.uint8) * np.uint8(FLAG_MAG_DIST)
        resync: list[tuple[int, int]] = []
        if any(flag0):
            starts = (ends - sz).tolist()
            for k, f in enumerate(flag0):
                if f:
                    flags[starts[k]] |= f
                    resync.append((k, 0))
        src = (block.acc, block.gyr, block.mag)
        return (
            sz,
            t_us,
            np.frombuffer(b"".join(q), dtype=np.float64).reshape(-1, 4),
            np.frombuffer(b"".join(bi), dtype=np.float64).reshape(-1, 3),
            flags,
            list(map(_newest_piece_issued, map(_clock_of, routes), t0, t1)),
            [src] * len(outs),
            a_t,
            resync,
        )

    def _columns(self, results: list[tuple[Route, Any]]) -> tuple:
        """Per result: sample counts; the pass's t_us (N,), quat (N, 4), bias (N, 3), flags (N,);
        per result its clock piece (None: map piece-wise), its raw readings (acc, gyr, mag)
        and their row of its first sample; (result, index of its FLAG_RESYNC sample) where
        one has it."""
        m9 = self.bank.mode9d
        t_parts: list[np.ndarray] = []
        q_parts: list[np.ndarray] = []
        b_parts: list[np.ndarray] = []
        rest_parts: list[np.ndarray] = []
        mag_parts: list[np.ndarray] = []
        sizes: list[int] = []
        pieces: list[tuple[int, int, float] | None] = []
        srcs: list[tuple] = []
        offs: list[int] = []
        resync: list[tuple[int, int]] = []
        own_flags: list[tuple[int, np.ndarray]] = []
        first_flags: list[tuple[int, int]] = []
        for k, (r, o) in enumerate(results):
            if o.__class__ is tuple:
                bl, a, b, out, f0, t0, t1 = o
                t_parts.append(bl.t[a:b])
                q_parts.append(np.frombuffer(out[0], dtype=np.float64).reshape(-1, 4))
                b_parts.append(np.frombuffer(out[1], dtype=np.float64).reshape(-1, 3))
                rest_parts.append(np.frombuffer(out[2], dtype=bool))
                if m9:
                    mag_parts.append(np.frombuffer(out[3], dtype=bool))
                sizes.append(b - a)
                srcs.append((bl.acc, bl.gyr, bl.mag))
                offs.append(a)
                if f0:
                    first_flags.append((k, f0))
                    resync.append((k, 0))
            else:
                t_parts.append(o.t_us)
                q_parts.append(o.quat)
                b_parts.append(o.bias)
                z = np.zeros(len(o), dtype=bool)
                rest_parts.append(z)
                if m9:
                    mag_parts.append(z)
                sizes.append(len(o))
                srcs.append((o.acc, o.gyr, o.mag))
                offs.append(0)
                own_flags.append((k, o.flags))
                if o.resync_at >= 0:
                    resync.append((k, o.resync_at))
                t0, t1 = int(o.t_us[0]), int(o.t_us[-1])
            pieces.append(r.clock.newest_piece_issued(t0, t1))
        flags = np.concatenate(rest_parts).view(np.uint8) * np.uint8(FLAG_REST)
        if m9:
            flags |= np.concatenate(mag_parts).view(np.uint8) * np.uint8(FLAG_MAG_DIST)
        ends = np.cumsum(sizes).tolist()
        for k, f in own_flags:
            flags[ends[k] - sizes[k] : ends[k]] = f
        for k, f in first_flags:
            flags[ends[k] - sizes[k]] |= f
        return (
            sizes,
            np.concatenate(t_parts).astype(np.int64, copy=False),
            np.concatenate(q_parts),
            np.concatenate(b_parts),
            flags,
            pieces,
            srcs,
            offs,
            resync,
        )

    def _new_session(self, bed_id: str, bed: BedState, now_ns: int) -> None:
        """Data (re)starts after a pause, or a start command: sensors may have been re-strapped,
        so the old calibration is dropped and auto-calibration re-armed."""
        bed.mounts.clear()
        bed.conj.clear()
        bed.staged_conj = bed.staged_mounts = None
        bed.auto_grid_ns = None
        bed.calibration = None
        bed.session_start_ns = now_ns
        bed.auto_armed = self.auto
        bed.auto_refusal_sent = False

    def session_command(self, bed_id: str, action: str, *, now_ns: int) -> None:
        bed = self.beds.get(bed_id)
        if bed is not None and action == "start":
            self._new_session(bed_id, bed, now_ns)

    # --- timers ----------------------------------------------------------------------------------
    def tick(self, now_ns: int) -> int:
        """Process the inboxes, flush stale reorder buffers, answer pending calibrations, try
        auto-calibration; returns how many sensors the pass had."""
        sensors = self.process(now_ns)
        stale = int(max(self.settings.reorder_window_s, self.settings.stale_flush_s) * 1e9)
        for key, outs in self.bank.flush_stale(now_ns, after_ns=stale).items():
            r = self._routes.get(key)
            if r is not None:
                self._emit_all([(r, o) for o in outs], now_ns)
        for bid, bed in self.beds.items():
            for p in list(bed.pending) if bed.pending else ():
                if self._capture_complete(bid, p) or now_ns >= p.deadline_ns:
                    bed.pending.remove(p)
                    self._finish(bid, bed, p.start_ns, p.end_ns, p.trigger, p.token, now_ns)
            if bed.staged_conj is not None:
                self._promote_staged(bid, bed)
            if bed.auto_armed and bed.last_data_ns is not None and bed.auto_grid_ns is not None:
                self._try_auto(bid, bed, now_ns)
        if now_ns >= self._next_trim_ns:
            self._next_trim_ns = now_ns + 500_000_000  # rings hold seconds: twice a second
            self._trim(now_ns)
        return sensors

    def _trim(self, now_ns: int) -> None:
        keep_s = max(self.settings.auto_window_s + self.settings.settle_s, 3.0)
        oldest_pending = {
            bid: min(p.start_ns for p in b.pending) for bid, b in self.beds.items() if b.pending
        }
        keep_ns = int(keep_s * 1e9)
        # Session time, not the wall clock: a replayed session's times lie in the past.
        newest = max(
            (r.latest_ns for r in self.rings.values() if r.latest_ns is not None), default=0
        )
        for key, ring in self.rings.items():
            if ring.latest_ns is None:
                continue
            # A sensor that stopped keeps nothing older than 2 x keep_s before the newest data:
            # no window can use it (the others' data of then is trimmed), and its chunks hold
            # whole pass arrays.
            keep = max(ring.latest_ns - keep_ns, newest - 2 * keep_ns)
            slot = self.assignment.lookup(*key)
            if slot is not None and slot.bed in oldest_pending:
                keep = min(keep, oldest_pending[slot.bed])
            ring.trim(keep)

    def _capture_complete(self, bed_id: str, p: Pending) -> bool:
        for slot in self.assignment.bed_slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None or ring.latest_ns < p.end_ns:
                return False
        return True

    def _latest_common_ns(self, bed_id: str) -> int | None:
        """The newest session time every sensor of the bed has reached (None: one never sent)."""
        latest = []
        for slot in self.assignment.bed_slots(bed_id):
            ring = self.rings.get((slot.unit, slot.sensor))
            if ring is None or ring.latest_ns is None:
                return None
            latest.append(ring.latest_ns)
        return min(latest) if latest else None

    def restore(self, calibration: Calibration, *, last_data_ns: int) -> bool:
        """Re-apply a calibration saved by a previous process of this session (state.py);
        refused unless every sensor still sits where the calibration says, with that mount."""
        bed = self.beds.get(calibration.bed)
        slots = {(s.unit, s.sensor): s for s in self.assignment.bed_slots(calibration.bed)}
        if bed is None or not calibration.ok or len(slots) != len(calibration.sensors):
            return False
        for c in calibration.sensors:
            slot = slots.get((c.unit, c.sensor))
            if slot is None or slot.segment != c.segment:
                return False
            if np.abs(np.abs(np.dot(slot.mount, c.mount_nominal)) - 1.0) > 1e-9:
                return False
        self._publish(calibration.bed, bed, calibration, None)
        bed.last_data_ns = last_data_ns  # the session goes on: its next data is no new session
        return True

    def _promote_staged(self, bed_id: str, bed: BedState) -> None:
        """A staged calibration becomes the bed's once every sensor has passed its start."""
        latest = self._latest_common_ns(bed_id)
        if latest is not None and latest >= bed.staged_from_ns:
            bed.mounts, bed.conj = bed.staged_mounts or {}, bed.staged_conj or {}
            bed.staged_conj = bed.staged_mounts = None

    def _try_auto(self, bed_id: str, bed: BedState, now_ns: int) -> None:
        """Evaluate every candidate window (on the session-time grid) the data has reached."""
        latest = self._latest_common_ns(bed_id)
        while bed.auto_armed and latest is not None and bed.auto_grid_ns <= latest:
            end = bed.auto_grid_ns
            bed.auto_grid_ns += AUTO_STEP_NS
            self._try_auto_window(bed_id, bed, end, now_ns)

    def _try_auto_window(self, bed_id: str, bed: BedState, end: int, now_ns: int) -> None:
        start = end - int(self.settings.auto_window_s * 1e9)
        settled = max(
            self.rings[(s.unit, s.sensor)].last_resync_ns for s in self.assignment.bed_slots(bed_id)
        ) + int(self.settings.settle_s * 1e9)
        if start < settled:
            return
        result = self._evaluate(bed_id, start, end, "auto", now_ns)
        if result.ok:
            bed.auto_armed = False
            self._publish(bed_id, bed, result, None, from_ns=end + int(APPLY_DELAY_S * 1e9))
        elif not bed.auto_refusal_sent and not (result.reason or "").startswith(
            ("moved", "gaps", "sensor missing")
        ):
            # A still patient but an impossible result (pose/mount): say so once.
            bed.auto_refusal_sent = True
            self._publish(bed_id, bed, result, None)

    # --- calibration ------------------------------------------------------------------------------
    def request_calibration(
        self, bed_id: str, req: CalibrateRequest, *, now_ns: int, token: Any = None
    ) -> None:
        """`kinestream calibrate`: use the newest still window if it ended within `recent_s`,
        else capture the next `duration_s`; the answer goes to the outbox with `token`."""
        bed = self.beds.get(bed_id)
        dur = int(req.duration_s * 1e9)
        refusal = None
        if bed is None:
            refusal = f"unknown bed {bed_id!r} (not in this fusion worker's assignment)"
        elif len(bed.pending) >= MAX_PENDING_CALIBRATIONS:  # a flood of requests: bounded
            refusal = f"{len(bed.pending)} calibrations of this bed are running already"
        if refusal is not None:
            msg = Calibration(site=self.site, bed=bed_id, t_ns=now_ns, ok=False, reason=refusal)
            self.outbox.append(CalibrationOut(msg, token))
            return
        end = self._latest_common_ns(bed_id)
        if end is not None and now_ns - end <= self.settings.recent_s * 1e9:
            recent = self._evaluate(bed_id, end - dur, end, "command", now_ns)
            if recent.ok:
                self._publish(bed_id, bed, recent, token)
                return
        grace = int(1e9)  # for the last samples to arrive
        deadline = now_ns + min(dur + grace, int(max(req.timeout_s - 0.5, 0.5) * 1e9))
        bed.pending.append(Pending(now_ns, now_ns + dur, deadline, "command", token))

    def _finish(
        self, bed_id: str, bed: BedState, start: int, end: int, trigger: str, token: Any, now: int
    ) -> None:
        self._publish(bed_id, bed, self._evaluate(bed_id, start, end, trigger, now), token)

    def _evaluate(self, bed_id: str, start: int, end: int, trigger: str, now: int) -> Calibration:
        slots = self.assignment.bed_slots(bed_id)
        windows: list[SensorWindow | None] = []
        for s in slots:
            ring = self.rings.get((s.unit, s.sensor))
            windows.append(
                None if ring is None else ring.window(s, start, end, self._period(s, ring))
            )
        ref = reference_segment(self.assignment.beds[bed_id])
        res = calibrate_bed(
            windows,
            [f"{s.segment} ({s.unit}/{s.sensor})" for s in slots],
            reference=ref or "",
            start_ns=start,
            end_ns=end,
            th=self.th,
        )
        return Calibration(
            site=self.site,
            bed=bed_id,
            t_ns=end,
            ok=res.ok,
            reason=res.reason,
            trigger=trigger,
            window_start_ns=start,
            window_end_ns=end,
            reference=res.reference,
            sensors=res.sensors,
        )

    def _period(self, slot: Slot, ring: Ring) -> float:
        s = self.bank.streams.get((slot.unit, slot.sensor))
        if s is not None and isinstance(s.filt, ImuFilter) and s.filt.period_s:
            return s.filt.period_s
        ts = ring.times()
        if ts:
            t = np.concatenate(ts)
            if len(t) > 2:
                return float(np.median(np.diff(t))) * 1e-9
        return 1 / 60

    def _publish(
        self,
        bed_id: str,
        bed: BedState,
        msg: Calibration,
        token: Any,
        *,
        from_ns: int | None = None,
    ) -> None:
        """Apply and announce a calibration: at once, or staged from session time `from_ns`."""
        if msg.ok:
            mounts = {
                (s.unit, s.sensor): np.array(s.sensor_to_segment, dtype=np.float64)
                for s in msg.sensors
            }
            conj = {k: _conj(m) for k, m in mounts.items()}
            if from_ns is None:
                bed.mounts, bed.conj = mounts, conj
                bed.staged_conj = bed.staged_mounts = None
            else:
                bed.staged_mounts, bed.staged_conj, bed.staged_from_ns = mounts, conj, from_ns
                # t_ns says from when segments are calibrated; window_end_ns keeps the window.
                msg = msg.model_copy(update={"t_ns": from_ns})
            bed.calibration = msg
            bed.auto_armed = False
            detail = ", ".join(f"{s.segment} {s.correction_deg:.1f}°" for s in msg.sensors)
            self._event(bed_id, "calibrated", msg.t_ns, f"{msg.trigger}: {detail}")
        else:
            self._event(bed_id, "calibration_refused", msg.t_ns, msg.reason or "")
        self.outbox.append(CalibrationOut(msg, token))

    def _event(self, bed_id: str, kind: str, t_ns: int, detail: str) -> None:
        self.outbox.append(
            EventOut(SessionEvent(site=self.site, bed=bed_id, t_ns=t_ns, kind=kind, detail=detail))
        )

    # --- output -----------------------------------------------------------------------------
    def drain(self) -> list[Out]:
        """Everything produced since the last drain, in order (`BatchesOut` expanded)."""
        out = []
        for o in self.drain_batches():
            if o.__class__ is BatchesOut:
                out += o.expand()  # type: ignore[union-attr]
            else:
                out.append(o)
        return out

    def drain_batches(self) -> list[Out | BatchesOut]:
        """`drain` for the publisher: orientation and segment outputs stay `BatchesOut`, one
        per pass (no object per output)."""
        out, self.outbox = self.outbox, []
        return out

    def health(self, now_ns: int, *, queue_dropped: int = 0) -> FusionHealth:
        c = self.bank.counters()
        return FusionHealth(
            site=self.site,
            instance=self.settings.instance,
            t_ns=now_ns,
            samples_in=self.samples_in,
            samples_out=self.samples_out,
            unassigned=self.unassigned,
            unassigned_units=sorted(self.unassigned_units),
            resyncs=c["resyncs"],
            resets=c["resets"],
            late_dropped=c["late_dropped"],
            decode_errors=self.decode_errors,
            nonfinite=self.nonfinite,
            sensors=len(self.bank.streams),
            queue_dropped=queue_dropped,
        )
