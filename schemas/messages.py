"""Control, health and result messages: pydantic v2 models, frozen, `extra="forbid"`, JSON.

These are low-rate (one per second, per session or per event). Per-sample data travels as
batches (`schemas.batches`). `to_bytes`/`from_bytes` are the wire form; the recorder registers
each model's JSON Schema (`model_json_schema()`) with the channel that records it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from schemas.config import ClinicConfig
from schemas.errors import MessageDecodeError
from schemas.keys import ID_PATTERN

# An identifier that becomes a key chunk or a file name (schemas.keys' grammar).
Id = Annotated[str, Field(pattern=f"^{ID_PATTERN}$")]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z
Mat3 = tuple[Vec3, Vec3, Vec3]


class Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    def to_bytes(self) -> bytes:
        return self.model_dump_json().encode()


M = TypeVar("M", bound=Message)


def from_bytes(cls: type[M], payload: bytes | bytearray | memoryview) -> M:
    """Parse a JSON message; raises MessageDecodeError with the model name on failure."""
    try:
        return cls.model_validate_json(bytes(payload))
    except ValidationError as err:
        raise MessageDecodeError(
            f"invalid {cls.__name__}: {err.error_count()} error(s): {err}"
        ) from None


# --- ingest ------------------------------------------------------------------------------------
class SensorCounters(Message):
    unit: str
    sensor: int
    kind: Literal["R", "Q", "E"]
    received: int = 0  # records accepted and published (including late ones)
    lost: int = 0  # seq gaps not filled later
    duplicate: int = 0
    late: int = 0  # arrived behind the newest seq (reordered), still published
    reboots: int = 0  # seq/t_us restarted: the unit rebooted
    resyncs: int = 0  # seq jumps too large to be loss: a new count, not lost samples
    last_t_us: int = 0


class IngestHealth(Message):
    site: str
    instance: str
    t_ns: int  # host time of this report
    uptime_s: float
    datagrams: int
    records: int  # records accepted
    rejected: dict[str, int]  # reason -> count
    oversize_datagrams: int
    publish_errors: int = 0
    # Datagrams the host dropped before ingest read them (its socket buffer was full: the
    # host is overloaded), since this process started; -1 where the system does not say.
    rx_dropped: int = 0
    evicted: int = 0  # idle sensors dropped from a full sensor table (their counts forgotten)
    sensors: list[SensorCounters]


class UnitStatus(Message):
    site: str
    unit: str
    t_host_ns: int
    t_us: int
    seq: int
    fields: dict[str, str]


# --- fusion and calibration --------------------------------------------------------------------
class SensorCalibration(Message):
    unit: str
    sensor: int
    segment: str
    mount_nominal: Quat  # R_i of the configuration (sensor -> segment), w x y z
    sensor_to_segment: Quat  # applied rotation (segment frame in the sensor frame), w x y z
    correction_deg: float  # angle between nominal and calibrated mount
    acc_mean: Vec3  # eq. 4, m/s², in the nominal segment frame (R_i a_i)
    mag_mean: Vec3  # eq. 5, µT, in the nominal segment frame
    basis: Mat3  # B_i of eq. 9: rows v1, v2, v3 (eq. 6-8) in the nominal segment frame
    m_matrix: Mat3  # M_i of eq. 10 (identity for the reference sensor)
    gyr_norm_max: float  # rad/s, stillness evidence
    acc_std_max: float  # m/s²
    # The window's evidence for the quality figure (docs/calibration.md; None: not computed,
    # e.g. recorded before it existed): fused orientations' max and rms angle from their mean,
    # the angle between the vertical and the accelerometer rotated into ENU by them, and the
    # largest fraction of a stillness limit used (1 = at the limit).
    spread_deg: float | None = None
    spread_rms_deg: float | None = None
    gravity_residual_deg: float | None = None
    stillness_margin: float | None = None


class Calibration(Message):
    site: str
    bed: str
    t_ns: int  # session time from which it applies (the window end, or later when staged)
    ok: bool
    reason: str | None = None  # why it was refused
    method: Literal["static", "functional"] = "static"
    trigger: Literal["auto", "command", "replay"] = "command"
    window_start_ns: int = 0
    window_end_ns: int = 0
    reference: str | None = None  # segment used as reference frame (paper: the forearm)
    sensors: list[SensorCalibration] = Field(default_factory=list)
    # The bed's `heading` setting (schemas.config.Bed.heading), for kinematics' live
    # joint-constraint heading (services/kinematics/heading.py).
    heading: Literal["magnetometer", "joint", "auto"] = "magnetometer"


class CalibrateRequest(Message):
    duration_s: Annotated[float, Field(gt=0.2, le=30)] = 2.0
    timeout_s: Annotated[float, Field(gt=0, le=120)] = 10.0


class FusionHealth(Message):
    site: str
    instance: str
    t_ns: int
    samples_in: int
    samples_out: int
    unassigned: int  # samples from units no bed claims: counted and dropped
    unassigned_units: list[str] = []  # those units (a unit switched on at the wrong site?)
    resyncs: int
    resets: int
    late_dropped: int
    decode_errors: int
    nonfinite: int = 0  # records with NaN or infinity (never from ingest): dropped
    sensors: int
    queue_dropped: int = 0  # input messages lost because the queue was full (a problem)
    # reason -> input refused (services/fusion/health.py): command, calibrate_request,
    # assignment (control plane), bundle (= decode_errors), nonfinite, error (a handler raised)
    rejected: dict[str, int] = Field(default_factory=dict)


# --- kinematics and analytics ------------------------------------------------------------------
class Repetition(Message):
    index: int
    exercise: str
    t_start_ns: int
    t_end_ns: int
    min_deg: float
    max_deg: float
    peak_velocity_deg_s: float


class MotionAnalytics(Message):
    column: str  # e.g. right_elbow_flexion_deg
    min_deg: float
    max_deg: float
    peak_velocity_deg_s: float
    repetitions: list[Repetition] = Field(default_factory=list)
    counts: dict[str, int] = Field(default_factory=dict)  # exercise -> repetitions


class CalibrationQuality(Message):
    """A joint's calibration quality figure (services/kinematics/quality.py, docs/calibration.md):
    how far its angle zero and axes may be off, degrees, and a grade."""

    joint: str  # right_elbow
    grade: Literal["good", "fair", "poor"]
    uncertainty_deg: float
    stillness_deg: float
    stillness_margin: float
    gravity_deg: float
    functional_deg: float | None = None  # None: the long-axis rotation was not checked
    functional: Literal["applied", "not significant", "refused", "none"] = "none"
    notes: list[str] = Field(default_factory=list)
    calibration_t_ns: int = 0  # the static calibration it judges (its t_ns)


class Analytics(Message):
    site: str
    bed: str
    t_ns: int
    joint: str  # right_elbow
    motions: list[MotionAnalytics]
    calibration_quality: CalibrationQuality | None = None  # None: no evidence (yet)


def latest_analytics(messages: Sequence[Analytics]) -> list[Analytics]:
    """The last Analytics per joint, by joint name (each is cumulative over its session)."""
    last: dict[str, Analytics] = {}
    for a in messages:
        if a.joint not in last or a.t_ns >= last[a.joint].t_ns:
            last[a.joint] = a
    return [last[j] for j in sorted(last)]


class KinematicsHealth(Message):
    site: str
    instance: str
    t_ns: int
    segments_in: int
    angles_out: int
    stale_skipped: int  # samples not emitted because a segment was stale
    decode_errors: int
    invalid: int = 0  # segment samples that are no rotation (NaN, infinity, norm far from 1)
    queue_dropped: int = 0  # input messages lost because the queue was full (a problem)
    analytics_shed: int = 0  # live analytics updates skipped while behind (derived work)
    # pieces of derived work waiting now (functional calibration digests and estimates, live
    # analytics: run after each round); one that keeps growing is a kinematics behind
    derived_waiting: int = 0
    rejected: dict[str, int] = Field(default_factory=dict)  # reason -> input refused
    beds: int = 0  # beds in the tables now (at most the max_beds setting)
    beds_evicted: int = 0  # beds forgotten to make room (the longest idle first)
    # "<bed>/<joint>" -> grade of the calibration in force, for joints whose calibration
    # carried the evidence (CalibrationQuality); a "poor" one should be recalibrated.
    calibration_grades: dict[str, str] = Field(default_factory=dict)


class RecorderHealth(Message):
    site: str
    instance: str
    t_ns: int
    received: int  # messages received from Zenoh
    unrouted: int  # messages no bed claims
    decode_errors: int
    open_sessions: int
    closed_files: int
    write_errors: int
    queue: int  # messages waiting to be written
    recovered_files: int = 0  # torn files of a killed recorder made whole by this one
    queue_dropped: int = 0  # messages lost because the queue was full (raw loss: a problem)
    viewer_shed: int = 0  # samples left off the viewer channels (by their rate, or load)
    # Write errors (disk full, too many open files): the beds without a writable file right
    # now (their data waits in memory, retried), the bytes waiting, and the messages lost to
    # them (memory bound, or a session that ended first). write_errors counts every error.
    failing_beds: list[str] = []
    held_bytes: int = 0
    not_written: int = 0
    # reason -> input refused, not recorded (services/recorder/recorder.py `Recorder.refuse`):
    # bundle, batch, kind, model, time (recorded at receive time), session, error
    rejected: dict[str, int] = Field(default_factory=dict)


class ConsoleHealth(Message):
    site: str
    instance: str
    t_ns: int
    uptime_s: float
    clients: int  # live pages connected now (websockets)
    frames_sent: int  # snapshots sent to pages
    frames_late: int  # sends that took longer than a frame period (a slow page skips frames)
    frame_rate_hz: float  # snapshots built per second since the last report
    live_messages: int  # segment and joint bundles heard
    live_rate_hz: float  # of those, per second since the last report
    decode_errors: int  # messages from the bus it could not read
    action_errors: int  # staff actions that failed on the console's side (no fusion answered)
    zenoh_routers: int  # Zenoh routers and peers this process is connected to now
    zenoh_peers: int


# The health message of each service: `keys.health(site, <service>, instance)` carries one.
HEALTH_MESSAGES: dict[str, type[Message]] = {
    "ingest": IngestHealth,
    "fusion": FusionHealth,
    "kinematics": KinematicsHealth,
    "recorder": RecorderHealth,
}
# Services a site may run (a missing one is no problem), by the same rule.
OPTIONAL_HEALTH_MESSAGES: dict[str, type[Message]] = {"console": ConsoleHealth}


# --- sessions ----------------------------------------------------------------------------------
class SessionCommand(Message):
    action: Literal["start", "stop"]
    session_id: Id | None = None  # the recording's file name: nothing else gets in


class SessionEvent(Message):
    site: str
    bed: str
    t_ns: int
    kind: Literal[
        "start",
        "stop",
        "calibrated",
        "calibration_refused",
        "assignment",
        "reset",
        "calibration_poor",  # kinematics: a joint's calibration quality is poor (detail: why)
    ]
    session_id: str | None = None
    detail: str = ""


class SessionSummary(Message):
    site: str
    bed: str
    patient: str
    session_id: str
    t_start_ns: int
    t_end_ns: int
    samples: dict[str, int]  # channel -> messages/samples recorded
    loss: dict[str, int] = Field(default_factory=dict)
    analytics: list[Analytics] = Field(default_factory=list)
    calibration: Calibration | None = None


class AssignmentReply(Message):
    ok: bool
    reason: str | None = None
    config: ClinicConfig | None = None
