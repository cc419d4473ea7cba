"""The recorder's logic between the Zenoh edge and the files: route, sessions, channels.

`Recorder.handle(key, payload, recv_ns)` takes one Zenoh sample exactly as received; `tick()`
flushes chunks and applies idle timeouts; `close()` ends every session. No Zenoh here, so the
benchmark and the tests drive it directly.

A write error (disk full, too many open files) does not end a bed's recording: the file is cut
back to its last whole chunk and closed (`SessionWriter.abandon`), what it may not hold (the
messages since its last flush) and what arrives meanwhile wait in memory (at most
`retry_buffer_mb` over all beds; more is dropped, counted as `not_written`), and every
`retry_every_s` a new part file of the same session (`recording.format.part_id`) is tried; the
first that opens gets the waiting messages, in order. Health counts `write_errors`, the beds
`failing` right now and `not_written`.
"""

from __future__ import annotations

import json
import logging
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from operator import itemgetter
from pathlib import Path
from typing import NamedTuple

import numpy as np

from recording.format import (
    META_ASSIGNMENT,
    META_SESSION,
    META_SESSION_END,
    VIEWER_WORLD_FRAME,
    json_schema_name,
    part_id,
    session_path,
    viewer_imu_topic,
    viewer_joint_topic,
    viewer_mag_topic,
    viewer_segment_topic,
)
from runtime.rejects import Refusals
from schemas import bundles, keys
from schemas.batches import (
    DEVICE_EULER,
    DEVICE_QUAT,
    HEADER_SIZE,
    IMU,
    JOINT,
    KINDS,
    ORIENTATION,
    SEGMENT,
    BatchKind,
    decode,
    header,
)
from schemas.config import ClinicConfig
from schemas.errors import BatchDecodeError, MessageDecodeError
from schemas.joints import split_joint_id
from schemas.messages import (
    HEALTH_MESSAGES,
    Analytics,
    Calibration,
    FusionHealth,
    IngestHealth,
    KinematicsHealth,
    Message,
    RecorderHealth,
    SessionCommand,
    SessionEvent,
    SessionSummary,
    UnitStatus,
    from_bytes,
)
from services.recorder import viewer_channels as vc
from services.recorder.bed_health import BedShare
from services.recorder.sessions import (
    ALL_ACTIVE,
    BedRouter,
    Close,
    Open,
    SessionManager,
    new_session_id,
)
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriteError, SessionWriter

log = logging.getLogger("kinestream.recorder")
_I64 = struct.Struct("<q")
_ITEM_SIZE = itemgetter(1)  # of a fast-path value (time offset, record size, held batches)
_T_MAX = 1 << 63  # MCAP times are unsigned 64-bit; ours are int64 ns
# The topic each stream of a bundle is recorded under, per stage (schemas.keys.data), from the
# stream's (kind, owner, name).
_TOPICS: dict[str, Callable[[str, BatchKind, str, str], str]] = {
    "raw": lambda site, kind, owner, name: keys.raw_stream_topic(site, kind.name, owner, name),
    "orientation": lambda site, _, owner, name: keys.unit_orientation(site, owner, name),
    "segment": lambda site, _, owner, name: keys.bed_segment(site, owner, name),
    "joint": lambda site, _, owner, name: keys.bed_joint(site, owner, name),
}
_MAX_ERRORS = 100  # error texts kept (the count goes on)
_HELD_BLOCK = 65_536  # samples held per session before the batches are written anyway
_VIEWER_BLOCK = 4096  # samples pending before the viewer channels are derived anyway

_UNIT_BATCHES = {"imu": IMU, "quat": DEVICE_QUAT, "euler": DEVICE_EULER, "orientation": ORIENTATION}
_BED_BATCHES = {"segment": SEGMENT, "joint": JOINT}
_BED_JSON: dict[str, type[Message]] = {
    "calibration": Calibration,
    "analytics": Analytics,
    "event": SessionEvent,
    "summary": SessionSummary,
    "command": SessionCommand,
}


def _sensors_of(config: ClinicConfig | None) -> dict[str, tuple[tuple[str, int], ...]] | None:
    """bed -> its (unit, sensor) pairs in the configuration's order (None: no configuration)."""
    if config is None:
        return None
    return {b.id: tuple((a.unit, a.sensor) for a in b.sensors) for b in config.beds}


def software_version() -> str:
    try:
        return importlib_metadata.version("kinestream")
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


@dataclass
class Route:
    """What to do with one key (computed once per key)."""

    beds: tuple[str, ...]
    what: str  # "batch", "json", "command", "summary", "skip"
    kind: BatchKind | None = None
    model: type[Message] | None = None
    time_field: str = "t_ns"
    viewer: str = ""  # "imu", "segment", "joint" or ""
    frame_id: str = ""  # unit/sensor, for the Imu viewer channel
    name: str = ""  # segment or joint id
    names: tuple[str, ...] = ()  # joint motion columns
    # Batches: the byte offset of `time_field` in one packed record, and the record size.
    time_offset: int = field(init=False, default=0)
    itemsize: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if self.kind is not None:
            self.time_offset = self.kind.dtype.fields[self.time_field][1]  # type: ignore[index]
            self.itemsize = self.kind.dtype.itemsize


def classify(key: str, beds: tuple[str, ...]) -> Route:
    try:
        p = keys.parse(key)
    except ValueError:
        return Route((), "skip")
    scope, leaf = p["scope"], p.get("leaf", "")
    if scope == "unit":
        if "sensor" in p and leaf in _UNIT_BATCHES:
            kind = _UNIT_BATCHES[leaf]
            tf = "t_ns" if kind is ORIENTATION else "t_host_ns"
            viewer = "imu" if kind is IMU else ""
            return Route(
                beds,
                "batch",
                kind,
                time_field=tf,
                viewer=viewer,
                frame_id=f"{p['unit']}/{p['sensor']}",
            )
        if leaf == "status":
            return Route(beds, "json", model=UnitStatus)
        return Route((), "skip")
    if scope == "bed":
        if leaf in _BED_BATCHES and "name" in p:
            kind = _BED_BATCHES[leaf]
            if kind is JOINT:
                try:
                    side, joint = split_joint_id(p["name"])
                except ValueError:
                    return Route(beds, "batch", kind, name=p["name"])
                return Route(
                    beds,
                    "batch",
                    kind,
                    viewer="joint",
                    name=p["name"],
                    # JointState positions are radians: the names drop the `_deg` suffix.
                    names=tuple(c.removesuffix("_deg") for c in joint.columns(side)),
                )
            return Route(beds, "batch", kind, viewer="segment", name=p["name"])
        model = _BED_JSON.get(leaf)
        if model is SessionCommand:
            return Route(beds, "command", model=model)
        if model is SessionSummary:
            return Route(beds, "summary", model=model)
        if model is not None:
            return Route(beds, "json", model=model)
        return Route((), "skip")
    if scope == "health":
        return Route(beds, "json", model=HEALTH_MESSAGES.get(p.get("service", "")))
    return Route((), "skip")


@dataclass
class TopicStats:
    samples: int = 0
    messages: int = 0
    first_ns: int = 0
    last_ns: int = 0


@dataclass
class Counters:
    """Monotonic counters heard during a session (name -> first and last value): their growth.
    A counter that went down restarted (its process did): what it counted since is added."""

    first: dict[str, int] = field(default_factory=dict)
    last: dict[str, int] = field(default_factory=dict)
    carried: dict[str, int] = field(default_factory=dict)

    def note(self, name: str, value: int) -> None:
        if name not in self.first:
            if len(self.first) >= 256:  # names come from health reports: bounded
                return
            self.first[name] = value
        elif value < self.last[name]:  # a restart
            self.carried[name] = self.deltas().get(name, 0)
            self.first[name] = 0
        self.last[name] = value

    def deltas(self) -> dict[str, int]:
        return {k: self.last[k] - self.first[k] + self.carried.get(k, 0) for k in self.last}


@dataclass(slots=True)
class ViewerBlock:
    """Samples of one topic waiting for their viewer messages (derived in one numpy pass)."""

    route: Route
    parts: list[bytes] = field(default_factory=list)  # packed records
    counts: list[int] = field(default_factory=list)  # samples per received batch
    recv: list[int] = field(default_factory=list)  # receive time per received batch, ns


class Kept(NamedTuple):
    """One stream's samples kept for its viewer channels (at most `viewer_rate_hz`)."""

    session: Session
    key: str  # the stream's topic
    route: Route
    samples: np.ndarray
    recv: np.ndarray  # receive time per sample, ns


@dataclass(slots=True, eq=False)
class HeldBatch:
    """Samples of one topic of one session waiting to be written as one batch message (and,
    for a topic with viewer channels, handed to its ViewerBlock then: the same bytes). One per
    session and topic for the session's life, emptied by each `_flush_held`."""

    session: Session
    route: Route
    stats: TopicStats  # brought up to date at each flush (it counts what was held)
    key: str = ""  # the topic
    log_time: int = 0  # ns, of the first sample held
    publish_time: int = 0  # ns, receive time of the first part held
    last_ns: int | None = None  # ns, of the last sample held (None: none held)
    parts: list[bytes] = field(default_factory=list)  # records (batch payloads less headers)
    n: int = 0
    recv: list[int] | None = None  # receive time per part, ns (viewer topics only)

    def hold(self, records: bytes, n: int, t0: int, t1: int, recv_ns: int) -> None:
        """`n` more samples (packed `records`), times t0..t1 ns, received at `recv_ns`."""
        if not self.parts:
            self.log_time, self.publish_time = t0, recv_ns
        self.parts.append(records)
        self.n += n
        if n:
            self.last_ns = t1
        if self.recv is not None:
            self.recv.append(recv_ns)


@dataclass(slots=True)
class Unwritten:
    """One lossless message not yet safe in a file: a batch (`kind`) or JSON (`model`, None
    for one that did not validate)."""

    key: str
    kind: BatchKind | None
    model: type[Message] | None
    log_time: int
    publish_time: int
    data: bytes


@dataclass
class Session:
    """One open bed session: its writer and what the summary needs."""

    bed: str
    session_id: str
    writer: SessionWriter | None  # None: no writable file right now (retried)
    patient: str
    start_ns: int
    viewer: bool
    imu_decimation: int
    topics: dict[str, TopicStats] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)
    layout: vc.SegmentLayout = field(default_factory=vc.SegmentLayout)
    imu_seen: dict[str, int] = field(default_factory=dict)
    analytics: dict[str, Analytics] = field(default_factory=dict)
    calibration: Calibration | None = None
    lost: Counters = field(default_factory=lambda: Counters())  # unit/sensor -> seq gaps
    summary_seen: bool = False
    trigger: str = ""  # what opened the session: "data" or "command"
    pending: dict[str, ViewerBlock] = field(default_factory=dict)  # topic -> viewer input
    pending_n: int = 0
    held: dict[str, HeldBatch] = field(default_factory=dict)  # lossless batches, per topic
    held_n: int = 0
    touched: int = 0  # the recorder's message count when data of this session last came
    viewer_flushed_s: float = 0.0  # monotonic s of the last viewer flush
    viewer_next: dict[str, int] = field(default_factory=dict)  # topic -> next t_ns bucket
    dropped: int = 0  # messages not written because the file failed
    files: list[Path] = field(default_factory=list)  # the session's parts so far
    unflushed: list[Unwritten] = field(default_factory=list)  # written since the last flush
    backlog: list[Unwritten] = field(default_factory=list)  # waiting for a writable file
    backlog_bytes: int = 0
    retry_at: float = 0.0  # monotonic s of the next attempt at a file
    failing_since: float | None = None  # monotonic s; None while the file is fine
    write_errors: int = 0
    closing: bool = False
    drops: Counters = field(default_factory=lambda: Counters())  # services' drop counters
    queue_dropped_at_open: int = 0  # the recorder's queue_dropped when the session opened

    @property
    def ok(self) -> bool:
        return self.writer is not None and not self.writer.failed


class Recorder:
    """Routes samples to bed sessions and writes them; one instance per recorder process."""

    def __init__(
        self,
        settings: RecorderSettings,
        *,
        config: ClinicConfig | None = None,
        mono: Callable[[], float] = time.monotonic,
        wall_ns: Callable[[], int] = time.time_ns,
        open_writer: Callable[[Path], SessionWriter] | None = None,
    ) -> None:
        """open_writer(path): a session file's writer, raising SessionWriteError if the file
        cannot be made (default: `SessionWriter` with the settings, on the `mono` clock)."""
        self.settings = settings
        self.site = settings.site
        self.config = config
        self._sensors_of = _sensors_of(config)
        self.router = BedRouter(
            site=self.site, config=config, beds=settings.beds, owns=settings.owns
        )
        self.manager = SessionManager(
            idle_timeout_s=settings.idle_timeout_s, summary_grace_s=settings.summary_grace_s
        )
        self.sessions: dict[str, Session] = {}
        self._routes: keys.RouteCache[str, Route] = keys.RouteCache(self._classify)
        # a bundle's stream (stage, owner, name, kind) -> its topic and route
        self._streams: keys.RouteCache[tuple, tuple[str, Route] | None] = keys.RouteCache(
            self._stream_route
        )
        # A bundle's stream -> its route's time offset and record size, and the open sessions'
        # HeldBatch of its topic (every bed it routes to has a session; none: a stream no bed
        # claims): the hot path. Emptied when sessions or routes change (`_forget_streams`).
        self._held: dict[tuple, tuple[int, int, tuple[HeldBatch, ...]]] = {}
        # The same per stage, by the stream's identity as a bundle spells it (its header less
        # the count: kind code, lengths, owner, name), validated when it was cached: a bundle
        # whose streams all have one is recorded without decoding a name (`_bundle_fast`).
        self._fast: dict[str, dict[bytes, tuple[int, int, tuple[HeldBatch, ...]]]] = {}
        self._schemas: dict[type[Message], bytes] = {}
        self._mono = mono
        self._wall_ns = wall_ns
        self._open_writer = open_writer or (
            lambda path: SessionWriter(
                path,
                compression=settings.compression,
                zstd_level=settings.zstd_level,
                chunk_period_s=settings.chunk_period_s,
                fsync=settings.fsync,
                clock=mono,
            )
        )
        self.version = software_version()
        # Publishes the recorder's own session events and summaries (set by the Zenoh edge,
        # which must not deliver them back to this process).
        self.publish: Callable[[str, bytes], None] | None = None
        # What a session's end announces, published once its file (or, at `close`, every
        # file) has its footer: a publication that blocks must not leave files torn.
        self._outbox: list[tuple[str, bytes]] | None = None
        self._trigger_ns: int | None = None
        # counters (also for the logs at exit)
        self.received = 0
        self.unrouted = 0
        self.decode_errors = 0
        self.viewer_shed = 0  # samples left off the viewer channels (rate, or load)
        self.shed_viewer = False  # set by the edge while it is behind
        self.queue_dropped = 0  # the edge's count of messages its full queue refused
        self.bad_times = 0  # batches whose sample times no recording can hold (logged at receipt)
        self.refused_sessions = 0  # sessions not opened: max_sessions open already
        # reason -> messages (or streams) refused, for health's `rejected`; logged at most once
        # per reason per 10 s (a flood from the bus must not fill the log). See `refuse`.
        self.refusals = Refusals(log, clock=mono)
        self.write_errors = 0  # write errors (each one, retries included)
        self.not_written = 0  # messages lost to write errors (memory bound, or session end)
        self.held_bytes = 0  # bytes waiting in memory for a writable file, all beds
        self._held_max = int(settings.retry_buffer_mb * 1e6)
        rate = settings.viewer_rate_hz
        self._viewer_period_ns = int(1e9 / rate) if rate else 0
        self.errors: list[str] = []
        self._lost_index: tuple[IngestHealth | None, dict] = (None, {})
        self.closed_files: list[tuple[Path, int, str]] = []  # path, messages, reason
        self.failed_files: list[Path] = []  # files that hit a write error (partial content)

    @property
    def rejected(self) -> Counter[str]:
        return self.refusals.counts

    def refuse(self, reason: str, n: int = 1, *, example: str = "") -> None:
        """Count input refused (not recorded) for `reason`: `bundle` (a bundle that does not
        decode), `batch` (a batch that does not), `kind` (a stream of a kind its topic does
        not carry), `model` (JSON that fails its model: never written, see recording.format),
        `time` (a batch whose sample times no recording can hold: recorded at receive time),
        `session` (a session not opened: max_sessions); the edge adds `error` (a handler
        that raised)."""
        self.refusals.refuse(reason, n, example=example)

    # --- configuration -------------------------------------------------------------------------
    def set_config(self, config: ClinicConfig | None) -> None:
        """A new sensor assignment (run time): new keys route by it; open sessions continue."""
        self.config = config
        self._sensors_of = _sensors_of(config)
        self.router.set_config(config)
        self._routes.clear()
        self._streams.clear()
        self._forget_streams()

    def _forget_streams(self) -> None:
        """Empty the hot path's caches (sessions or routes changed)."""
        self._held.clear()
        self._fast.clear()

    def _classify(self, key: str) -> Route:
        return classify(key, self.router.beds_for(key))

    def handle_bundle(self, stage: str, payload: bytes, recv_ns: int) -> None:
        """One bundle of `keys.data(site, stage, ...)`: each stream is recorded as one batch on
        its own topic (`keys.raw_stream_topic`, `unit_orientation`, `bed_segment`,
        `bed_joint`), exactly as if it had come alone. The common path does per stream only
        dictionary lookups and byte joins: arrays are built per topic when written."""
        self.received += 1
        fast = self._fast.get(stage)
        if fast is not None and self._bundle_fast(fast, payload, recv_ns):
            return
        if stage not in _TOPICS:
            self.unrouted += 1
            return
        try:
            streams = list(bundles.iter_raw(payload))
        except BatchDecodeError as err:
            self.decode_errors += 1
            self.refuse("bundle", example=f"{stage}: {err}")
            return
        cached, unpack, stamp = self._held, _I64.unpack_from, self.received
        touched: list[str] = []  # the beds of the open sessions fed
        seen: set[str] = set()  # beds whose session state the slow path updated
        for st in streams:
            kind, owner, name, records, n = st  # n >= 1 in a bundle
            sid = (stage, owner, name, kind.code)  # the code: cheaper to hash
            hit = cached.get(sid)
            if hit is None:  # the first of this stream, or no session for one of its beds
                self._stream_slow(sid, st, recv_ns, seen)
                continue
            off, size, hs = hit
            if not hs:  # no bed claims it
                self.unrouted += 1
                continue
            t0 = unpack(records, off)[0]
            t1 = unpack(records, (n - 1) * size + off)[0] if n > 1 else t0
            self._hold_stream(hs, records, n, t0, t1, recv_ns, stamp, touched)
        if touched:  # open sessions: on_data would only note the time (no actions)
            self.manager.note_data([b for b in touched if b not in seen], self._mono())
        # The streams cached now, for the next bundles' hot path: by their bytes. (After the
        # loop: opening a session empties the caches.)
        fast = self._fast.setdefault(stage, {})
        for kind, owner, name, _, _ in streams:
            hit = cached.get((stage, owner, name, kind.code))
            if hit is not None:
                if len(fast) >= keys.MAX_ROUTES:  # bounded, as _held
                    fast.clear()
                fast[bundles.stream_head(kind, owner, name)] = hit

    def _bundle_fast(self, fast: dict, payload: bytes, recv_ns: int) -> bool:
        """`handle_bundle`'s common case: a bundle whose every stream is in `fast` (by its
        identity bytes; `bundles.known_streams`: checked whole first); the same samples
        held, the same counts. False (nothing done): not that case, the general path
        decides (a fault, a new stream)."""
        walked = bundles.known_streams(payload, fast, _ITEM_SIZE)
        if walked is None:
            return False
        raw, found = walked
        unpack, stamp = _I64.unpack_from, self.received
        touched: list[str] = []  # the beds of the open sessions fed
        for (toff, itemsize, hs), b, end, n in found:  # handle_bundle's loop, the same
            if not hs:  # no bed claims it
                self.unrouted += 1
                continue
            t0 = unpack(raw, b + toff)[0]
            t1 = unpack(raw, b + (n - 1) * itemsize + toff)[0] if n > 1 else t0
            self._hold_stream(hs, raw[b:end], n, t0, t1, recv_ns, stamp, touched)
        if touched:
            self.manager.note_data(touched, self._mono())
        return True

    def _hold_stream(
        self, hs: list, records: bytes, n: int, t0: int, t1: int, recv_ns: int, stamp: int,
        touched: list[str],
    ) -> None:  # fmt: skip
        """One stream's `n` records (times t0..t1 ns) held for every bed recording it (`hs`:
        `_hold_batch` and `HeldBatch.hold` inline, for the bundle paths); the beds fed first in
        this bundle (`stamp`) appended to `touched`."""
        if t0 < 0 or t1 < 0:  # not a time MCAP can hold (from another publisher)
            self.bad_times += 1
            self.refuse("time", example=f"on {hs[0].key}: t_ns {t0}..{t1}")
            t0 = t1 = recv_ns
        for h in hs:
            s = h.session
            if s.touched != stamp:
                s.touched = stamp
                touched.append(s.bed)
            if not h.parts:
                h.log_time, h.publish_time = t0, recv_ns
            h.parts.append(records)
            h.n += n
            h.last_ns = t1
            if h.recv is not None:
                h.recv.append(recv_ns)
            s.held_n += n
            if s.held_n >= _HELD_BLOCK:
                self._flush_held(s)

    def _stream_slow(self, sid: tuple, st, recv_ns: int, seen: set[str]) -> None:
        """One stream of a bundle by the general path; caches its HeldBatch objects for the
        next ones when every bed it routes to has a session."""
        stage = sid[0]
        hit = self._streams.get(sid)
        if hit is None:
            self.decode_errors += 1  # a stream of a kind its topic does not carry
            self.refuse(
                "kind",
                example=f"{stage} {st.owner}/{st.name} ({getattr(st.kind, 'name', st.kind)})",
            )
            return
        key, r = hit
        if not r.beds:
            self.unrouted += 1
            if len(self._held) >= keys.MAX_ROUTES:
                self._forget_streams()
            self._held[sid] = (0, st.kind.dtype.itemsize, ())  # counted, never held
            return
        self._batch_of(key, r, st.records, st.n, recv_ns, seen)
        hs = []
        for bed in r.beds:
            s = self.sessions.get(bed)
            h = s.held.get(key) if s is not None else None
            if h is None:
                return
            hs.append(h)
        if len(self._held) >= keys.MAX_ROUTES:  # bounded: stream names come from the network
            self._forget_streams()
        self._held[sid] = (r.time_offset, r.itemsize, tuple(hs))

    def _stream_route(self, stream: tuple) -> tuple[str, Route] | None:
        stage, owner, name, code = stream
        kind = KINDS[code]
        try:
            key = _TOPICS[stage](self.site, kind, owner, name)
        except ValueError:
            return None
        r = self._routes.get(key)
        if r.beds and (r.what != "batch" or r.kind is not kind):
            return None
        return key, r

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """One Zenoh sample: key, payload bytes exactly as received, receive time (ns)."""
        self.received += 1
        r = self._routes.get(key)
        if not r.beds:
            self.unrouted += 1
            return
        if r.what == "batch":
            self._batch(key, r, payload, recv_ns)
        elif r.what == "skip":
            return
        else:
            self._json(key, r, payload, recv_ns)

    def _batch(self, key: str, r: Route, payload: bytes, recv_ns: int) -> None:
        try:
            _, arr = decode(payload, expect=r.kind)
        except BatchDecodeError as err:
            self.decode_errors += 1
            self.refuse("batch", example=f"on {key}: {err}")
            return
        self._batch_of(key, r, payload[HEADER_SIZE:], len(arr), recv_ns, set())

    def _batch_of(
        self, key: str, r: Route, records: bytes, n: int, recv_ns: int, seen: set[str]
    ) -> None:
        """`n` samples of `r.kind` as their packed `records`; `seen`: the beds whose session
        state this message already updated. (handle_bundle inlines the common case.)"""
        if n:
            off = r.time_offset
            t0 = _I64.unpack_from(records, off)[0]
            t1 = _I64.unpack_from(records, (n - 1) * r.itemsize + off)[0] if n > 1 else t0
            if t0 < 0 or t1 < 0:  # not a time MCAP can hold (from another publisher)
                self.bad_times += 1
                self.refuse("time", example=f"on {key}: t_ns {t0}..{t1}")
                t0 = t1 = recv_ns
        else:
            t0 = t1 = recv_ns
        for bed in r.beds:
            if bed not in seen:
                seen.add(bed)
                actions = self.manager.on_data(bed, self._mono())
                if actions:
                    self._trigger_ns = t0  # the session starts at its first sample
                    for action in actions:
                        self._apply(action)
                    self._trigger_ns = None
            s = self.sessions.get(bed)
            if s is None:
                continue
            # Held and written as one message per topic per chunk (`chunk_period_s`): a batch
            # per stream and pass would be one MCAP message per sample at clinic scale.
            h = s.held.get(key)
            if h is None:
                h = self._new_held(s, key, r, t0)
            h.hold(records, n, t0, t1, recv_ns)
            s.held_n += n
            if s.held_n >= _HELD_BLOCK:
                self._flush_held(s)

    def _json(self, key: str, r: Route, payload: bytes, recv_ns: int) -> None:
        msg: Message | None = None
        if r.model is not None:
            try:
                msg = from_bytes(r.model, payload)
            except MessageDecodeError as err:
                # Not recorded: anyone on the bus could otherwise write arbitrary bytes into a
                # patient's file (and on the model's channel, which readers parse).
                self.decode_errors += 1
                self.refuse("model", example=f"on {key}: {str(err).splitlines()[0]}")
                return
        t = getattr(msg, "t_ns", None) or getattr(msg, "t_host_ns", None)
        log_time = int(t) if isinstance(t, int) and 0 < t < _T_MAX else recv_ns
        share = None
        if r.beds == (ALL_ACTIVE,):
            beds = tuple(self.manager.active_beds())
            if isinstance(msg, IngestHealth | KinematicsHealth | RecorderHealth):
                # Each bed's file: the report less other beds' entries (bed_health.py).
                share = BedShare(msg, payload, sensors=self._sensors_of)
        else:
            beds = r.beds
        now = self._mono()
        for bed in beds:
            if r.what == "command" and isinstance(msg, SessionCommand):
                for action in self.manager.on_command(bed, msg, now):
                    self._apply(action)
            s = self.sessions.get(bed)
            if s is not None:
                data = payload if share is None else share.payload(bed)
                self._write_json(
                    s, key, r.model if msg is not None else None, data, log_time, recv_ns
                )
                self._note(s, msg)  # the whole report: its counters, as published
            # A summary for this very session (its id was announced by our start event)
            # closes it; any other summary is only recorded.
            if (
                r.what == "summary" and isinstance(msg, SessionSummary)
                and s is not None and msg.session_id == s.session_id
            ):  # fmt: skip
                s.summary_seen = True
                for action in self.manager.on_summary(bed, now):
                    self._apply(action)

    def _note(self, s: Session, msg: Message | None) -> None:
        """Keep what the recorder's own summary needs."""
        if isinstance(msg, Analytics):
            s.analytics[msg.joint] = msg
        elif isinstance(msg, Calibration):
            if msg.ok or s.calibration is None or not s.calibration.ok:
                s.calibration = msg
        elif isinstance(msg, IngestHealth) and self._sensors_of is not None:
            lost = self._lost_of(msg)
            for unit, sensor in self._sensors_of.get(s.bed, ()):
                n = lost.get((unit, sensor))
                if n is not None:
                    s.lost.note(f"{unit}/{sensor}", n)
            if msg.rx_dropped >= 0:
                s.drops.note(f"host_dropped_datagrams/ingest-{msg.instance}", msg.rx_dropped)
        if isinstance(msg, FusionHealth | KinematicsHealth):
            service = "fusion" if isinstance(msg, FusionHealth) else "kinematics"
            s.drops.note(f"queue_dropped/{service}-{msg.instance}", msg.queue_dropped)

    def _lost_of(self, msg: IngestHealth) -> dict[tuple[str, int], int]:
        """(unit, sensor) -> lost of one health report, indexed once for all the beds it feeds
        (a report lists every sensor of the site; each bed reads its own)."""
        if self._lost_index[0] is not msg:
            self._lost_index = (msg, {(c.unit, c.sensor): c.lost for c in msg.sensors})
        return self._lost_index[1]

    def _bed_sensors(self, bed: str) -> list:
        try:
            return list(self.config.bed(bed).sensors) if self.config is not None else []
        except KeyError:
            return []

    # --- writing -------------------------------------------------------------------------------
    def _new_held(self, s: Session, key: str, r: Route, t0: int) -> HeldBatch:
        st = s.topics.get(key)
        if st is None:
            st = s.topics[key] = TopicStats(first_ns=t0)
        h = s.held[key] = HeldBatch(session=s, route=r, stats=st, key=key)
        if s.viewer and r.viewer:
            h.recv = []
        return h

    def _flush_held(self, s: Session) -> None:
        """Write every held batch, one message per topic (into memory while the file fails);
        the viewer topics' samples go on to their ViewerBlock (derived at `_flush_viewer`)."""
        s.held_n = 0
        out = []
        for key, h in s.held.items():
            if not h.parts:
                continue
            kind, n, parts = h.route.kind, h.n, h.parts
            records = b"".join(parts)
            out.append(Unwritten(key, kind, None, h.log_time, h.publish_time,
                                 header(kind, n) + records))  # fmt: skip
            st = h.stats
            st.messages += len(parts)
            st.samples += n
            if h.last_ns is not None:
                st.last_ns = h.last_ns
            h.parts, h.n, h.last_ns = [], 0, None
            if h.recv is not None:
                recv, h.recv = h.recv, []
                if not n:
                    continue
                if self.shed_viewer or not s.ok:  # no file: the derived data gives way
                    self.viewer_shed += n
                    continue
                q = s.pending.get(key)
                if q is None:
                    q = s.pending[key] = ViewerBlock(h.route)
                q.parts.append(records)
                size = kind.dtype.itemsize  # type: ignore[union-attr]
                q.counts += [len(p) // size for p in parts]
                q.recv += recv
                s.pending_n += n
        self._put_many(s, out)
        if s.pending_n >= _VIEWER_BLOCK:
            self._flush_viewer(s)

    def _put(self, s: Session, u: Unwritten) -> None:
        """One lossless message into the session's file, or into memory while it has none."""
        self._put_many(s, [u])

    def _put_many(self, s: Session, us: list[Unwritten]) -> None:
        """Lossless messages, in order, into the session's file (one append), or into memory
        while it has none."""
        if not us:
            return
        if not s.ok:
            for u in us:
                self._hold(s, u)
            return
        w = s.writer
        channels = s.channels
        try:
            recs = []
            for u in us:
                cid = channels.get(u.key)
                if cid is None:
                    if u.kind is not None:
                        cid = w.batch_channel(u.key, u.kind)
                    elif u.model is None:
                        cid = w.json_channel(u.key, None, None)
                    else:
                        cid = w.json_channel(
                            u.key, json_schema_name(u.model), self._schema(u.model)
                        )
                    channels[u.key] = cid
                recs.append((u.key, cid, u.log_time, u.publish_time, u.data))
            w.write_records(recs)
        except SessionWriteError as err:
            self._failed(s, err, pending=us)
            return
        s.unflushed += us  # until the chunk holding them has reached the file

    def _hold(self, s: Session, u: Unwritten) -> None:
        if s.closing or self.held_bytes + len(u.data) > self._held_max:  # bounded: counted
            s.dropped += 1
            self.not_written += 1
            return
        s.backlog.append(u)
        s.backlog_bytes += len(u.data)
        self.held_bytes += len(u.data)

    def _flush_all(self, s: Session, *, viewer: bool = True) -> None:
        """Everything held of a session into its file (before a chunk closes, or the file);
        the viewer channels too unless `viewer` is False."""
        self._flush_held(s)
        if viewer:
            self._flush_viewer(s)

    def _flush_viewer(self, s: Session) -> None:
        self._flush_viewers([s])

    def _flush_viewers(self, sessions: list[Session]) -> None:
        """Derive and write the viewer channels of what `sessions` hold for them: each kind
        (Imu and MagneticField, JointState, FrameTransform) for every session in one numpy
        pass (a pass costs mostly per call), then each session's messages in its order."""
        work: list[tuple[Session, str, ViewerBlock]] = []
        order: list[tuple[Session, list[str]]] = []  # each session's topics, as they were held
        for s in sessions:
            if s.pending and s.ok:
                work += [(s, key, q) for key, q in s.pending.items()]
                keys_ = [k for k, q in s.pending.items() if q.route.viewer != "segment"]
                keys_ += [k for k, q in s.pending.items() if q.route.viewer == "segment"]
                order.append((s, keys_))
            elif not s.ok:  # no file: the derived data gives way
                self.viewer_shed += s.pending_n
            s.pending, s.pending_n = {}, 0
        if not work:
            return
        kinds: dict[str, list[tuple[Session, str, ViewerBlock]]] = {}
        for item in work:
            kinds.setdefault(item[2].route.viewer, []).append(item)
        # (session, key) -> that topic's viewer messages: (topic, maker, log times, publish
        # times, payloads) each
        out: dict[tuple[int, str], list[tuple]] = {}
        for viewer, items in kinds.items():
            kept = self._viewer_rows(items)
            if not kept:
                continue
            if viewer == "imu":
                self._viewer_imu(kept, out)
            elif viewer == "joint":
                self._viewer_joints(kept, out)
            else:
                self._viewer_segments(kept, out)
        for s, topics in order:  # the segments' FrameTransforms after the other channels
            msgs = [m for key in topics for m in out.get((id(s), key), ())]
            if not msgs or not s.ok:
                continue
            try:
                recs = [(tp, self._channel(s, tp, make), lt, pt, p) for tp, make, lt, pt, p in msgs]
                s.writer.write_channels(recs)
            except SessionWriteError as err:
                self._failed(s, err)

    def _viewer_rows(self, items: list[tuple[Session, str, ViewerBlock]]) -> list[Kept]:
        """The samples of `items` (one viewer kind) as one array, at most `viewer_rate_hz` per
        stream: the streams left any."""
        dtype = items[0][2].route.kind.dtype  # type: ignore[union-attr]
        arr = np.frombuffer(b"".join(p for _, _, q in items for p in q.parts), dtype=dtype)
        recv = np.repeat(
            np.fromiter((r for _, _, q in items for r in q.recv), dtype=np.int64),
            [c for _, _, q in items for c in q.counts],
        )
        counts = [sum(q.counts) for _, _, q in items]
        period = self._viewer_period_ns
        if period:  # derived data first to go: at most viewer_rate_hz per channel
            field = "t_host_ns" if items[0][2].route.viewer == "imu" else "t_ns"
            keep, newest = vc.rate_masks(
                arr[field], counts, period_ns=period,
                last_buckets=[s.viewer_next.get(key, -1) for s, key, _ in items],
            )  # fmt: skip
            for (s, key, _), b in zip(items, newest, strict=True):
                s.viewer_next[key] = b
            if not keep.all():
                self.viewer_shed += int((~keep).sum())
                arr, recv = arr[keep], recv[keep]
                counts = np.add.reduceat(keep, np.cumsum(counts) - counts).tolist()
        ends = np.cumsum(counts).tolist()
        return [
            Kept(s, key, q.route, arr[e - n : e], recv[e - n : e])
            for (s, key, q), n, e in zip(items, counts, ends, strict=True)
            if n
        ]

    @staticmethod
    def _concat(kept: list[Kept], field: str) -> np.ndarray:
        parts = [k.samples[field] for k in kept]
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def _viewer_imu(self, kept: list[Kept], out: dict) -> None:
        """Imu and MagneticField messages per raw sample kept (one in `imu_viewer_decimation`
        of each stream, counted across calls)."""
        picked: list[Kept] = []
        for s, key, r, arr, recv in kept:
            seen = s.imu_seen.get(r.frame_id, 0)
            s.imu_seen[r.frame_id] = seen + len(arr)
            if s.imu_decimation > 1:
                keep = vc.decimate_mask(len(arr), start=seen, every=s.imu_decimation)
                arr, recv = arr[keep], recv[keep]
            if len(arr):
                picked.append(Kept(s, key, r, arr, recv))
        if not picked:
            return
        t = self._concat(picked, "t_host_ns")
        frames, counts = [p.route.frame_id for p in picked], [len(p.samples) for p in picked]
        imu = vc.imu_cdr_streams(t_ns=t, acc=self._concat(picked, "acc"),
                                 gyr=self._concat(picked, "gyr"), frame_ids=frames,
                                 counts=counts)  # fmt: skip
        mag = vc.magnetic_field_cdr_streams(t_ns=t, mag_ut=self._concat(picked, "mag"),
                                            frame_ids=frames, counts=counts)  # fmt: skip
        for (s, key, r, arr, recv), i_rows, m_rows in zip(picked, imu, mag, strict=True):
            unit, _, sensor = r.frame_id.partition("/")
            t_i, w = arr["t_host_ns"], s.writer
            topic, mtopic = viewer_imu_topic(unit, sensor), viewer_mag_topic(unit, sensor)
            out[(id(s), key)] = [
                (topic, lambda w=w, tp=topic: w.ros2_channel(tp, vc.IMU), t_i, recv, i_rows),
                (mtopic, lambda w=w, tp=mtopic: w.ros2_channel(tp, vc.MAGNETIC_FIELD), t_i,
                 recv, m_rows),
            ]  # fmt: skip

    def _viewer_joints(self, kept: list[Kept], out: dict) -> None:
        """A JointState per joint sample kept (radians)."""
        rows = vc.joint_state_cdr_streams(
            t_ns=self._concat(kept, "t_ns"), angles=self._concat(kept, "angles"),
            names=[k.route.names for k in kept], counts=[len(k.samples) for k in kept],
        )  # fmt: skip
        for (s, key, r, arr, recv), payloads in zip(kept, rows, strict=True):
            topic, w = viewer_joint_topic(r.name), s.writer
            make = lambda w=w, tp=topic: w.ros2_channel(tp, vc.JOINT_STATE)  # noqa: E731
            out[(id(s), key)] = [(topic, make, arr["t_ns"], recv, payloads)]

    def _viewer_segments(self, kept: list[Kept], out: dict) -> None:
        """A FrameTransform per segment sample kept, placed by each session's layout."""
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

        by_session: dict[int, list[Kept]] = {}
        for k in kept:
            by_session.setdefault(id(k.session), []).append(k)
        placed: dict[tuple[int, str], np.ndarray] = {}
        for ks in by_session.values():  # the chain of each session's segments together
            s = ks[0].session
            got = s.layout.origins(
                {k.route.name: (k.samples["t_ns"], k.samples["quat"]) for k in ks}
            )
            placed |= {(id(s), k.route.name): got[k.route.name] for k in ks}
        origins = [placed[(id(k.session), k.route.name)] for k in kept]
        rows = vc.frame_transforms_streams(
            t_ns=self._concat(kept, "t_ns"), quat_wxyz=self._concat(kept, "quat"),
            translation_m=np.concatenate(origins) if len(origins) > 1 else origins[0],
            parent=VIEWER_WORLD_FRAME, children=[k.route.name for k in kept],
            counts=[len(k.samples) for k in kept],
        )  # fmt: skip
        for (s, key, r, arr, recv), payloads in zip(kept, rows, strict=True):
            topic, w = viewer_segment_topic(r.name), s.writer
            make = lambda w=w, tp=topic: w.protobuf_channel(tp, FrameTransform)  # noqa: E731
            out[(id(s), key)] = [(topic, make, arr["t_ns"], recv, payloads)]

    def _channel(self, s: Session, topic: str, make: Callable[[], int]) -> int:
        cid = s.channels.get(topic)
        if cid is None:
            cid = s.channels[topic] = make()
        return cid

    def _schema(self, model: type[Message]) -> bytes:
        """The model's JSON Schema as the channels record it (encoded once per model: every
        session registers it)."""
        sch = self._schemas.get(model)
        if sch is None:
            sch = self._schemas[model] = json.dumps(model.model_json_schema()).encode()
        return sch

    def _write_json(
        self,
        s: Session,
        key: str,
        model: type[Message] | None,
        payload: bytes,
        log_time: int,
        recv_ns: int,
    ) -> None:
        st = s.topics.get(key)
        if st is None:
            st = s.topics[key] = TopicStats(first_ns=log_time)
        st.messages += 1
        st.last_ns = log_time
        self._put(s, Unwritten(key, None, model, log_time, recv_ns, payload))

    def _failed(
        self, s: Session, err: SessionWriteError, pending: list[Unwritten] | tuple = ()
    ) -> None:
        """A write error: the file keeps what it had flushed, everything after waits in memory
        for the session's next part (`_reopen`, every `retry_every_s`)."""
        self.write_errors += 1
        s.write_errors += 1
        now = self._mono()
        w, s.writer = s.writer, None
        if w is not None:
            try:
                w.abandon()
            except Exception:  # the file is cut and closed at best effort; never stop here
                log.exception("bed %s: could not close %s after a write error", s.bed, w.path)
        redo, s.unflushed = [*s.unflushed, *pending], []
        for u in redo:  # may not be in the file: kept, in order, before what comes next
            self._hold(s, u)
        s.retry_at = now + self.settings.retry_every_s
        if s.failing_since is None:
            s.failing_since = now
            msg = (
                f"bed {s.bed}: {err}; held in memory and retried every "
                f"{self.settings.retry_every_s:g} s, other beds keep recording"
            )
            if len(self.errors) < _MAX_ERRORS:
                self.errors.append(msg)
            log.error("%s", msg)
        elif s.write_errors <= 10 or s.write_errors % 100 == 0:
            log.warning("bed %s: still cannot write (%d errors): %s", s.bed, s.write_errors, err)

    def _reopen(self, s: Session) -> None:
        """Try the session's next file: its first (`<session-id>.mcap`) or, after a write
        error, the next part (`<session-id>-pN.mcap`); it gets what waits in memory."""
        st = self.settings
        s.retry_at = self._mono() + st.retry_every_s
        part = len(s.files) + 1
        fid = s.session_id if part == 1 else part_id(s.session_id, part)
        path = session_path(st.data_dir, site=self.site, bed=s.bed, session_id=fid)
        while part > 1 and path.exists():  # a name taken (an earlier run's): the next one
            part += 1
            fid = part_id(s.session_id, part)
            path = session_path(st.data_dir, site=self.site, bed=s.bed, session_id=fid)
        try:
            w = self._open_writer(path)
        except SessionWriteError as err:
            self._failed(s, err)
            return
        s.files.append(path)
        s.writer, s.channels, s.unflushed = w, {}, []
        meta = self._session_meta(s, trigger=s.trigger)
        if part > 1:
            meta |= {"session_id": fid, "part": str(part), "part_of": s.session_id}
        try:
            w.metadata(META_SESSION, meta)
            w.metadata(META_ASSIGNMENT, self._assignment_meta(s.bed))
            w.flush()
        except SessionWriteError as err:
            self._failed(s, err)
            return
        backlog, s.backlog = s.backlog, []
        self.held_bytes -= s.backlog_bytes
        s.backlog_bytes = 0
        for u in backlog:
            self._put(s, u)
        if s.ok and backlog:
            try:
                w.flush()
                s.unflushed.clear()
            except SessionWriteError as err:
                self._failed(s, err)
        if s.ok and s.failing_since is not None:
            log.warning(
                "bed %s: recording again into %s after %.1f s (%d write errors; %d messages "
                "from memory)", s.bed, path, self._mono() - s.failing_since, s.write_errors,
                len(backlog),
            )  # fmt: skip
            s.failing_since = None

    @property
    def failing(self) -> list[str]:
        """The beds whose session has no writable file right now (retried)."""
        return [b for b, s in self.sessions.items() if not s.ok]

    # --- sessions ------------------------------------------------------------------------------
    def _apply(self, action: Open | Close) -> None:
        if isinstance(action, Open):
            self._open(action)
        else:
            self._close(action)

    def _patient(self, bed: str) -> str:
        try:
            return self.config.bed(bed).patient if self.config is not None else ""
        except KeyError:
            return ""

    def _open(self, a: Open) -> None:
        st = self.settings
        path = session_path(st.data_dir, site=self.site, bed=a.bed, session_id=a.session_id)
        if path.exists():  # a start naming a recorded session (or forged): never lose that file
            sid = new_session_id()
            log.warning("bed %s: session %s is recorded already; recording as %s",
                        a.bed, a.session_id, sid)  # fmt: skip
            a = Open(a.bed, sid, a.trigger)
            path = session_path(st.data_dir, site=self.site, bed=a.bed, session_id=sid)
        if len(self.sessions) >= st.max_sessions:  # bounded: one open file per session
            self.refused_sessions += 1
            self.refuse("session", example=f"bed {a.bed}: {len(self.sessions)} sessions open "
                        "already (max_sessions)")  # fmt: skip
            return
        start_ns = self._wall_ns()
        if self._trigger_ns is not None:
            start_ns = min(start_ns, self._trigger_ns)
        s = Session(
            bed=a.bed,
            session_id=a.session_id,
            writer=None,
            patient=self._patient(a.bed),
            start_ns=start_ns,
            viewer=st.viewer_channels,
            imu_decimation=st.imu_viewer_decimation,
            trigger=a.trigger,
            queue_dropped_at_open=self.queue_dropped,
        )
        self.sessions[a.bed] = s
        self._forget_streams()  # the streams of this bed: to this session from now on
        self._reopen(s)  # no file (yet): what arrives waits in memory, retried
        self._announce_event(s, "start", start_ns, f"trigger={a.trigger}")
        log.info("bed %s: session %s started (%s) -> %s", a.bed, a.session_id, a.trigger, path)

    def _announce_event(self, s: Session, kind: str, t_ns: int, detail: str) -> None:
        ev = SessionEvent(
            site=self.site, bed=s.bed, t_ns=t_ns, kind=kind, session_id=s.session_id, detail=detail
        )
        self._announce(s, keys.bed_event(self.site, s.bed), ev)

    def _announce(self, s: Session, key: str, msg: Message) -> None:
        """Write one of the recorder's own messages into the session and publish it (once the
        files being closed are whole)."""
        payload = msg.to_bytes()
        t = getattr(msg, "t_ns", 0) or getattr(msg, "t_end_ns", 0) or self._wall_ns()
        self._write_json(s, key, type(msg), payload, t, self._wall_ns())
        if self._outbox is not None:
            self._outbox.append((key, payload))
        else:
            self._send([(key, payload)])

    def _send(self, messages: list[tuple[str, bytes]]) -> None:
        for key, payload in messages:
            if self.publish is None:
                return
            try:
                self.publish(key, payload)
            except Exception as err:  # publishing is a courtesy; the file is what counts
                log.warning("could not publish %s: %s", key, err)

    def _session_meta(self, s: Session, *, trigger: str) -> dict:
        return {
            "site": self.site,
            "bed": s.bed,
            "patient": s.patient,
            "session_id": s.session_id,
            "software_version": self.version,
            "start_ns": str(s.start_ns),
            "trigger": trigger,
        }

    def _assignment_meta(self, bed: str) -> dict:
        sensors = [a.model_dump(mode="json") for a in self._bed_sensors(bed)]
        bed_json = ""
        if self.config is not None:
            try:
                bed_json = self.config.bed(bed).model_dump_json()
            except KeyError:
                bed_json = ""
        return {
            "bed": bed_json,
            "sensors": json.dumps(sensors),
            "config": str(self.settings.config or ""),
        }

    def _rates(self, s: Session) -> dict[str, float]:
        out = {}
        for topic, st in s.topics.items():
            if st.samples > 1 and st.last_ns > st.first_ns:
                r = self._routes.get(topic)
                if r.what == "batch":
                    out[topic] = round((st.samples - 1) / ((st.last_ns - st.first_ns) * 1e-9), 3)
        return out

    def _loss(self, s: Session) -> dict[str, int]:
        """Counted losses during the session: sensors' lost records (seq gaps), the host's and
        the services' drops, the recorder's own (queue full, file failed). Zero ones left out."""
        out = {f"lost_records/{k}": n for k, n in s.lost.deltas().items()}
        out |= s.drops.deltas()
        out["queue_dropped/recorder"] = self.queue_dropped - s.queue_dropped_at_open
        out["not_written/recorder"] = s.dropped
        return {k: v for k, v in sorted(out.items()) if v > 0}

    def _summary(self, s: Session, end_ns: int) -> SessionSummary:
        firsts = [st.first_ns for st in s.topics.values() if st.first_ns]
        lasts = [st.last_ns for st in s.topics.values() if st.last_ns]
        samples = {
            t: (st.samples if self._routes.get(t).what == "batch" else st.messages)
            for t, st in s.topics.items()
        }
        return SessionSummary(
            site=self.site,
            bed=s.bed,
            patient=s.patient or "unknown",
            session_id=s.session_id,
            t_start_ns=min(firsts) if firsts else s.start_ns,
            t_end_ns=max(lasts) if lasts else end_ns,
            samples=samples,
            loss=s.lost.deltas(),
            analytics=list(s.analytics.values()),
            calibration=s.calibration,
        )

    def _close(self, a: Close) -> None:
        if self._outbox is not None:  # `close`: it publishes once every file is closed
            self._close_file(a)
            return
        self._outbox = []
        try:
            self._close_file(a)
        finally:
            out, self._outbox = self._outbox, None
            self._send(out)

    def _close_file(self, a: Close) -> None:
        s = self.sessions.pop(a.bed, None)
        if s is None:
            return
        self._forget_streams()  # no more data into this session
        end_ns = self._wall_ns()
        self._flush_all(s)
        self._announce_event(s, "stop", end_ns, f"reason={a.reason}")
        if not s.summary_seen:
            self._announce(s, keys.bed_summary(self.site, s.bed), self._summary(s, end_ns))
        for _ in range(2):  # a last attempt at a file for what waits, or a failed close
            if not s.ok:
                self._reopen(s)
            if s.ok and self._finish(s, end_ns, a.reason):
                break
        s.closing = True
        if s.backlog:  # no file could take it: lost, counted
            s.dropped += len(s.backlog)
            self.not_written += len(s.backlog)
            self.held_bytes -= s.backlog_bytes
            s.backlog, s.backlog_bytes = [], 0
        *before, last = s.files or [None]
        self.failed_files += [p for p in before if p is not None]
        if s.writer is None or not s.writer.closed or s.writer.failed:
            if last is not None:
                self.failed_files.append(last)
            log.error("bed %s: session %s ended without a writable file; %d messages lost",
                      s.bed, s.session_id, s.dropped)  # fmt: skip
            return
        w = s.writer
        n = sum(w.messages.values())
        self.closed_files.append((w.path, n, a.reason))
        log.info(
            "bed %s: session %s closed (%s), %d messages -> %s",
            s.bed,
            s.session_id,
            a.reason,
            n,
            w.path,
        )

    def _finish(self, s: Session, end_ns: int, reason: str) -> bool:
        """The session-end metadata and the footer into the session's file; False on a write
        error (what it held waits in memory again)."""
        w = s.writer
        source = "kinematics" if s.summary_seen else "recorder"
        try:
            w.metadata(
                META_SESSION_END,
                {
                    "sample_rates": json.dumps(self._rates(s)),
                    "end_ns": str(end_ns),
                    "reason": reason,
                    "summary_source": source,
                    "samples": json.dumps({t: st.samples for t, st in s.topics.items()}),
                    "dropped": str(s.dropped),
                    "parts": json.dumps([p.name for p in s.files]),
                    "write_errors": str(s.write_errors),
                    # Raw data the site lost while this session was open (any bed: the host's
                    # socket and the services' queues are shared), and by this bed's sensors.
                    "loss": json.dumps(self._loss(s)),
                },
            )
            w.close()
        except SessionWriteError as err:
            self._failed(s, err)
            return False
        s.unflushed.clear()
        return True

    # --- time ----------------------------------------------------------------------------------
    def tick(self) -> None:
        """Flush chunks older than the chunk period; end idle and stopped sessions."""
        now = self._mono()
        sessions, viewers = list(self.sessions.values()), []
        for s in sessions:
            if s.ok and s.writer.due:  # what is held goes into the chunk about to close
                # The viewer channels (derived, a fixed cost per call) less often, and for
                # every session due at once.
                if now - s.viewer_flushed_s >= self.settings.viewer_period_s:
                    s.viewer_flushed_s = now
                    viewers.append(s)
                self._flush_held(s)
        self._flush_viewers(viewers)
        for s in sessions:
            if s.ok:
                try:
                    if s.writer.maybe_flush():
                        s.unflushed.clear()  # in the file now: no longer needed in memory
                except SessionWriteError as err:
                    self._failed(s, err)
            elif now >= s.retry_at:
                self._flush_held(s)  # into the (bounded) backlog: memory counted, in order
                self._reopen(s)
        for action in self.manager.tick(self._mono()):
            self._apply(action)

    def close(self, reason: str = "shutdown") -> None:
        """End every session: every file closed first, then their stop events and summaries
        published."""
        ok = [s for s in self.sessions.values() if s.ok]
        for s in ok:  # what every session holds first, the viewer channels in one go
            self._flush_held(s)
        self._flush_viewers(ok)
        self._outbox = []
        try:
            for action in self.manager.close_all(reason):
                self._apply(action)
        finally:
            out, self._outbox = self._outbox, None
            self._send(out)
