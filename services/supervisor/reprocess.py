"""`kinestream reprocess SESSION.mcap [--out PATH]`: a recorded session recomputed from its raw
data with everything the future allows, written to a new recording beside the original.

The original is only read (its SHA-256 goes into the new file). The stages are the services'
own pure functions: `services.fusion.offline` (offline VQF, a whole-session clock fit, the
static calibration from the whole calibration pose), `services.kinematics.offline` (alignment,
angles, the elbow's functional calibration estimated from every repetition of the session and
applied to all of it, analytics) and `services.kinematics.quality` (a calibration quality
figure per joint). This module only reads, calls and writes (the supervisor may import across
services).

The new file (`<session>.reprocessed.mcap` by default) is an ordinary recording
(`recording.format`): the original's raw data, status, health and session start/stop records are
copied unchanged (so it can itself be reprocessed), the derived streams are the new ones
(orientation, segment and joint batches, the calibrations with `trigger="replay"`, analytics, a
session summary, the segment and joint viewer channels), and the metadata
`kinestream.reprocessed` says how it was made.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recording.format import (
    BATCH_ENCODING,
    JSON_ENCODING,
    META_ASSIGNMENT,
    META_REPROCESSED,
    META_SESSION,
    META_SESSION_END,
    REPROCESS_METHOD,
    VIEWER_PREFIX,
    VIEWER_WORLD_FRAME,
    batch_schema_name,
    json_schema_name,
    reprocessed_path,
    viewer_joint_topic,
    viewer_segment_topic,
)
from recording.reader import RecordingError, ScanResult, scan
from schemas import keys
from schemas.batches import (
    BY_NAME,
    DEVICE_EULER,
    DEVICE_QUAT,
    FLAG_CALIBRATED,
    FLAG_MAG_DIST,
    IMU,
    JOINT,
    ORIENTATION,
    SEGMENT,
    BatchKind,
    decode,
    encode,
)
from schemas.config import Bed, SensorAssignment
from schemas.errors import KinestreamError
from schemas.joints import joints_for, split_joint_id
from schemas.messages import (
    Analytics,
    Calibration,
    SessionEvent,
    SessionSummary,
    from_bytes,
)
from schemas.quat import qconj, qmul
from services.fusion.assignment import mount_quat, reference_segment
from services.fusion.calibration import BedCalibration
from services.fusion.offline import (
    ClockFit,
    OfflineParams,
    SensorSeries,
    SessionCalibration,
    calibrate_session,
    device_orientations,
    epoch_ids,
    fit_clock,
    is_device,
    offline_orientations,
    period_s,
    sort_unique,
)
from services.kinematics.heading import (
    HEADING_JOINTS,
    HEADING_MODES,
    HeadingParams,
    HeadingResult,
    joint_heading,
)
from services.kinematics.offline import OfflineJoint, joint_analytics, offline_joint
from services.kinematics.pipeline import Params as KinematicsParams
from services.kinematics.pipeline import corrected_sensors
from services.kinematics.quality import JointQuality, joint_quality, sensor_evidence
from services.recorder import viewer_channels as vc
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriter

BATCH_SAMPLES = 64  # samples per written batch (the reader joins them per topic)
# Live fusion's derived outputs, replaced by the reprocessed ones (not copied).
_DERIVED_BED = {"segment", "joint", "calibration", "analytics", "summary"}
_LIVE_EVENTS = {"calibrated", "calibration_refused"}


class ReprocessError(KinestreamError):
    """A recording cannot be reprocessed (no assignment, no raw data); names the file."""


# --- the pure core ------------------------------------------------------------------------------
@dataclass
class Reprocessed:
    """A bed session recomputed: per (unit, sensor) the ORIENTATION array; per segment the
    SEGMENT array; per joint id the OfflineJoint; the static calibration (message and the
    window's choice), the functional Calibration messages, analytics, quality per joint, the
    clock fit per (unit, epoch) and notes (what could not be done)."""

    orientations: dict[tuple[str, int], np.ndarray]
    segments: dict[str, np.ndarray]
    joints: dict[str, OfflineJoint]
    static: Calibration
    session_calibration: SessionCalibration | None
    functional: list[Calibration]
    analytics: list[Analytics]
    quality: dict[str, JointQuality]
    clocks: dict[str, list[ClockFit]]
    notes: list[str] = field(default_factory=list)
    headings: dict[str, HeadingResult] = field(default_factory=dict)  # joint id -> δ(t)


def _unit_series(
    unit: str, raw: dict[int, np.ndarray], p: OfflineParams
) -> tuple[dict[int, list[tuple[np.ndarray, np.ndarray, object, float]]], list[ClockFit]]:
    """Per sensor of one unit: [(session t_ns, records, Orientations, period)] per epoch.
    Kind-R records go through the offline filter, kinds Q/E are taken as the unit computed
    them (`device_orientations`)."""
    sensors = sorted(raw)
    if not sensors:
        return {}, []
    # The unit's arrival order over all its sensors (any kind): epochs and the clock.
    t_us = np.concatenate([raw[s]["t_us"] for s in sensors]).astype(np.int64)
    t_host = np.concatenate([raw[s]["t_host_ns"] for s in sensors]).astype(np.int64)
    which = np.concatenate([np.full(len(raw[s]), s) for s in sensors])
    row = np.concatenate([np.arange(len(raw[s])) for s in sensors])
    order = np.argsort(t_host, kind="stable")
    t_us, t_host, which, row = t_us[order], t_host[order], which[order], row[order]
    ep = epoch_ids(t_us, reboot_back_s=p.reboot_back_s)
    out: dict[int, list] = {s: [] for s in sensors}
    fits = []
    for e in np.unique(ep):
        m = ep == e
        fit = fit_clock(t_us[m], t_host[m], p=p)
        fits.append(fit)
        for s in sensors:
            rec = sort_unique(raw[s][np.sort(row[m & (which == s)])])
            per = period_s(rec["t_us"], p) if len(rec) else None
            if per is None:
                continue  # too few samples to tell the period: nothing to filter
            if is_device(rec):
                o = device_orientations(rec)
            else:
                o = offline_orientations(rec, period=per, p=p)
            out[s].append((fit.map(o.t_us), rec, o, per))
    return out, fits


def _calibration_message(
    res: BedCalibration, sc: SessionCalibration | None, *, site: str, bed: str, t_ns: int
) -> Calibration:
    return Calibration(
        site=site,
        bed=bed,
        t_ns=t_ns,
        ok=res.ok,
        reason=res.reason,
        method="static",
        trigger="replay",
        window_start_ns=sc.start_ns if sc else 0,
        window_end_ns=sc.end_ns if sc else 0,
        reference=res.reference,
        sensors=res.sensors,
    )


def _functional_message(
    j: OfflineJoint, static: Calibration, *, site: str, bed: str, t_ns: int
) -> Calibration:
    """As kinematics publishes an accepted estimate: each static sensor entry of the joint's
    segments with R_AS' = K⁻¹ R_AS (K in real space: P K P on the left side)."""
    side, joint = split_joint_id(j.jid)
    prox, dist = joint.segments(side)
    f = j.functional
    assert f is not None and f.ok
    sensors = corrected_sensors(static.sensors, {prox: f.k_prox, dist: f.k_dist}, side)
    return static.model_copy(
        update={"t_ns": t_ns, "method": "functional", "sensors": sensors, "reason": None}
    )


def reprocess_bed(
    raw: dict[tuple[str, int], np.ndarray],
    bed: Bed,
    *,
    site: str,
    params: OfflineParams | None = None,
    kinematics: KinematicsParams | None = None,
    functional: bool = True,
    heading: str = "magnetometer",
    heading_params: HeadingParams | None = None,
) -> Reprocessed:
    """Recompute one bed session from its raw IMU records (per (unit, sensor), arrival order)
    and the bed's assignment (module docstring). `heading` (`heading.HEADING_MODES`): the
    hinge-like joints' relative heading as the filter gives it ("magnetometer"), from the
    joint constraint ("joint"), or from the constraint where either segment's filter reported
    a magnetic disturbance ("auto", per segment pair); `Reprocessed.headings` keeps the
    estimates."""
    if heading not in HEADING_MODES:
        raise ReprocessError(f"heading must be one of {', '.join(HEADING_MODES)}, not {heading!r}")
    headings: dict[str, HeadingResult] = {}
    p = params or OfflineParams()
    kp = kinematics or KinematicsParams()
    notes: list[str] = []
    by_unit: dict[str, dict[int, np.ndarray]] = {}
    for s in bed.sensors:
        x = raw.get((s.unit, s.sensor))
        if x is not None and len(x):
            by_unit.setdefault(s.unit, {})[s.sensor] = x
    per_sensor: dict[tuple[str, int], list] = {}
    clocks: dict[str, list[ClockFit]] = {}
    for unit, sensors in by_unit.items():
        series, fits = _unit_series(unit, sensors, p)
        clocks[unit] = fits
        for s, parts in series.items():
            per_sensor[(unit, s)] = parts
    orientations: dict[tuple[str, int], np.ndarray] = {}
    whole: list[SensorSeries | None] = []
    names = []
    for s in bed.sensors:
        names.append(f"{s.segment} ({s.unit}/{s.sensor})")
        parts = per_sensor.get((s.unit, s.sensor), [])
        if not parts:
            whole.append(None)
            continue
        arr = ORIENTATION.empty(sum(len(o) for _, _, o, _ in parts))
        arr["t_us"] = np.concatenate([o.t_us for _, _, o, _ in parts])
        arr["t_ns"] = np.concatenate([t for t, _, _, _ in parts])
        arr["quat"] = np.concatenate([o.quat for _, _, o, _ in parts])
        arr["bias"] = np.concatenate([o.bias for _, _, o, _ in parts])
        arr["flags"] = np.concatenate([o.flags for _, _, o, _ in parts])
        orientations[(s.unit, s.sensor)] = arr
        cat = [np.concatenate([getattr(o, k) for _, _, o, _ in parts]) for k in ("acc", "gyr")]
        mag = np.concatenate([o.mag for _, _, o, _ in parts])
        whole.append(
            SensorSeries(
                unit=s.unit, sensor=s.sensor, segment=s.segment, mount=mount_quat(s.mount_deg),
                t_ns=arr["t_ns"], quat=arr["quat"], acc=cat[0], gyr=cat[1], mag=mag,
                bias=arr["bias"], period_s=parts[-1][3],
            )
        )  # fmt: skip
    if not orientations:
        raise ReprocessError(f"bed {bed.id}: no data of its sensors in the recording")
    reference = reference_segment(bed) or bed.sensors[0].segment
    sc = calibrate_session(whole, names, reference=reference, p=p)
    t_first = min(int(a["t_ns"][0]) for a in orientations.values())
    static = _calibration_message(sc.result, sc, site=site, bed=bed.id, t_ns=t_first)
    if not sc.result.ok:
        notes.append(f"static calibration refused: {sc.result.reason}")
    # Segments: the whole session in the calibrated frames (or the nominal mounts if refused).
    segments: dict[str, np.ndarray] = {}
    for s, w in zip(bed.sensors, whole, strict=True):
        if w is None:
            continue
        q_as = sc.result.applied.get((s.unit, s.sensor), w.mount)
        seg = SEGMENT.empty(len(w.t_ns))
        seg["t_ns"] = w.t_ns
        q = qmul(w.quat, qconj(q_as))  # R_EA = R_ES ⊗ R_AS⁻¹ (docs/calibration.md), w >= 0
        seg["quat"] = np.where(q[:, :1] < 0, -q, q)
        seg["flags"] = orientations[(s.unit, s.sensor)]["flags"] | (
            FLAG_CALIBRATED if sc.result.ok else 0
        )
        segments[s.segment] = seg
    joints: dict[str, OfflineJoint] = {}
    func_msgs: list[Calibration] = []
    analytics: list[Analytics] = []
    quality: dict[str, JointQuality] = {}
    ev = {}
    if sc.result.ok:
        for w in whole:
            if w is not None:
                win = w.window(sc.start_ns, sc.end_ns)
                ev[w.segment] = sensor_evidence(
                    w.segment, quat=win.quat, acc=win.acc, gyr=win.gyr, bias=win.bias
                )
    for jid in joints_for(set(segments)):
        side, joint = split_joint_id(jid)
        prox, dist = joint.segments(side)
        a, b = segments[prox], segments[dist]
        j = offline_joint(
            jid, a["t_ns"], a["quat"], b["t_ns"], b["quat"], params=kp,
            functional=functional and sc.result.ok,
        )  # fmt: skip
        if _joint_heading(heading, joint.name, a, b, p):
            # The distal heading from the joint constraint (in the functional frames just
            # estimated), then the angles and the functional estimate again on it.
            t, qa, qb, hd = joint_heading(
                jid, a["t_ns"], a["quat"], b["t_ns"], b["quat"], functional=j.functional,
                anchor_ns=sc.end_ns if sc.result.ok else None, align=kp, params=heading_params,
            )  # fmt: skip
            j = offline_joint(jid, t, qa, t, qb, params=kp, functional=functional and sc.result.ok)
            headings[jid] = hd
        joints[jid] = j
        if j.corrected:
            func_msgs.append(_functional_message(j, static, site=site, bed=bed.id, t_ns=t_first))
        elif j.functional is not None:
            notes.append(f"{jid}: functional calibration not applied: {j.functional.reason}")
        an = joint_analytics(j, site=site, bed=bed.id, velocity_span_s=kp.velocity_span_s)
        if an is not None:
            analytics.append(an)
        if prox in ev and dist in ev:
            th = p.thresholds
            quality[jid] = joint_quality(
                jid, ev[prox], ev[dist], functional=j.functional,
                gyr_limit_rad_s=th.gyr_rad_s, acc_std_limit=th.acc_std,
                spread_limit_deg=th.spread_deg,
            )  # fmt: skip
    return Reprocessed(
        orientations, segments, joints, static, sc, func_msgs, analytics, quality, clocks, notes,
        headings,
    )  # fmt: skip


MAG_DIST_MIN_S = 1.0  # "auto": a pair whose filters reported this much disturbance


def _joint_heading(mode: str, joint: str, a: np.ndarray, b: np.ndarray, p: OfflineParams) -> bool:
    """Whether a joint's heading comes from its constraint (`reprocess_bed`'s `heading`).

    `auto` counts every flag, also a filter's before it has a reference field (which the live
    rule, `heading.MagDisturbance`, leaves out), so every 9D pair qualifies and reprocessed
    `auto` is `joint`: on purpose, the whole-session fit beat the magnetometer's heading on
    every simulated session, clean ones too (docs/joints.md, "Modes")."""
    if mode == "magnetometer" or joint not in HEADING_JOINTS:
        return False
    if mode == "joint" or not p.mode9d:
        return True
    for seg in (a, b):  # auto: FLAG_MAG_DIST for MAG_DIST_MIN_S on either segment
        dist = (seg["flags"] & FLAG_MAG_DIST) != 0
        if len(seg) > 1 and dist.sum() * np.median(np.diff(seg["t_ns"])) * 1e-9 >= MAG_DIST_MIN_S:
            return True
    return False


# --- reading and writing ------------------------------------------------------------------------
def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _bed_of(meta: dict[str, dict[str, str]], path: Path) -> Bed:
    am = meta.get(META_ASSIGNMENT, {})
    info = meta.get(META_SESSION, {})
    try:
        if am.get("bed"):
            return Bed.model_validate_json(am["bed"])
        sensors = [SensorAssignment.model_validate(s) for s in json.loads(am.get("sensors", "[]"))]
        return Bed(id=info.get("bed", "bed"), patient=info.get("patient") or "unknown",
                   sensors=sensors)  # fmt: skip
    except ValueError as err:
        raise ReprocessError(f"{path}: unreadable assignment metadata: {err}") from None


def _copied(topic: str, encoding: str, data: bytes) -> bool:
    """Whether an original record goes into the new file unchanged (module docstring)."""
    if topic.startswith((f"{VIEWER_PREFIX}/imu/", f"{VIEWER_PREFIX}/mag/")):
        return True  # drawn from the raw data alone: unchanged
    try:
        p = keys.parse(topic)
    except ValueError:
        return False  # the other viewer channels (recomputed) and anything unknown
    if p["scope"] == "unit":
        return p.get("leaf") != "orientation"
    if p["scope"] == "bed":
        if p.get("leaf") in _DERIVED_BED:
            return False
        if p.get("leaf") == "event" and encoding == JSON_ENCODING:
            try:
                return from_bytes(SessionEvent, data).kind not in _LIVE_EVENTS
            except ValueError:
                return True
    return True


class _Out:
    """The new file through the recorder's writer (its channels and encodings)."""

    def __init__(self, path: Path) -> None:
        self.w = SessionWriter(path, chunk_period_s=1e9)
        self.samples: dict[str, int] = {}
        self.span: dict[str, tuple[int, int]] = {}

    def batches(self, topic: str, kind: BatchKind, arr: np.ndarray) -> None:
        cid = self.w.batch_channel(topic, kind)
        t = arr["t_ns"] if "t_ns" in (arr.dtype.names or ()) else arr["t_host_ns"]
        for k in range(0, len(arr), BATCH_SAMPLES):
            part = arr[k : k + BATCH_SAMPLES]
            t0 = int(t[k])
            self.w.write(topic, cid, log_time=t0, publish_time=t0, data=encode(kind, part))
        if len(arr):
            self.samples[topic] = self.samples.get(topic, 0) + len(arr)
            self.span[topic] = (int(t[0]), int(t[-1]))

    def message(self, topic: str, msg) -> None:
        model = type(msg)
        cid = self.w.json_channel(topic, json_schema_name(model), model.model_json_schema())
        t = int(getattr(msg, "t_ns", 0) or getattr(msg, "t_end_ns", 0))
        self.w.write(topic, cid, log_time=t, publish_time=t, data=msg.to_bytes())


def reprocess_file(
    src: str | Path,
    out: str | Path | None = None,
    *,
    params: OfflineParams | None = None,
    functional: bool = True,
    force: bool = False,
    heading: str | None = None,
) -> tuple[Path, Reprocessed]:
    """Read `src`, recompute it (`reprocess_bed`), write the new recording (default
    `reprocessed_path(src)`); returns its path and the result. The original is never written.
    `heading` None: the recorded bed's setting (`Bed.heading`)."""
    src = Path(src)
    dst = Path(out) if out is not None else reprocessed_path(src)
    if dst.resolve() == src.resolve():
        raise ReprocessError(f"{dst}: the output would replace the original recording")
    if dst.exists() and not force:
        raise ReprocessError(f"{dst} exists (--force replaces it)")
    p = params or OfflineParams()
    try:
        digest = sha256_of(src)
    except OSError as err:
        raise ReprocessError(f"cannot read recording {src}: {err.strerror or err}") from None
    res = ScanResult()
    raw_kinds = {batch_schema_name(k): k for k in (IMU, DEVICE_QUAT, DEVICE_EULER)}
    raw: dict[tuple[str, int, str], list[np.ndarray]] = {}
    sites: set[str] = set()
    for schema, ch, msg in scan(src, result=res):
        kind = raw_kinds.get(schema.name) if schema is not None else None
        if ch.message_encoding != BATCH_ENCODING or kind is None:
            continue
        pk = keys.parse(ch.topic)
        sites.add(pk["site"])
        _, arr = decode(msg.data, expect=kind)
        raw.setdefault((pk["unit"], int(pk["sensor"]), kind.name), []).append(arr)
    meta = res.metadata
    if META_ASSIGNMENT not in meta:
        raise ReprocessError(f"{src}: no assignment metadata (not a kinestream recording?)")
    bed = _bed_of(meta, src)
    info = meta.get(META_SESSION, {})
    site = info.get("site") or (min(sites) if sites else "")
    if not site:
        raise ReprocessError(f"{src}: no raw sensor data (nothing to reprocess)")
    # A sensor whose firmware switched kind mid-session: the kind with the most samples.
    streams: dict[tuple[str, int], np.ndarray] = {}
    for (unit, sensor, _), parts in sorted(raw.items(), key=lambda kv: sum(map(len, kv[1]))):
        streams[(unit, sensor)] = np.concatenate(parts)
    heading = heading or bed.heading
    rp = reprocess_bed(
        streams, bed, site=site, params=p,
        functional=functional, heading=heading,
    )  # fmt: skip
    if res.torn:
        rp.notes.append(f"the original recording is torn ({res.error or 'no footer'}): "
                        "reprocessed up to its last complete data")  # fmt: skip
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    o = _Out(tmp)
    try:
        _write(o, src, rp, meta=meta, site=site, bed=bed, digest=digest, params=p,
               functional=functional, heading=heading)  # fmt: skip
        o.w.close()
        os.replace(tmp, dst)
    except BaseException:
        if not o.w.closed:
            o.w.close()
        tmp.unlink(missing_ok=True)
        raise
    return dst, rp


def _write(
    o: _Out,
    src: Path,
    rp: Reprocessed,
    *,
    meta: dict[str, dict[str, str]],
    site: str,
    bed: Bed,
    digest: str,
    params: OfflineParams,
    functional: bool,
    heading: str = "magnetometer",
) -> None:
    w = o.w
    for name in (META_SESSION, META_ASSIGNMENT):
        if name in meta:
            w.metadata(name, meta[name])
    summary_in: SessionSummary | None = None
    for schema, ch, msg in scan(src):
        if ch.topic.endswith("/summary") and ch.message_encoding == JSON_ENCODING:
            with contextlib.suppress(ValueError):
                summary_in = from_bytes(SessionSummary, msg.data)
        if not _copied(ch.topic, ch.message_encoding, msg.data):
            continue
        if ch.message_encoding == BATCH_ENCODING and schema is not None:
            kind = BY_NAME.get(schema.name.rsplit(".", 1)[-1])
            if kind is None:
                continue
            cid = w.batch_channel(ch.topic, kind)
        elif ch.message_encoding == "cdr" and schema is not None and schema.name in vc.ROS2_MSGDEFS:
            cid = w.ros2_channel(ch.topic, schema.name)
        elif ch.message_encoding == JSON_ENCODING:
            if schema is not None and schema.data:
                cid = w.json_channel(ch.topic, schema.name, json.loads(schema.data))
            else:
                cid = w.json_channel(ch.topic, None, None)
        else:
            continue
        w.write(ch.topic, cid, log_time=msg.log_time, publish_time=msg.publish_time, data=msg.data)
    for (unit, sensor), arr in sorted(rp.orientations.items()):
        o.batches(keys.unit_orientation(site, unit, sensor), ORIENTATION, arr)
    for seg, arr in sorted(rp.segments.items()):
        o.batches(keys.bed_segment(site, bed.id, seg), SEGMENT, arr)
    for jid, j in sorted(rp.joints.items()):
        arr = JOINT.empty(len(j.t_ns))
        arr["t_ns"], arr["angles"] = j.t_ns, j.angles
        o.batches(keys.bed_joint(site, bed.id, jid), JOINT, arr)
    _viewer(o, rp)
    cal_key = keys.bed_calibration(site, bed.id)
    o.message(cal_key, rp.static)
    for c in rp.functional:
        o.message(cal_key, c)
    for an in rp.analytics:
        o.message(keys.bed_analytics(site, bed.id), an)
    spans = [s for s in o.span.values()]
    t0 = min(a for a, _ in spans) if spans else 0
    t1 = max(b for _, b in spans) if spans else 0
    info = meta.get(META_SESSION, {})
    applied = rp.functional[-1] if rp.functional else rp.static
    summary = SessionSummary(
        site=site,
        bed=bed.id,
        patient=info.get("patient") or bed.patient,
        session_id=info.get("session_id") or (summary_in.session_id if summary_in else src.stem),
        t_start_ns=summary_in.t_start_ns if summary_in else t0,
        t_end_ns=summary_in.t_end_ns if summary_in else t1,
        samples=dict(o.samples),
        loss=dict(summary_in.loss) if summary_in else {},
        analytics=rp.analytics,
        calibration=applied,
    )
    o.message(keys.bed_summary(site, bed.id), summary)
    w.metadata(
        META_REPROCESSED,
        {
            "method": json.dumps(
                method(params, functional=functional, heading=heading, joints=sorted(rp.headings))
            ),
            "source": src.name,
            "source_sha256": digest,
            "source_bytes": str(src.stat().st_size),
            "created_ns": str(time.time_ns()),
            "static_window_ns": json.dumps(
                [rp.static.window_start_ns, rp.static.window_end_ns] if rp.static.ok else []
            ),
            "clock": json.dumps(
                {
                    u: [{"drift_ppm": round(f.drift_ppm, 3)} for f in fits]
                    for u, fits in rp.clocks.items()
                }
            ),
            "calibration_quality": json.dumps({j: q.to_dict() for j, q in rp.quality.items()}),
            "notes": json.dumps(rp.notes),
        },
    )
    end = dict(meta.get(META_SESSION_END, {}))
    rates = {}
    for topic, (a, b) in o.span.items():
        n = o.samples[topic]
        if n > 1 and b > a:
            rates[topic] = round((n - 1) / ((b - a) * 1e-9), 3)
    end.update(
        {
            "samples": json.dumps(o.samples),
            "sample_rates": json.dumps(rates),
            "summary_source": "reprocess",
            "dropped": "0",
        }
    )
    end.setdefault("end_ns", str(t1))
    end.setdefault("reason", "reprocess")
    w.metadata(META_SESSION_END, end)


def _viewer(o: _Out, rp: Reprocessed) -> None:
    """The recomputed segments and joints on the viewer channels (Foxglove, rerun), at the
    recorder's default viewer rate, as the recorder draws them."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    rate = RecorderSettings.model_fields["viewer_rate_hz"].default
    period = int(1e9 / rate) if rate else 0

    def keep(t: np.ndarray) -> np.ndarray:
        return (
            vc.rate_mask(t, period_ns=period, last_bucket=-1)[0]
            if period
            else np.ones(len(t), dtype=bool)
        )

    w = o.w
    segs = {k: a[keep(a["t_ns"])] for k, a in rp.segments.items()}
    origins = vc.SegmentLayout().origins({k: (a["t_ns"], a["quat"]) for k, a in segs.items()})
    for name, a in sorted(segs.items()):
        if not len(a):
            continue
        topic = viewer_segment_topic(name)
        cid = w.protobuf_channel(topic, FrameTransform)
        payloads = vc.frame_transforms_packed(
            t_ns=a["t_ns"], quat_wxyz=a["quat"], translation_m=origins[name],
            parent=VIEWER_WORLD_FRAME, child=name,
        )  # fmt: skip
        w.write_many(topic, cid, log_times=a["t_ns"], publish_times=a["t_ns"], payloads=payloads)
    for jid, j in sorted(rp.joints.items()):
        m = keep(j.t_ns)
        if not m.any():
            continue
        side, joint = split_joint_id(jid)
        names = tuple(c.removesuffix("_deg") for c in joint.columns(side))
        topic = viewer_joint_topic(jid)
        cid = w.ros2_channel(topic, vc.JOINT_STATE)
        payloads = vc.joint_state_cdr(
            t_ns=j.t_ns[m], positions_rad=j.angles[m][:, : len(names)], names=names
        )
        w.write_many(topic, cid, log_times=j.t_ns[m], publish_times=j.t_ns[m], payloads=payloads)


def method(
    p: OfflineParams, *, functional: bool, heading: str = "magnetometer", joints: list | None = None
) -> dict:
    """What `kinestream.reprocessed`'s `method` records (JSON); `joints`: those whose heading
    came from the joint constraint."""
    return {
        "heading": heading,
        "heading_from_joint_constraint": list(joints or []),
        "name": REPROCESS_METHOD,
        "orientation": "vqf.offlineVQF " + ("9D" if p.mode9d else "6D"),
        "vqf_params": p.vqf_params or {},
        "clock": "lower envelope, one line per epoch",
        "static_calibration": "first still run in the calibration pose, whole",
        "functional_calibration": "whole session" if functional else "off",
        "nominal_rates_hz": list(p.nominal_rates_hz),
        "resync_gap_s": p.resync_gap_s,
    }


# --- the command --------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", metavar="SESSION.mcap", help="a recorded bed session")
    p.add_argument("--out", help="the new recording (default: SESSION.reprocessed.mcap beside it)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")
    p.add_argument(
        "--rate",
        default=",".join(f"{r:g}" for r in OfflineParams().nominal_rates_hz),
        help="the units' nominal sample rates, Hz, comma-separated (periods snap to them)",
    )
    p.add_argument("--6d", dest="mode6d", action="store_true", help="ignore the magnetometer")
    p.add_argument(
        "--no-functional", action="store_true", help="static calibration only (no functional)"
    )
    p.add_argument(
        "--heading",
        choices=HEADING_MODES,
        help="elbow/knee relative heading: the filter's, the joint constraint's, or the "
        "constraint's where a magnetic disturbance was reported (default: the bed's setting)",
    )


def run(args: argparse.Namespace) -> int:
    try:
        rates = tuple(float(x) for x in str(args.rate).split(",") if x.strip())
    except ValueError:
        raise KinestreamError(f"--rate must be numbers in Hz, not {args.rate!r}") from None
    params = OfflineParams(mode9d=not args.mode6d, nominal_rates_hz=rates)
    try:
        dst, rp = reprocess_file(
            args.recording, args.out, params=params, functional=not args.no_functional,
            force=args.force, heading=args.heading,
        )  # fmt: skip
    except RecordingError as err:
        raise ReprocessError(str(err)) from None
    print(f"reprocessed: {args.recording} -> {dst}")
    s = rp.static
    if s.ok:
        print(f"static calibration: {(s.window_end_ns - s.window_start_ns) * 1e-9:.2f} s window")
    for jid, j in sorted(rp.joints.items()):
        f = j.functional
        state = "none" if f is None else ("applied" if f.ok else "not applied")
        hd = rp.headings.get(jid)
        extra = ""
        if hd is not None:
            d = np.rad2deg(hd.delta_rad)
            extra = f", heading from the joint constraint (|δ| up to {np.abs(d).max():.1f}°)"
        print(f"{jid}: {len(j.t_ns)} samples, functional calibration {state}{extra}")
    for q in rp.quality.values():
        print(f"calibration quality {q.sentence()}")
    for n in rp.notes:
        print(f"note: {n}")
    return 0
