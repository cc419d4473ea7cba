"""The kinematics service's logic without Zenoh: (key, payload) in, (key, payload) out.

`Engine` routes segment batches to one `BedKinematics` per bed of this worker, and on `tick`
decides samples that waited too long, schedules live analytics, reports health and closes
idle sessions; the derived work (the functional calibrators' digests and estimates, the live
analytics) waits for `derive`, piece by piece. When a calibration arrives (fusion's
static one, or a functional estimate accepted or withdrawn here) each joint's calibration
quality figure is computed; a joint whose grade becomes "poor" is said at once, before the
exercise is recorded: a warning in the log and a `SessionEvent(kind="calibration_poor")`.
The edge (`service.py`) only subscribes, calls these methods and puts what they return.
"""

from __future__ import annotations

import itertools
import logging
import time
import zlib
from collections import Counter, OrderedDict
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from schemas import bundles, keys
from schemas.batches import FLAG_CALIBRATED, JOINT, SEGMENT, T_HOST_NS_MAX, concat
from schemas.bundles import BundleWriter, known_streams, stream_head
from schemas.errors import KinestreamError
from schemas.joints import SEGMENTS
from schemas.messages import (
    Calibration,
    KinematicsHealth,
    SessionCommand,
    SessionEvent,
    from_bytes,
)
from services.kinematics.functional import FunctionalParams
from services.kinematics.pipeline import BedKinematics, Params, joint_batches
from services.kinematics.settings import KinematicsSettings

log = logging.getLogger("kinestream.kinematics")

Out = list[tuple[str, bytes]]
KNOWN_SEGMENTS = frozenset(SEGMENTS)  # a stream of any other name is refused (counted)

# A bed's timeline (see `Engine._in_time`): a sample further than this from the bed's newest
# accepted one (ahead: plus the time that passed since, by the service's monotonic clock) is
# refused ("time"): one forged far-future sample must not make every real sample "older" (the
# aligner would drop them all). Bounded by the bed's own data, not by the wall clock (an NTP
# step must not refuse real samples).
AHEAD_NS = 10_000_000_000
BEHIND_NS = 10_000_000_000
# ... unless nothing else was accepted for the bed for this long (the service's monotonic
# clock) while samples off its timeline kept coming: a real step of fusion's clock; the bed
# takes the new timeline (a step back starts its kinematics over, the static calibration kept).
REANCHOR_NS = 2_000_000_000
MAX_KNOWN_STREAMS = 100_000  # stream identities remembered (they come from the network)
_SEGMENT_SIZE = SEGMENT.dtype.itemsize


def _segment_size(_stream: object) -> int:
    return _SEGMENT_SIZE


class SegmentPart(NamedTuple):
    """One segment stream of a bundle for this worker: its (bed, segment), its packed
    `SEGMENT` records and their count."""

    stream: tuple[str, str]
    records: bytes
    n: int


class _Timeline:
    __slots__ = ("at_ns", "newest_ns", "off_since_ns")

    def __init__(self, newest_ns: int, at_ns: int) -> None:
        self.newest_ns = newest_ns
        self.at_ns = at_ns  # the service's clock when a sample last moved `newest_ns` on
        self.off_since_ns: int | None = None  # first refusal since the last accepted sample


class Engine:
    """All beds of one kinematics process. `settings` the service settings; `wall_ns` the
    wall clock, only for the health report's timestamp (every `now_ns` given to the methods
    is the service's monotonic clock: an NTP step must not end a session or time samples
    out)."""

    def __init__(
        self, settings: KinematicsSettings, *, wall_ns: Callable[[], int] = time.time_ns
    ) -> None:
        self.settings = settings
        self.site = settings.site
        self.wall_ns = wall_ns
        self.params = Params(
            stale_ms=settings.stale_ms,
            tolerance_ms=settings.tolerance_ms,
            max_wait_ms=settings.max_wait_ms,
            functional=settings.functional,
            functional_params=FunctionalParams(),
        )
        # Least recently fed first: at `max_beds` the longest idle bed makes room (counted).
        self.beds: OrderedDict[str, BedKinematics] = OrderedDict()
        self.decode_errors = 0
        self.invalid = 0
        self.queue_dropped = 0  # the edge's count of input it could not queue
        self.analytics_shed = 0
        self.beds_evicted = 0
        self.rejected: Counter[str] = Counter()  # reason -> input refused (see `refuse`)
        self._gone: Counter[str] = Counter()  # the counters of evicted beds
        self._open: set[str] = set()  # beds with data since their last summary
        self._dirty: set[str] = set()  # beds with samples since the last live analytics
        self._pushed: dict[str, BedKinematics] = {}  # beds fed since the last `process`
        self._waiting: dict[str, BedKinematics] = {}  # beds with samples left to decide
        self._computed: dict[str, BedKinematics] = {}  # beds computed since the last tick
        self._next = {"health": 0}
        # bed -> when its next live analytics are due (absent: at once). Each bed on its own
        # phase of the period (`_phase`), so that 250 beds that started together
        # are not 250 snapshots in one tick (a pause of the joint angles) every period.
        self._due: dict[str, int] = {}
        self._phased: set[str] = set()  # beds whose schedule took their phase
        self._start_ns: int | None = None  # the first tick: a new bed's analytics are due at
        # a period boundary from there (at once at the first tick), as when they were global
        self._queued: Out = []  # outputs of input handlers, sent with the next tick
        # Derived work waiting, first in first out (`derive`): ("digest", bed, joint) a
        # calibrator's queued samples, ("estimate", bed, joint) its estimate after a completed
        # repetition, ("analytics", bed, "") a bed's live analytics.
        self._jobs: dict[tuple[str, str, str], None] = {}
        # bed -> whether this worker computes it (bed ids come from the network: bounded)
        self._mine: keys.RouteCache[str, bool] = keys.RouteCache(self.accepts)
        self._timelines: dict[str, _Timeline] = {}  # bed -> its newest accepted sample time
        self._round_newest: dict[str, int] = {}  # bed -> its newest before this round
        self._joint_key = keys.data(self.site, "joint", settings.instance)
        self.round_streams = 0  # (bed, segment) streams of the latest round (the loop's gather)
        # A segment stream's header identity (kind code, lengths, bed, segment; as
        # `bundles.stream_head`) seen and checked before -> its (bed, segment) if this worker
        # computes the bed, None if another does: a bundle of known streams is walked with one
        # lookup per stream (`_known_parts`).
        self._known: dict[bytes, tuple[str, str] | None] = {}
        self._joint_heads: dict[tuple[str, str], bytes] = {}  # (bed, joint) -> its stream head

    def accepts(self, bed: str) -> bool:
        s = self.settings
        if s.beds and bed not in s.beds:
            return False
        return s.owns(bed)

    def refuse(self, reason: str, n: int = 1) -> None:
        """Count input refused for `reason` (health's `rejected`): a bundle that does not
        decode (`bundle`), a stream of another kind (`kind`) or an unknown segment
        (`segment`), samples that are no rotation (`invalid`), samples off the bed's timeline
        or outside [0, T_HOST_NS_MAX) (`time`, see `_in_time`), a key outside the grammar
        (`key`), a control message that does not parse (`calibration`, `command`), a
        handler that failed on its input (`error`, the edge)."""
        self.rejected[reason] += n

    def _bed(self, bed: str, now_ns: int) -> BedKinematics:
        b = self.beds.get(bed)
        if b is None:
            if len(self.beds) >= self.settings.max_beds:
                self._evict(next(iter(self.beds)))
            b = self.beds[bed] = BedKinematics(site=self.site, bed=bed, params=self.params)
            b.last_data_ns = now_ns
        return b

    def _evict(self, bed: str) -> None:
        """Forget a bed (the table is full and it was fed longest ago): ids come from the
        network, so a flood of made-up beds must not grow the tables without bound."""
        b = self.beds.pop(bed)
        self._gone.update(
            segments_in=b.segments_in, angles_out=b.angles_out, stale_skipped=b.stale_skipped
        )
        for table in (self._pushed, self._waiting):
            table.pop(bed, None)
        self._open.discard(bed)
        self._dirty.discard(bed)
        self._due.pop(bed, None)
        self._phased.discard(bed)
        self._timelines.pop(bed, None)
        self.beds_evicted += 1
        # Once at warning level (a flood would fill the log), then at debug.
        level = logging.WARNING if self.beds_evicted == 1 else logging.DEBUG
        log.log(level, "bed %s forgotten: the bed table is full (max_beds; counted)", bed)

    # --- inputs ----------------------------------------------------------------------------
    def on_segments(self, payload: bytes, *, now_ns: int) -> None:
        """A fusion bundle of segment streams (`keys.data(site, "segment", ...)`), queued until
        `process`. A bad bundle is counted and dropped whole; other beds' streams skipped,
        streams of another kind or an unknown segment counted and skipped."""
        self.on_segment_bundles([payload], now_ns=now_ns)

    def on_segment_bundles(self, payloads: list[bytes], *, now_ns: int) -> None:
        """Several bundles in arrival order (a backlog), as `on_segments` one after the other
        would take them, but each bed's segment handed over once: the streams of one
        (bed, segment) are joined first, so the cost per stream is a few dictionary steps."""
        mine: list[SegmentPart] = []
        for payload in payloads:
            mine += self._streams(payload)
        if not mine:
            return
        self._round_newest.clear()  # each bed's timeline as this round found it (`_in_time`)
        # One array for the streams of this worker: its columns and one validity check, then
        # each (bed, segment)'s samples.
        x = concat(SEGMENT, [s.records for s in mine])
        t, q, f = x["t_ns"], x["quat"], x["flags"]
        n2 = np.einsum("ij,ij->i", q, q)  # NaN for NaN or infinity: compares False below
        ok = rotation = (n2 > 0.81) & (n2 < 1.21)
        t_ok = (t >= 0) & (t < T_HOST_NS_MAX)  # int64 differences of these cannot overflow
        if not t_ok.all():
            self.refuse("time", int((rotation & ~t_ok).sum()))
            ok = rotation & t_ok
        clean = bool(ok.all())
        spans: dict[tuple[str, str], list[tuple[int, int]]] = {}
        lo = 0
        for s in mine:
            spans.setdefault(s.stream, []).append((lo, lo + s.n))
            lo += s.n
        self.round_streams = len(spans)
        for (bed, segment), parts in spans.items():  # heading `auto`: the disturbance flags
            b = self.beds.get(bed)
            if b is not None and b.heading_mode == "auto":
                for a, e in parts:
                    b.mag.push(segment, t[a:e], f[a:e])
        lens = [s.n for s in mine]
        if clean and min(lens) > 0:
            self._push_clean(spans, lens, t, q, f, now_ns)
            return
        flags = f.tolist()
        for (bed, segment), parts in spans.items():
            cals = [bool(flags[a] & flags[b - 1] & FLAG_CALIBRATED) for a, b in parts]
            if clean and len(parts) > 1 and len(set(cals)) == 1:
                ts = np.concatenate([t[a:b] for a, b in parts])
                qs = np.concatenate([q[a:b] for a, b in parts])
                self._push_timed(bed, segment, ts, qs, cals[0], now_ns)
                continue
            for (a, b), cal in zip(parts, cals, strict=True):
                ts, qs = t[a:b], q[a:b]
                if not clean:
                    keep = ok[a:b]
                    if not keep.all():
                        # Fusion publishes unit quaternions; anything else (from anyone else
                        # on the bus) is no rotation and would poison the alignment and the
                        # functional calibration.
                        bad = int((~rotation[a:b]).sum())
                        if bad:
                            self.invalid += bad
                            self.refuse("invalid", bad)
                        ts, qs = ts[keep], qs[keep]
                        if len(ts):
                            kept = f[a:b][keep]
                            cal = bool(int(kept[0]) & int(kept[-1]) & FLAG_CALIBRATED)
                if len(ts):
                    self._push_timed(bed, segment, ts, qs, cal, now_ns)

    def _push_clean(
        self,
        spans: dict[tuple[str, str], list[tuple[int, int]]],
        lens: list[int],
        t: np.ndarray,
        q: np.ndarray,
        f: np.ndarray,
        now_ns: int,
    ) -> None:
        """`on_segment_bundles` of a round whose samples are all valid and streams non-empty
        (the usual case): each (bed, segment)'s samples pushed once, with its time bounds and
        FLAG_CALIBRATED from a few numpy calls for the whole round. The streams of a
        (bed, segment) in several bundles (a gathered round, a backlog) are made contiguous
        by one gather of the round's rows (stable: arrival order within each), not joined one
        by one; a (bed, segment) whose batches differ in FLAG_CALIBRATED (a calibration
        applies between batches) is pushed batch by batch."""
        parts = [p for ps in spans.values() for p in ps]  # (row lo, row hi), by (bed, segment)
        n_groups = len(spans)
        if len(parts) > n_groups:  # rows of each (bed, segment) brought together
            starts = np.fromiter((a for a, _ in parts), np.int64, len(parts))
            n = np.fromiter((b - a for a, b in parts), np.int64, len(parts))
            lo = np.zeros(len(parts), np.int64)
            np.cumsum(n[:-1], out=lo[1:])
            rows = np.repeat(starts - lo, n) + np.arange(len(t))
            t, q, f = t[rows], q[rows], f[rows]
            first = np.cumsum([0, *[len(ps) for ps in spans.values()][:-1]])
        else:
            lo = np.cumsum([0, *lens[:-1]])
            first = None
        ends = np.empty_like(lo)
        ends[:-1], ends[-1] = lo[1:], len(t)
        cal = f[lo] & f[ends - 1] & FLAG_CALIBRATED  # per batch
        if first is None:
            g_lo, g_cal, mixed = lo, cal, None
        else:
            g_lo, g_cal = lo[first], np.minimum.reduceat(cal, first)
            mixed = (g_cal != np.maximum.reduceat(cal, first)).tolist()
        g_hi = np.empty_like(g_lo)
        g_hi[:-1], g_hi[-1] = g_lo[1:], len(t)
        rounds = zip(
            spans, g_lo.tolist(), g_hi.tolist(), g_cal.astype(bool).tolist(),
            np.minimum.reduceat(t, g_lo).tolist(), np.maximum.reduceat(t, g_lo).tolist(),
            strict=True,
        )  # fmt: skip
        push = self._push_timed
        for k, ((bed, segment), a, b, c, t_lo, t_hi) in enumerate(rounds):
            if mixed is None or not mixed[k]:
                push(bed, segment, t[a:b], q[a:b], c, now_ns, (t_lo, t_hi))
                continue
            at = int(first[k])  # type: ignore[index]
            for i in range(at, at + len(spans[bed, segment])):
                a, b = int(lo[i]), int(ends[i])
                bounds = (int(t[a:b].min()), int(t[a:b].max()))
                push(bed, segment, t[a:b], q[a:b], bool(cal[i]), now_ns, bounds)

    def _streams(self, payload: bytes) -> list[SegmentPart]:
        """This worker's segment streams of a bundle; refusals counted."""
        known = self._known_parts(payload) if self._known else None
        if known is not None:
            return known
        try:
            raws = list(bundles.iter_raw(payload))
        except KinestreamError as err:
            self.decode_errors += 1
            self.refuse("bundle")
            log.debug("bad segment bundle: %s", err)
            return []
        mine: list[SegmentPart] = []
        for s in raws:
            if s.kind is not SEGMENT:
                self.decode_errors += 1
                self.refuse("kind")
                continue
            if s.name not in KNOWN_SEGMENTS:
                self.refuse("segment")
                continue
            stream = (s.owner, s.name) if self._mine.get(s.owner) else None
            if len(self._known) >= MAX_KNOWN_STREAMS:
                self._known.clear()
            self._known[stream_head(SEGMENT, s.owner, s.name)] = stream
            if stream is not None:
                mine.append(SegmentPart(stream, s.records, s.n))
        return mine

    def _known_parts(self, payload: bytes) -> list[SegmentPart] | None:
        """`_streams` of a bundle whose every stream identity is known (`_known`: checked and
        routed before; `bundles.known_streams`). None, having counted nothing, for anything
        else (`_streams` then decodes it in full)."""
        walked = known_streams(payload, self._known, _segment_size)
        if walked is None:
            return None
        raw, streams = walked
        new = tuple.__new__
        return [
            new(SegmentPart, (stream, raw[b:end], n))
            for stream, b, end, n in streams
            if stream is not None
        ]

    def _push_timed(
        self,
        bed: str,
        segment: str,
        t: np.ndarray,
        q: np.ndarray,
        cal: bool,
        now_ns: int,
        bounds: tuple[int, int] | None = None,
    ) -> None:
        """`_push` of the samples on the bed's timeline (the others counted, "time");
        `bounds` the samples' (min, max) time if known."""
        keep = self._in_time(bed, t, now_ns, bounds)
        if keep is not None:
            t, q = t[keep], q[keep]
            if not len(t):
                return
        self._push(bed, segment, t, q, cal, now_ns)

    def _in_time(
        self, bed: str, t: np.ndarray, now_ns: int, bounds: tuple[int, int] | None = None
    ) -> np.ndarray | None:
        """The bed's timeline check of samples `t` (N > 0, arrival order): None if all are on
        it (the usual case), else the mask of those that are; the others are counted ("time").
        On it: within BEHIND_NS before and AHEAD_NS after (plus the time passed since the
        bed's newest came, by the service's clock) the bed's newest sample before this round
        (its first sample sets it) or, in a longer backlog, the newest accepted before it in
        this stream: a backlog of any length follows its own samples, each segment of the
        round from where the bed was, while a jump is refused. After REANCHOR_NS with samples
        off the timeline and none on it, the bed re-anchors."""
        tl = self._timelines.get(bed)
        if tl is None:
            tl = self._timelines[bed] = _Timeline(int(t[0]), now_ns)
        ahead_ns = AHEAD_NS + max(0, now_ns - tl.at_ns)
        base = self._round_newest.setdefault(bed, tl.newest_ns)
        t_lo, hi = bounds if bounds is not None else (int(t.min()), int(t.max()))
        # The usual case, two reductions: all within the bounds of where the bed was. Else
        # (a backlog longer than the bounds, or a jump) each sample's reference as if all
        # before it were accepted: one pass of numpy.
        if (t_lo >= base - BEHIND_NS and hi <= base + ahead_ns) or bool(
            (
                (t >= (ref := np.maximum.accumulate(np.concatenate(([base], t[:-1])))) - BEHIND_NS)
                & (t <= ref + ahead_ns)
            ).all()
        ):
            tl.off_since_ns = None
            if hi > tl.newest_ns:
                tl.newest_ns, tl.at_ns = hi, now_ns
            return None
        # A jump: only the samples accepted move the reference (rare, so one at a time).
        keep = np.zeros(len(t), dtype=bool)
        newest = base
        for i, ti in enumerate(t.tolist()):
            if newest - BEHIND_NS <= ti <= newest + ahead_ns:
                keep[i] = True
                newest = max(newest, ti)
        if keep.any():
            tl.off_since_ns = None
            if newest > tl.newest_ns:
                tl.newest_ns, tl.at_ns = newest, now_ns
            self.refuse("time", int((~keep).sum()))
            return keep
        if tl.off_since_ns is None:
            tl.off_since_ns = now_ns
        if now_ns - tl.off_since_ns < REANCHOR_NS:
            self.refuse("time", len(t))
            return keep
        # Only samples off the timeline for REANCHOR_NS: fusion's clock stepped.
        back = hi < tl.newest_ns
        log.warning(
            "bed %s: segment times stepped by %+.1f s; re-anchored",
            bed,
            (hi - tl.newest_ns) / 1e9,
        )
        self._timelines[bed] = _Timeline(hi, now_ns)
        self._round_newest[bed] = hi
        old = self.beds.get(bed)
        if back and old is not None:
            # The aligner holds the old (later) times: every new sample would be "late".
            self.beds.pop(bed)
            self._gone.update(
                segments_in=old.segments_in,
                angles_out=old.angles_out,
                stale_skipped=old.stale_skipped,
            )
            for table in (self._pushed, self._waiting, self._computed):
                table.pop(bed, None)
            b = self._bed(bed, now_ns)
            if old.static is not None:
                b.on_calibration(old.static)
        return None

    def _push(
        self, bed: str, segment: str, t: np.ndarray, q: np.ndarray, cal: bool, now_ns: int
    ) -> None:
        b = self.beds.get(bed) or self._bed(bed, now_ns)
        self.beds.move_to_end(bed)
        self._open.add(bed)
        self._dirty.add(bed)
        self._pushed[bed] = b
        b.push_columns(segment, t, q, calibrated=cal, now_ns=now_ns)

    def process(self, *, now_ns: int) -> Out:
        """Joint-angle batches of everything pushed since the last call: only the beds fed
        since then (samples left waiting are decided by `tick`), all joints of a kind at once
        (`pipeline.joint_batches`); one bundle."""
        beds, self._pushed = self._pushed, {}
        return self._decide(beds, now_ns=now_ns)

    def flush(self, *, now_ns: int) -> Out:
        """`process`, and every sample still waiting decided now (the service stopping: a
        distal sample that waits for a newer proximal one would otherwise be lost)."""
        return self._decide(self._take_open(), now_ns=now_ns, flush=True)

    def _take_open(self) -> dict[str, BedKinematics]:
        """The beds fed since the last round and those with samples left to decide."""
        beds, self._pushed = {**self._waiting, **self._pushed}, {}
        return beds

    def _decide(self, beds: dict[str, BedKinematics], *, now_ns: int, flush: bool = False) -> Out:
        pulled = []
        self._computed.update(beds)
        for bed, b in beds.items():
            pulled += b.pull(now_ns=now_ns, flush=flush)
            if b.waiting:
                self._waiting[bed] = b
            else:
                self._waiting.pop(bed, None)
        if not pulled:
            return []
        # One bundle of every joint stream, joined at once (`bundles.join_streams`: the same
        # bytes as a `BundleWriter.add` of each). The calibrators' digests wait (`derive`).
        digests: list = []
        done = joint_batches(pulled, digests=digests)
        for b, js in digests:
            self._jobs["digest", b.bed, js.jid] = None
        heads = self._joint_heads
        if len(heads) >= MAX_KNOWN_STREAMS:
            heads.clear()
        ids = [(b.bed, js.jid) for b, js, _ in done]
        for i in ids:
            if i not in heads:
                heads[i] = stream_head(JOINT, *i)
        ends = list(itertools.accumulate(len(x) for *_, x in done))
        records = b"".join([x for *_, x in done])  # (JOINT arrays: contiguous, packed)
        payload = bundles.join_streams(JOINT, [heads[i] for i in ids], records, ends)
        return [(self._joint_key, payload)]

    def on_calibration(self, key: str, payload: bytes, *, now_ns: int = 0) -> None:
        """A calibration result: a new static one resets the bed's functional estimate."""
        bed = self._key_bed(key)
        if bed is None:
            return
        try:
            cal = from_bytes(Calibration, payload)
        except KinestreamError:
            self.decode_errors += 1
            self.refuse("calibration")
            return
        if self.accepts(bed) and cal.method == "static" and cal.ok:
            b = self._bed(bed, now_ns)
            b.on_calibration(cal)
            self._queued += self._quality_warnings(b)
            if b.static is not None and any(x.spread_rms_deg is not None for x in cal.sensors):
                self._dirty.add(bed)  # the quality goes out with the next analytics
                self._due[bed] = 0  # at once

    def _quality_warnings(self, b: BedKinematics) -> Out:
        """A warning (log, `SessionEvent` "calibration_poor") for each joint of the bed whose
        calibration quality grade became poor since the last warning."""
        out: Out = []
        for js in b.joints.values():
            q = b.joint_quality(js)
            if q is None or q.grade == js.warned:
                continue
            js.warned = q.grade
            if q.grade != "poor":
                continue
            text = q.sentence()
            log.warning("bed %s: calibration quality poor, recalibrate: %s", b.bed, text)
            ev = SessionEvent(
                site=self.site,
                bed=b.bed,
                t_ns=self.wall_ns(),
                kind="calibration_poor",
                detail=text,
            )
            out.append((keys.bed_event(self.site, b.bed), ev.to_bytes()))
        return out

    def on_command(self, key: str, payload: bytes, *, now_ns: int) -> Out:
        """A `SessionCommand`: stop publishes the analytics summary; start resets analytics."""
        bed = self._key_bed(key)
        if bed is None:
            return []
        try:
            cmd = from_bytes(SessionCommand, payload)
        except KinestreamError:
            self.decode_errors += 1
            self.refuse("command")
            return []
        if not self.accepts(bed) or bed not in self.beds:
            return []
        if cmd.action == "stop":
            return self._summary(bed, now_ns=now_ns)
        self.beds[bed].reset_session()
        return []

    def _key_bed(self, key: str) -> str | None:
        """The bed of a `bed/<bed>/...` key, or None (counted) outside the key grammar: Zenoh
        carries ids (`a.b`, 70 characters) that no key of ours can be built from."""
        try:
            bed = keys.parse(key)["bed"]
            return keys.check_id(bed, what="bed")
        except (KeyError, ValueError):
            self.decode_errors += 1
            self.refuse("key")
            return None

    # --- periodic --------------------------------------------------------------------------
    def tick(self, *, now_ns: int, behind: bool = False) -> Out:
        """Timeouts, live analytics due (queued for `derive`), functional calibration, idle
        sessions and health. `behind`: the input queue is backing up, so live analytics wait
        (counted as shed)."""
        s = self.settings
        out = self._decide(self._take_open(), now_ns=now_ns)
        out += self._functional(now_ns=now_ns)
        out, self._queued = self._queued + out, []
        period_ns = int(s.analytics_period_s * 1e9)
        if self._start_ns is None:
            self._start_ns = now_ns
        due = []
        for bed in self._dirty:
            at = self._due.get(bed)
            if at is None:  # the next period boundary
                k = -(-(now_ns - self._start_ns) // period_ns)
                at = self._due[bed] = self._start_ns + k * period_ns
            if now_ns >= at:
                due.append(bed)
        if due:
            for bed in sorted(due):
                self._dirty.discard(bed)
                # One period later; the first time plus the bed's phase (a stable fraction of
                # the period from its id), so beds that started together spread over it.
                phase = 0
                if bed not in self._phased:
                    self._phased.add(bed)
                    phase = self._phase(bed, period_ns)
                self._due[bed] = now_ns + period_ns + phase
                job = ("analytics", bed, "")
                if behind or job in self._jobs:  # (the last period's not done yet: one)
                    # counted as the messages not sent (one per joint with samples)
                    self.analytics_shed += sum(
                        1 for js in self.beds[bed].joints.values() if js.analytics.samples
                    )
                else:
                    self._jobs[job] = None
        idle_ns = int(s.idle_summary_s * 1e9)
        for bed in sorted(self._open):
            if now_ns - self.beds[bed].last_data_ns > idle_ns:
                out += self._summary(bed, now_ns=now_ns)
        if now_ns >= self._next["health"]:
            self._next["health"] = now_ns + int(s.health_interval_s * 1e9)
            out.append((keys.health(self.site, "kinematics", s.instance), self.health(now_ns)))
        return out

    @staticmethod
    def _phase(bed: str, period_ns: int) -> int:
        """The bed's offset within the analytics period, ns: the same in every run."""
        return zlib.crc32(bed.encode()) * period_ns >> 32

    def _functional(self, *, now_ns: int) -> Out:
        """Functional calibration attempts: every tick for joints that completed a repetition
        (an accepted estimate goes out at once). Refusals are logged at debug level only."""
        # Only when a repetition completed (data, not the wall clock), so that a replay at any
        # speed estimates from the same repetitions and corrects the same samples.
        out: Out = []
        # Only beds that took samples since the last tick can have completed a repetition.
        beds, self._computed = self._computed, {}
        for bed, b in beds.items():
            if self.beds.get(bed) is not b:
                continue  # forgotten meanwhile
            out += self._functional_out(b, b.try_functional(news_only=True))
        return out

    def _functional_out(self, b: BedKinematics, cals: list[Calibration]) -> Out:
        """The messages of a bed's functional attempt (`BedKinematics.refusals` logged)."""
        out: Out = []
        for cal in cals:
            what = "accepted" if cal.ok else "withdrawn (the static frames apply again)"
            log.info("bed %s: functional calibration %s", b.bed, what)
            out.append((keys.bed_calibration(self.site, b.bed), cal.to_bytes()))
        # Also for joints that appeared after the calibration (figures are cached: cheap).
        if b.static is not None:
            out += self._quality_warnings(b)
        for jid, reason in b.refusals:
            log.debug("bed %s: functional calibration of %s refused: %s", b.bed, jid, reason)
        return out

    # --- derived work ----------------------------------------------------------------------
    @property
    def derived_waiting(self) -> int:
        """Pieces of derived work waiting for `derive`."""
        return len(self._jobs)

    def derive(self) -> Out:
        """The oldest piece of derived work, done: a joint calibrator's queued samples
        digested (a completed repetition queues its estimate: digests before it coalesce),
        its estimate, or a bed's due live analytics. None changes the joint angles already
        out, so the loop runs them after a round is published, one at a time between its
        inputs (a clinic whose beds all end a repetition at once must not hold one round for
        all their estimates). [] if none waits."""
        if not self._jobs:
            return []
        job = next(iter(self._jobs))
        del self._jobs[job]
        kind, bed, jid = job
        b = self.beds.get(bed)
        if b is None:  # forgotten meanwhile
            return []
        if kind == "analytics":
            return self._analytics(bed)
        if kind == "digest":
            if b.digest_functional(jid):
                self._jobs["estimate", bed, jid] = None
            return []
        return self._functional_out(b, b.estimate_functional(jid))

    def derive_all(self) -> Out:
        """Every piece of derived work waiting (a caller without the loop's spare time)."""
        out: Out = []
        while self._jobs:
            out += self.derive()
        return out

    def health(self, now_ns: int) -> bytes:
        beds = self.beds.values()
        return KinematicsHealth(
            site=self.site,
            instance=self.settings.instance,
            t_ns=self.wall_ns(),
            segments_in=self._gone["segments_in"] + sum(b.segments_in for b in beds),
            angles_out=self._gone["angles_out"] + sum(b.angles_out for b in beds),
            stale_skipped=self._gone["stale_skipped"] + sum(b.stale_skipped for b in beds),
            decode_errors=self.decode_errors,
            invalid=self.invalid,
            queue_dropped=self.queue_dropped,
            analytics_shed=self.analytics_shed,
            derived_waiting=self.derived_waiting,
            rejected=dict(self.rejected),
            beds=len(self.beds),
            beds_evicted=self.beds_evicted,
            calibration_grades=self.grades(),
        ).to_bytes()

    def grades(self) -> dict[str, str]:
        """`<bed>/<joint>` -> the grade of its calibration quality figure (joints with one)."""
        out = {}
        for bed, b in self.beds.items():
            for jid, js in b.joints.items():
                q = b.joint_quality(js)
                if q is not None:
                    out[f"{bed}/{jid}"] = q.grade
        return out

    # --- outputs ---------------------------------------------------------------------------
    def _joints(self, bed: str, batches: list) -> Out:
        w = BundleWriter()
        for jid, x in batches:
            w.add(JOINT, bed, jid, x)
        return [(self._joint_key, w.finish())] if len(w) else []

    def _analytics(self, bed: str) -> Out:
        key = keys.bed_analytics(self.site, bed)
        return [(key, payload) for payload in self.beds[bed].analytics_payloads()]

    def _summary(self, bed: str, *, now_ns: int) -> Out:
        """End of a session: everything pending decided, final analytics out, analytics reset."""
        b = self.beds[bed]
        self._computed[bed] = b
        out = self._joints(bed, b.process(now_ns=now_ns, flush=True))
        out += self._analytics(bed)
        b.reset_session()
        self._open.discard(bed)
        self._dirty.discard(bed)
        self._jobs.pop(("analytics", bed, ""), None)  # (the final ones are out)
        log.info("bed %s: session summary published", bed)
        return out
