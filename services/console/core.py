"""The state of the clinic from its messages (pure: no Zenoh, no web): what the page shows.

`ClinicState` takes decoded messages with the console's monotonic time `now_s` and gives a
JSON-ready `snapshot(now_s)`: every bed with its patient, session state, current angles in
degrees (clinical sign: flexion +), repetitions and range of motion, calibration, and per
sensor last seen, loss, rate and battery; and the units the site's ingest sees. A bed whose
sensors send nothing for `stale_s`, or fewer samples than their rate, is marked for red.

Live joint and segment data (site-wide bundles, `schemas.bundles`) are decoded in one place,
`live_streams`, from the keys `live_selectors` gives. The console hears every bundle of the site
(hundreds a second at clinic scale) but a page shows 10-30 frames a second: `on_live` only keeps
the payload, and the state reads what came since the last read when something asks for it
(a snapshot, a calibration's announcement, the health report): each stream's sample count (the
per-sensor rate and last seen) and each stream's newest sample, as bytes, whose values are read
when a page shows the bed.
"""

from __future__ import annotations

import contextlib
import functools
import math
import re
import struct
import threading
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass, field

from schemas import batches, bundles, keys
from schemas.bundles import RawStream, Stream
from schemas.config import ClinicConfig, SensorAssignment, parse_clinic_config
from schemas.errors import KinestreamError
from schemas.joints import SEGMENTS, parse_column, split_joint_id
from schemas.messages import (
    Analytics,
    Calibration,
    CalibrationQuality,
    ConsoleHealth,
    FusionHealth,
    IngestHealth,
    SessionEvent,
    UnitStatus,
)

# Below this share of the expected samples in the last second a sensor is "losing data".
MIN_RATE_SHARE = 0.8
RATE_WINDOW_S = 1.0
SERVICE_SILENT_S = 3.0  # a service whose health has not come for this long is missing
MAX_SEEN_S = 600.0  # ingest's per-sensor counters older than this: the unit is gone
# Live payloads kept unread at the most: read at once past this (nobody asked for a while).
MAX_PENDING = 256


# --- the one decode of live joint / segment data ----------------------------------------------
_LIVE_STAGES = ("segment", "joint")  # fusion's segment bundles, kinematics' joint bundles
_LIVE_KINDS = (batches.SEGMENT, batches.JOINT)


def live_selectors(site: str) -> list[str]:
    """The key expressions carrying the site's live segment and joint data."""
    return [keys.data_any(site, stage) for stage in _LIVE_STAGES]


def live_streams(key: str, payload: bytes) -> list[Stream]:
    """Decode one live message into its segment and joint streams (`owner` = the bed).
    Raises KinestreamError for a payload that is no bundle."""
    return [s for s in bundles.decode_streams(payload) if s.kind in _LIVE_KINDS]


@dataclass(frozen=True, slots=True)
class Latest:
    """The newest sample of one live stream, and how many the message carried."""

    kind: batches.BatchKind
    owner: str
    name: str
    n: int
    t_ns: int
    values: tuple[float, ...]  # segment: w x y z; joint: the angles (rad)
    flags: int = 0


_LAST = {  # the fields a page shows, from a stream's last packed record
    batches.SEGMENT: struct.Struct("<q4dB"),
    batches.JOINT: struct.Struct("<q3d"),
}


def live_latest(payload: bytes) -> list[Latest]:
    """The newest sample of each segment and joint stream of one live bundle: a page shows the
    latest value, so no array per stream (the console hears every bundle of the site).
    Raises KinestreamError for a payload that is no bundle."""
    out = []
    for s in bundles.iter_raw(payload):
        fmt = _LAST.get(s.kind)
        if fmt is None:
            continue
        v = fmt.unpack_from(s.records, (s.n - 1) * s.kind.dtype.itemsize)
        if s.kind is batches.SEGMENT:
            out.append(Latest(s.kind, s.owner, s.name, s.n, v[0], v[1:5], v[5]))
        else:
            out.append(Latest(s.kind, s.owner, s.name, s.n, v[0], v[1:4]))
    return out


@functools.lru_cache(maxsize=1024)
def _joint_columns(joint_id: str) -> tuple[str, ...] | None:
    """A joint stream's angle columns (`right_elbow` -> its motions' columns); None for a name
    that is no joint."""
    try:
        side, joint = split_joint_id(joint_id)
    except ValueError:
        return None
    return tuple(joint.columns(side))


# --- the console's own health ----------------------------------------------------------------
class ConsoleStats:
    """The web side's counters (pages connected, frames, failed actions) and the health report
    made from them and the state's, with rates over the time since the previous report."""

    def __init__(self, *, start_s: float) -> None:
        self._lock = threading.Lock()
        self.start_s = start_s
        self.clients = 0
        self.frames_built = 0
        self.frames_sent = 0
        self.frames_late = 0
        self.action_errors = 0
        self._prev: tuple[float, int, int] | None = None  # now_s, frames_built, live_messages

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + n)

    def health(
        self,
        state: ClinicState,
        *,
        instance: str,
        now_s: float,
        t_ns: int,
        zenoh_routers: int,
        zenoh_peers: int,
    ) -> ConsoleHealth:
        with self._lock:
            live = state.live_messages
            frame_rate = live_rate = 0.0
            if self._prev is not None and now_s > self._prev[0]:
                dt = now_s - self._prev[0]
                frame_rate = (self.frames_built - self._prev[1]) / dt
                live_rate = (live - self._prev[2]) / dt
            self._prev = (now_s, self.frames_built, live)
            return ConsoleHealth(
                site=state.site,
                instance=instance,
                t_ns=t_ns,
                uptime_s=round(now_s - self.start_s, 1),
                clients=self.clients,
                frames_sent=self.frames_sent,
                frames_late=self.frames_late,
                frame_rate_hz=round(frame_rate, 1),
                live_messages=live,
                live_rate_hz=round(live_rate, 1),
                decode_errors=state.decode_errors,
                action_errors=self.action_errors,
                zenoh_routers=zenoh_routers,
                zenoh_peers=zenoh_peers,
            )


# --- names a clinician reads -------------------------------------------------------------------
def segment_label(segment: str) -> str:
    """`right_forearm` -> `Right forearm`."""
    return segment.replace("_", " ").capitalize()


_SENSOR_IN_TEXT = re.compile(r"\b([a-z]+(?:_[a-z]+)+) \(([A-Za-z0-9_-]+)/(\d+)\)")


def readable(text: str | None) -> str | None:
    """Fusion's reasons as staff read them: `right_forearm (u1/1)` -> `right forearm (unit u1,
    sensor 1)` (the segment by its name; the unit, which has no other name, said so)."""
    if not text:
        return text

    def one(m: re.Match) -> str:
        seg = m[1]
        name = seg.replace("_", " ") if seg in SEGMENTS else seg
        return f"{name} (unit {m[2]}, sensor {m[3]})"

    return _SENSOR_IN_TEXT.sub(one, text)


@functools.lru_cache(maxsize=1024)
def column_label(column: str) -> str:
    """`right_elbow_flexion_deg` -> `Right elbow flexion`; the positive direction is the name."""
    parsed = parse_column(column)
    if parsed is None:
        return column.removesuffix("_deg").replace("_", " ").capitalize()
    side, _joint, motion = parsed
    return f"{side.capitalize()} {motion.label} {motion.positive}"


@functools.lru_cache(maxsize=1024)
def column_signs(column: str) -> tuple[str, str]:
    """What + and - mean for a column: ("flexion", "extension (hyperextension)")."""
    parsed = parse_column(column)
    return (parsed[2].positive, parsed[2].negative) if parsed else ("+", "-")


def exercise_label(exercise: str) -> str:
    return {
        "flexion_90": "flexions to 90°",
        "flexion_max": "full flexions",
        "pronation": "pronation-supination cycles",
    }.get(exercise, exercise.replace("_", " "))


# --- state -------------------------------------------------------------------------------------
@dataclass
class _Sensor:
    assignment: SensorAssignment
    # (now_s, samples, the running total of samples) per stream heard
    seen: deque = field(default_factory=lambda: deque(maxlen=512))
    last_s: float | None = None


@dataclass
class _Bed:
    id: str
    patient: str
    sensors: dict[str, _Sensor]  # segment -> sensor
    angles: dict[str, float] = field(default_factory=dict)  # column -> degrees
    data_t_ns: int = 0  # session time of the newest joint sample
    joint_last_s: float | None = None
    quats: dict[str, list[float]] = field(default_factory=dict)  # segment -> w, x, y, z
    analytics: dict[str, Analytics] = field(default_factory=dict)  # joint -> newest
    calibration: Calibration | None = None
    recording: bool = False
    session_id: str | None = None
    calibrating: bool = False  # the console asked fusion for a calibration and waits
    last_event: str = ""  # the last session start/stop heard
    calibrated_flags: dict[str, bool] = field(default_factory=dict)  # segment -> FLAG_CALIBRATED
    segment_t_ns: int = 0  # session time of the newest segment sample
    # ... when the calibration in force was announced: a calibration from a past window applies
    # to the segments fusion sends after it, not to those heard before (sent uncalibrated).
    announced_t_ns: int = 0
    refusal: Calibration | None = None  # the newest refused attempt since the last success
    functional: Calibration | None = None  # kinematics' functional calibration (elbow axes)
    # joint -> (arrival order, kinematics' calibration quality figure) from its analytics, and
    # joint -> (arrival order, the sentence) of its `calibration_poor` event (it comes first)
    quality: dict[str, tuple[int, CalibrationQuality]] = field(default_factory=dict)
    poor: dict[str, tuple[int, str]] = field(default_factory=dict)


class ClinicState:
    """Everything the console shows, updated from Zenoh callbacks (thread-safe)."""

    def __init__(self, *, site: str, config: ClinicConfig | None, stale_s: float = 0.5) -> None:
        self.site = site
        self.stale_s = stale_s
        self.config: ClinicConfig | None = None
        self._lock = threading.Lock()
        self._beds: dict[str, _Bed] = {}
        self._status: dict[str, tuple[float, UnitStatus]] = {}  # unit -> (now_s, status)
        # (unit, sensor) -> (now_s, received, lost, rate_hz from the last two reports)
        self._counters: dict[tuple[str, int], tuple[float, int, int, float | None]] = {}
        self._health: dict[tuple[str, str], float] = {}  # (service, instance) -> now_s
        self._unassigned_units: set[str] = set()
        self._decode_errors = 0
        self.live_messages = 0  # segment and joint bundles heard (the console's health)
        self._seq = 0  # arrival order of quality figures and poor-calibration warnings
        self._pending: deque[tuple[float, bytes]] = deque()  # (now_s, payload) not read yet
        self._sensor_of: dict[tuple[str, str], _Sensor] = {}  # (bed, segment) -> its sensor
        # bed -> (joint?, segment or joint) -> its newest stream heard and when, not shown yet
        self._unread: dict[str, dict[tuple[bool, str], tuple[RawStream, float]]] = {}
        # When the console last began to follow the live data (None: always followed): it
        # does not listen while no page is open (services.console.edge.Bus.watch).
        self.live_since: float | None = None
        self.set_config(config)

    @property
    def decode_errors(self) -> int:
        """Unreadable messages so far (a live payload counts once it is read)."""
        with self._lock:
            self._read_live()
            return self._decode_errors

    def count_decode_error(self) -> None:
        with self._lock:
            self._decode_errors += 1

    # --- configuration ---
    def set_config(self, config: ClinicConfig | None) -> None:
        """The assignment in force (from the clinic file, then from fusion)."""
        with self._lock:
            self._read_live()  # what came before applies to the sensors it came from
            self.config = config
            old = self._beds
            self._beds = {}
            for b in config.beds if config is not None else ():
                prev = old.get(b.id)
                sensors = {}
                for s in b.sensors:
                    keep = prev.sensors.get(s.segment) if prev else None
                    same = keep is not None and (keep.assignment.unit, keep.assignment.sensor) == (
                        s.unit,
                        s.sensor,
                    )
                    sensors[s.segment] = _Sensor(s, keep.seen, keep.last_s) if same else _Sensor(s)
                bed = _Bed(b.id, b.patient, sensors)
                if prev is not None:
                    for name in (
                        "angles", "data_t_ns", "joint_last_s", "quats", "analytics",
                        "calibration", "recording", "session_id", "calibrating", "last_event",
                        "calibrated_flags", "segment_t_ns", "refusal", "functional", "quality",
                        "poor", "announced_t_ns",
                    ):  # fmt: skip
                        setattr(bed, name, getattr(prev, name))
                self._beds[b.id] = bed
            self._unread = {b: self._unread.get(b, {}) for b in self._beds}
            self._sensor_of = {
                (bed.id, seg): sensor
                for bed in self._beds.values()
                for seg, sensor in bed.sensors.items()
            }

    def beds(self) -> list[str]:
        with self._lock:
            return list(self._beds)

    # --- live data ---
    def on_live(self, key: str, payload: bytes, *, now_s: float) -> None:
        """A live bundle heard (a Zenoh callback): kept, read when something asks."""
        self.live_messages += 1
        self._pending.append((now_s, payload))
        if len(self._pending) > MAX_PENDING:
            with self._lock:
                self._read_live()

    def follow_live(self, on: bool, *, now_s: float) -> None:
        """The console begins (or stops) listening to the live data. From a (re)start the rate
        window starts again: a sensor's rate is judged once a full second was heard."""
        with self._lock:
            self._read_live()
            if on:
                self.live_since = now_s
                for s in self._sensor_of.values():
                    s.seen.clear()

    def live_ready(self, *, now_s: float) -> bool:
        """Whether what the state says of the live data is current: listened to all along, or
        every assigned sensor heard since listening began, or `stale_s` since then (a sensor
        still not heard is then truly silent)."""
        with self._lock:
            since = self.live_since
            if since is None or now_s - since >= self.stale_s:
                return True
            self._read_live()
            return all(s.last_s is not None and s.last_s >= since for s in self._sensor_of.values())

    def _read_live(self) -> None:
        """Fold the payloads heard since the last read into the state (the lock held): every
        stream's sample count with the time it came (rate, last seen); each stream's newest
        sample is kept as bytes, its values read when a page shows the bed (`_apply`)."""
        pending = self._pending
        if not pending:
            return
        sensor_of, unread_of = self._sensor_of, self._unread
        segment, joint = batches.SEGMENT, batches.JOINT
        while pending:
            now_s, payload = pending.popleft()
            try:
                streams = list(bundles.iter_raw(payload))  # a bundle whole or not at all
            except (KinestreamError, ValueError):  # hostile input: count it and go on
                self._decode_errors += 1
                continue
            for st in streams:
                kind = st.kind
                if kind is segment:
                    sensor = sensor_of.get((st.owner, st.name))
                    if sensor is not None:
                        seen = sensor.seen
                        sensor.last_s = now_s
                        seen.append((now_s, st.n, (seen[-1][2] if seen else 0) + st.n))
                    key = (False, st.name)
                elif kind is joint:
                    if _joint_columns(st.name) is None:  # no joint of ours
                        self._decode_errors += 1
                        continue
                    key = (True, st.name)
                else:
                    continue
                unread = unread_of.get(st.owner)
                if unread is not None:
                    unread[key] = (st, now_s)

    def _apply(self, bed: _Bed) -> None:
        """The newest samples heard of a bed's streams into what it shows (the lock held)."""
        unread = self._unread.get(bed.id)
        if not unread:
            return
        for (is_joint, name), (st, now_s) in unread.items():
            kind = st.kind
            v = _LAST[kind].unpack_from(st.records, (st.n - 1) * kind.dtype.itemsize)
            if is_joint:
                self._joint(bed, name, v, now_s)
            else:
                self._segment(bed, name, v)
        unread.clear()

    def _segment(self, bed: _Bed, name: str, v: tuple) -> None:
        bed.calibrated_flags[name] = bool(v[5] & batches.FLAG_CALIBRATED)
        bed.segment_t_ns = max(bed.segment_t_ns, v[0])
        q = v[1:5]
        if all(map(math.isfinite, q)):
            bed.quats[name] = [round(x, 4) for x in q]

    def _joint(self, bed: _Bed, name: str, v: tuple, now_s: float) -> None:
        for k, col in enumerate(_joint_columns(name)):
            d = math.degrees(v[1 + k])
            if math.isfinite(d):
                bed.angles[col] = round(d, 1)
        bed.data_t_ns = max(bed.data_t_ns, v[0])
        bed.joint_last_s = now_s

    # --- control and status messages ---
    def on_analytics(self, msg: Analytics) -> None:
        with self._lock:
            bed = self._beds.get(msg.bed)
            if bed is not None:
                bed.analytics[msg.joint] = msg
                if msg.calibration_quality is not None:
                    self._seq += 1
                    bed.quality[msg.joint] = (self._seq, msg.calibration_quality)

    def on_calibration(self, msg: Calibration) -> None:
        with self._lock:
            self._read_live()  # the segment time it is announced at
            bed = self._beds.get(msg.bed)
            if bed is None:
                return
            self._apply(bed)
            if msg.method == "functional":  # kinematics' elbow axes: beside the static one
                bed.functional = msg
            elif msg.ok:
                if msg != bed.calibration:  # the reply and the publication: one announcement
                    bed.announced_t_ns = bed.segment_t_ns
                bed.calibration, bed.refusal = msg, None
                bed.poor.clear()  # kinematics judges the new one (its warning comes after this)
            else:  # fusion keeps the calibration in force (if any) and says why not
                bed.refusal = msg

    def on_event(self, msg: SessionEvent) -> None:
        with self._lock:
            bed = self._beds.get(msg.bed)
            if bed is None:
                return
            if msg.kind == "start":
                bed.recording, bed.session_id = True, msg.session_id
                bed.analytics.clear()  # kinematics starts its counts again
            elif msg.kind == "stop":
                bed.recording = False
            elif msg.kind == "calibration_poor":  # kinematics, before the session is recorded
                joint = msg.detail.split(":", 1)[0]  # JointQuality.sentence(): "<joint>: ..."
                with contextlib.suppress(ValueError):  # a joint id only (bounded, from the bus)
                    split_joint_id(joint)
                    self._seq += 1
                    bed.poor[joint] = (self._seq, msg.detail)
                return
            else:  # calibrated, refused, assignment, reset: not the session's state
                return
            bed.last_event = msg.kind

    def on_open_sessions(self, sessions: dict[str, str | None]) -> None:
        """What the recorder is writing (from its file locks): the session state of a bed
        whose start or stop the console has not heard (it started after them)."""
        with self._lock:
            for bed_id, sid in sessions.items():
                bed = self._beds.get(bed_id)
                if bed is not None and not bed.last_event:
                    bed.recording, bed.session_id = sid is not None, sid

    def set_calibrating(self, bed_id: str, on: bool) -> None:
        with self._lock:
            bed = self._beds.get(bed_id)
            if bed is not None:
                bed.calibrating = on

    def on_unit_status(self, msg: UnitStatus, *, now_s: float) -> None:
        with self._lock:
            self._status[msg.unit] = (now_s, msg)

    def on_health(self, service: str, instance: str, msg: object, *, now_s: float) -> None:
        with self._lock:
            self._health[(service, instance)] = now_s
            if isinstance(msg, IngestHealth):
                for c in msg.sensors:
                    k = (c.unit, c.sensor)
                    prev = self._counters.get(k)
                    rate = None
                    if prev is not None and now_s - prev[0] > 0.2:
                        rate = (c.received - prev[1]) / (now_s - prev[0])
                    elif prev is not None:
                        rate = prev[3]
                    if prev is None or c.received != prev[1] or c.lost != prev[2]:
                        self._counters[k] = (now_s, c.received, c.lost, rate)
            elif isinstance(msg, FusionHealth):
                self._unassigned_units = set(msg.unassigned_units)

    # --- output ---
    def snapshot(self, *, now_s: float, beds: Collection[str] | None = None) -> dict:
        """The whole clinic as plain JSON-able data (only `beds`, if given: what a page shows)."""
        with self._lock:
            self._read_live()
            chosen = self._beds.values() if beds is None else [
                self._beds[b] for b in beds if b in self._beds
            ]  # fmt: skip
            views = [self._bed_view(b, now_s) for b in chosen]
            services = sorted(
                {s for (s, _), t in self._health.items() if now_s - t < SERVICE_SILENT_S}
            )
            units = self._units_view(now_s)
        return {"site": self.site, "services": services, "beds": views, "units": units}

    def _battery(self, unit: str, now_s: float) -> dict:
        got = self._status.get(unit)
        if got is None:
            return {}
        t, st = got
        out: dict = {"status_age_s": round(now_s - t, 1)}
        bat = st.fields.get("battery")
        if bat is not None:
            try:
                out["battery_pct"] = int(float(bat))
            except ValueError:
                out["battery"] = bat
        if "rate" in st.fields:
            with contextlib.suppress(ValueError):
                out["nominal_rate_hz"] = float(st.fields["rate"])
        if "mode" in st.fields:
            out["unit_mode"] = st.fields["mode"]
        return out

    def _sensor_view(self, s: _Sensor, now_s: float) -> dict:
        a = s.assignment
        seen = s.seen
        # Entries of the window and the one before it (which says the window is full).
        while len(seen) > 1 and now_s - seen[1][0] >= RATE_WINDOW_S:
            seen.popleft()
        recent = 0
        if seen:  # running totals: the samples after the first entry, and its own if inside
            t0, n0, total0 = seen[0]
            recent = seen[-1][2] - total0 + (n0 if now_s - t0 < RATE_WINDOW_S else 0)
        counters = self._counters.get((a.unit, a.sensor))
        view = {
            "unit": a.unit,
            "sensor": a.sensor,
            "segment": a.segment,
            "segment_label": segment_label(a.segment),
            "last_seen_s": None if s.last_s is None else round(now_s - s.last_s, 2),
            "rate_hz": round(recent / RATE_WINDOW_S, 1),
            "received": counters[1] if counters else 0,
            "lost": counters[2] if counters else 0,
            **self._battery(a.unit, now_s),
        }
        total = view["received"] + view["lost"]
        view["loss_pct"] = round(100.0 * view["lost"] / total, 2) if total else 0.0
        problem = None
        if s.last_s is None:
            problem = "no data yet"
        elif now_s - s.last_s > self.stale_s:
            problem = f"no data for {now_s - s.last_s:.1f} s"
        else:
            nominal = view.get("nominal_rate_hz")
            # Judge the rate only once a full window of data is there.
            full = s.seen and now_s - s.seen[0][0] >= RATE_WINDOW_S
            if nominal and full and view["rate_hz"] < MIN_RATE_SHARE * nominal:
                problem = f"losing data: {view['rate_hz']:.0f} of {nominal:.0f} samples/s"
        view["problem"] = problem
        return view

    def _bed_view(self, b: _Bed, now_s: float) -> dict:
        self._apply(b)
        sensors = [self._sensor_view(s, now_s) for s in b.sensors.values()]
        ever = any(s.last_s is not None for s in b.sensors.values())
        problems = [f"{v['segment_label']}: {v['problem']}" for v in sensors if v["problem"]]
        if not b.sensors:
            status = "unassigned"
        elif not ever:
            status = "waiting"
        elif problems:
            status = "alarm"
        else:
            status = "ok"
        calibration = _calibration_view(b)
        fresh = any(
            s.last_s is not None and now_s - s.last_s <= self.stale_s for s in b.sensors.values()
        )
        calibrating = self._calibrating(b, calibration, fresh=fresh)
        state = "calibrating" if calibrating else ("recording" if b.recording else "idle")
        angles = [
            {
                "column": c,
                "label": column_label(c),
                "deg": v,
                "positive": column_signs(c)[0],
                "negative": column_signs(c)[1],
            }
            for c, v in sorted(b.angles.items(), key=lambda kv: _column_order(kv[0]))
        ]
        return {
            "id": b.id,
            "patient": b.patient,
            "state": state,
            "recording": b.recording,
            "calibrating": calibrating,
            "session_id": b.session_id,
            "status": status,
            "problems": problems,
            "angles": angles,
            "data_t_ms": b.data_t_ns // 1_000_000 if b.data_t_ns else None,
            "data_age_s": None if b.joint_last_s is None else round(now_s - b.joint_last_s, 2),
            "exercise": self._exercise_view(b),
            "calibration": calibration,
            "calibration_quality": _quality_view(b, calibration),
            "sensors": sensors,
            "segments": dict(b.quats),
        }

    def _calibrating(self, b: _Bed, cal: dict | None, *, fresh: bool) -> dict | None:
        """Whether the bed is being calibrated now, by whom and how far (None: it is not).

        Fusion announces a calibration only with its result (`bed/<bed>/calibration` and a
        `calibrated` / `calibration_refused` event); an automatic one is staged for a session
        time after its window and applies when the segment data reaches it. So: the console's
        own request until fusion answers; an announced calibration the data has not reached yet;
        and with `auto_calibrate` on, a bed whose live segments are not calibrated: fusion is
        looking for the calibration pose (armed at every new session)."""
        status = cal["status"] if cal else "not_calibrated"
        if b.calibrating:
            return {"trigger": "command", "phase": "capturing",
                    "text": "on request: hold still in the calibration pose"}  # fmt: skip
        if status == "applying":
            return {"trigger": cal["trigger"], "phase": "applying",
                    "text": f"{_TRIGGER.get(cal['trigger'], '')}pose found, applying"}  # fmt: skip
        auto = self.config is not None and self.config.auto_calibrate
        if auto and fresh and b.calibrated_flags and status != "calibrated":
            text = "automatic: waiting for the patient to hold still in the calibration pose"
            if b.refusal is not None and b.refusal.trigger == "auto":
                text += f" (last try refused: {readable(b.refusal.reason)})"
            return {"trigger": "auto", "phase": "waiting", "text": text}
        return None

    @staticmethod
    def _exercise_view(b: _Bed) -> list[dict]:
        out = []
        for a in b.analytics.values():
            for m in a.motions:
                out.append(
                    {
                        "column": m.column,
                        "label": column_label(m.column),
                        "min_deg": round(m.min_deg, 1),
                        "max_deg": round(m.max_deg, 1),
                        "rom_deg": round(m.max_deg - m.min_deg, 1),
                        "reps": [
                            {"exercise": exercise_label(e), "count": n}
                            for e, n in sorted(m.counts.items())
                        ],
                    }
                )
        return sorted(out, key=lambda v: _column_order(v["column"]))

    def _units_view(self, now_s: float) -> list[dict]:
        """Every unit/sensor the site's ingest counts (recently) or that sends status."""
        sensor_map = self.config.sensor_map() if self.config is not None else {}
        assigned = {us: b.id for us, (b, _) in sensor_map.items()}
        units: dict[str, dict] = {}
        for (unit, sensor), (t, received, lost, rate) in self._counters.items():
            if now_s - t > MAX_SEEN_S:
                continue
            u = units.setdefault(unit, {"unit": unit, "sensors": [], **self._battery(unit, now_s)})
            u["sensors"].append(
                {
                    "sensor": sensor,
                    "bed": assigned.get((unit, sensor)),
                    "received": received,
                    "lost": lost,
                    "rate_hz": None if rate is None else round(rate, 1),
                }
            )
        for unit in set(self._status) | self._unassigned_units:
            units.setdefault(unit, {"unit": unit, "sensors": [], **self._battery(unit, now_s)})
        for u in units.values():
            u["sensors"].sort(key=lambda s: s["sensor"])
            u["unassigned"] = not any(s["bed"] for s in u["sensors"])
        return sorted(units.values(), key=lambda u: u["unit"])


@functools.lru_cache(maxsize=1024)
def _column_order(column: str) -> tuple:
    parsed = parse_column(column)
    if parsed is None:
        return (9, column)
    side, joint, motion = parsed
    return (0 if side == "right" else 1, joint.name, joint.motions.index(motion))


_TRIGGER = {"auto": "automatic: ", "command": "on request: ", "replay": "replayed: "}


def _calibration_view(b: _Bed) -> dict | None:
    """The calibration in force and the newest attempt. `status`: calibrated (the live segments
    say so), applying (announced, the segments heard since have not reached its start), dropped
    (a new session: fusion re-calibrates), refused (and none in force), not_calibrated."""
    c, r, flags = b.calibration, b.refusal, b.calibrated_flags
    in_force = bool(flags) and all(flags.values())
    if in_force:
        status = "calibrated"
    elif c is not None and (
        b.segment_t_ns < c.t_ns or (flags and b.segment_t_ns <= b.announced_t_ns)
    ):
        status = "applying"
    elif c is not None and not flags:  # no live segments yet: the announcement is all
        status = "calibrated"
    elif r is not None:
        status = "refused"
    elif c is not None:
        status = "dropped"
    else:
        return None
    out: dict = {
        "status": status,
        "ok": status in ("calibrated", "applying"),
        "reason": readable(r.reason) if r is not None else None,  # the newest refusal's
        "method": None,  # None with status calibrated: from before the console started
        "trigger": None,
    }
    if b.functional is not None:
        out["functional"] = {"ok": b.functional.ok, "reason": b.functional.reason}
    if c is None:
        return out
    out["method"], out["trigger"] = c.method, c.trigger
    out["window_s"] = round((c.window_end_ns - c.window_start_ns) * 1e-9, 1)
    if c.sensors:
        out["correction_max_deg"] = round(max(s.correction_deg for s in c.sensors), 1)
        out["gyro_max_deg_s"] = round(math.degrees(max(s.gyr_norm_max for s in c.sensors)), 2)
        out["reference"] = segment_label(c.reference) if c.reference else None
    return out


def quality_advice(q: CalibrationQuality) -> str | None:
    """What a clinician should do about a poor grade, in plain words (None: nothing): the
    largest part of the figure says what went wrong (docs/calibration.md)."""
    if q.grade != "poor":
        return None
    parts = {
        "stillness": q.stillness_deg,
        "gravity": q.gravity_deg,
        "functional": q.functional_deg or 0.0,
    }
    worst = max(parts, key=parts.__getitem__)
    if worst == "stillness":
        why = (
            f"the patient moved during the calibration pose ({q.stillness_deg:.1f}°); hold it still"
        )
    elif worst == "gravity":
        why = (
            f"a sensor's tilt disagrees with gravity ({q.gravity_deg:.1f}°); check that the "
            "sensors sit firmly and hold the pose still"
        )
    else:
        why = (
            f"the functional movement gave unclear axes ({q.functional_deg:.1f}°); repeat the "
            "movement slowly and fully"
        )
    return f"Recalibrate: {why}."


_UNCERTAINTY = re.compile(r"±(\d+(?:\.\d+)?)°")


def _quality_view(b: _Bed, calibration: dict | None) -> list[dict]:
    """Per joint the calibration quality grade in force (kinematics' figure; its poor warning
    before the figure's analytics come), for a calibration in force only: a figure of an older
    calibration (its `calibration_t_ns`) is not shown."""
    if calibration is None or calibration["status"] not in ("calibrated", "applying"):
        return []
    c = b.calibration
    out: dict[str, dict] = {}
    for joint, (seq, q) in b.quality.items():
        if c is not None and q.calibration_t_ns and q.calibration_t_ns != c.t_ns:
            continue
        out[joint] = {
            "seq": seq,
            "grade": q.grade,
            "uncertainty_deg": round(q.uncertainty_deg, 2),
            "functional": q.functional,
            "notes": list(q.notes),
            "advice": quality_advice(q),
        }
    for joint, (seq, text) in b.poor.items():
        if joint in out and out[joint]["seq"] > seq:
            continue  # the figure came after the warning
        m = _UNCERTAINTY.search(text)
        out[joint] = {
            "seq": seq,
            "grade": "poor",
            "uncertainty_deg": float(m.group(1)) if m else None,
            "functional": None,
            "notes": [],
            "advice": f"Recalibrate: {text}",
        }
    views = []
    for joint, v in sorted(out.items()):
        del v["seq"]
        try:
            side, j = split_joint_id(joint)
            label = f"{side.capitalize()} {j.name.replace('_', ' ')}"
        except ValueError:
            label = joint.replace("_", " ")
        views.append({"joint": joint, "label": label, **v})
    return views


# Sensor placements staff choose from instead of typing angles (mount_deg: the sensor's
# orientation in the segment frame, intrinsic X-Y'-Z'' degrees; paper Table 2). Upper arm,
# lateral and forearm, dorsal: the unit's X axis down the arm, as in docs/clinic.example.toml;
# turned over: 180° about the unit's X axis.
MOUNT_PRESETS: tuple[dict, ...] = (
    {"name": "Upper arm, lateral", "mount_deg": [0.0, 0.0, 90.0]},
    {"name": "Forearm, dorsal", "mount_deg": [180.0, 0.0, 90.0]},
    {"name": "Aligned with the segment", "mount_deg": [0.0, 0.0, 0.0]},
    {"name": "Aligned, turned over", "mount_deg": [180.0, 0.0, 0.0]},
)


def with_patient(config: ClinicConfig, *, bed: str, patient: str) -> ClinicConfig:
    """The configuration with a bed's patient pseudonym replaced, validated like the clinic
    file (raises ConfigError naming the field)."""
    data = config.model_dump(mode="json")
    for b in data["beds"]:
        if b["id"] == bed:
            b["patient"] = patient
            break
    else:
        raise KeyError(bed)
    return parse_clinic_config(data, source="the patient pseudonym")


def with_beds(config: ClinicConfig, *, beds: list) -> ClinicConfig:
    """The configuration with its beds (and their sensors) replaced by `beds` as edited on the
    assignment page, validated like the clinic file (raises ConfigError naming the field)."""
    data = config.model_dump(mode="json")
    data["beds"] = beds
    return parse_clinic_config(data, source="the assignment")
