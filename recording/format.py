"""The recording format (one MCAP file per bed session): names shared by writer and readers.

Layout: `<data>/<site>/<bed>/<session-id>.mcap`, session id like `20261212T071755Z-1a2b3c`.
A session whose file hit a write error (disk full, too many open files) goes on in parts:
`<session-id>-p2.mcap`, `-p3`, ... (`part_id`), each a whole recording of its own (its
`kinestream.session` metadata has the part's id as `session_id`, plus `part` and `part_of`: the
session's id); the file before the error is cut back to its last whole chunk and kept.

Lossless channels carry every Zenoh payload exactly as received, but for health reports, which
each bed's file holds cut to that bed's entries (docs/encoding.md, "Health in a bed's file"):

- batches: topic = the Zenoh key, message encoding `kinestream.batch.v1` (the `schemas.batches`
  payload, bytes unchanged), schema `kinestream.batch.<kind>` with encoding `kinestream.dtype`
  (a JSON description of the dtype); log_time = the batch's first sample time in ns (`t_ns`, or
  `t_host_ns` for ingest batches), publish_time = the recorder's receive time.
- JSON control messages (calibration, analytics, events, health, summary, status, commands):
  topic = the Zenoh key, encoding `json`, schema `kinestream.<Model>` encoded `jsonschema`;
  log_time = the message's own time (`t_ns`/`t_host_ns`) or, without one, the receive time.
  A payload that does not validate as its key's model is not recorded (counted, recorder
  health `rejected["model"]`); JSON on a key with no model is recorded without schema.
- The recorder's own messages, also published: a `SessionEvent` start (first) and stop (last)
  on the bed's event key with the session id, and a `SessionSummary` on the summary key when no
  summary for this session id arrived (samples per channel, loss from ingest health, the last
  analytics per joint, the calibration in force).

Viewer channels (derived, for Foxglove and rerun; never read back by kinestream):
`/viewer/segment/<segment>` foxglove.FrameTransform (protobuf), `/viewer/joint/<joint>` ROS 2
sensor_msgs/msg/JointState (CDR, radians), `/viewer/imu/<unit>/<sensor>` sensor_msgs/msg/Imu and
`/viewer/mag/<unit>/<sensor>` sensor_msgs/msg/MagneticField (tesla).

Metadata records (one of each name): `kinestream.session` at the start (site, bed, patient,
session_id, software_version, start_ns, trigger), `kinestream.assignment` (bed: the Bed JSON,
sensors: JSON list of assignments with mount_deg, config: the clinic file) and, when the session
closes cleanly, `kinestream.session_end` (end_ns, reason, summary_source, sample_rates: JSON
topic -> Hz, samples: JSON topic -> samples, dropped). The reader also shows `sample_rates`
under `kinestream.session` (measured rates are only known at the end).

Reprocessed sessions (`kinestream reprocess`, services/supervisor/reprocess.py) are new files
`<session-id>.reprocessed.mcap` beside the original, same layout, plus `kinestream.reprocessed`
(method: JSON of how, source: the original's file name, source_sha256, source_bytes,
created_ns, static_window_ns: JSON [start, end], clock: JSON unit -> drift per epoch,
calibration_quality: JSON joint -> quality figure, notes: JSON list). Their calibrations have
`trigger = "replay"` and apply from the session's first sample.

The reader is `recording.reader`.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from schemas import keys
from schemas.batches import BatchKind
from schemas.messages import Message

BATCH_ENCODING = "kinestream.batch.v1"
BATCH_SCHEMA_ENCODING = "kinestream.dtype"
BATCH_SCHEMA_PREFIX = "kinestream.batch."
JSON_ENCODING = "json"
JSON_SCHEMA_ENCODING = "jsonschema"
JSON_SCHEMA_PREFIX = "kinestream."

META_SESSION = "kinestream.session"
META_ASSIGNMENT = "kinestream.assignment"
META_SESSION_END = "kinestream.session_end"
META_REPROCESSED = "kinestream.reprocessed"
REPROCESS_METHOD = "offline-v1"  # offline VQF + whole-session calibration (reprocess.py)
REPROCESSED_SUFFIX = ".reprocessed.mcap"

VIEWER_PREFIX = "/viewer"
VIEWER_WORLD_FRAME = "world"  # ENU


def viewer_segment_topic(segment: str) -> str:
    """foxglove.FrameTransform of one segment (parent `world`, child = segment name)."""
    return f"{VIEWER_PREFIX}/segment/{segment}"


def viewer_joint_topic(joint: str) -> str:
    """sensor_msgs/msg/JointState of one joint id (`right_elbow`); names = motion columns."""
    return f"{VIEWER_PREFIX}/joint/{joint}"


def viewer_imu_topic(unit: str, sensor: int | str) -> str:
    """sensor_msgs/msg/Imu of one sensor (acc m/s², gyr rad/s; no orientation)."""
    return f"{VIEWER_PREFIX}/imu/{unit}/{sensor}"


def viewer_mag_topic(unit: str, sensor: int | str) -> str:
    """sensor_msgs/msg/MagneticField of one sensor, tesla (ROS convention)."""
    return f"{VIEWER_PREFIX}/mag/{unit}/{sensor}"


def batch_schema_name(kind: BatchKind) -> str:
    return f"{BATCH_SCHEMA_PREFIX}{kind.name}"


@functools.cache  # the same bytes for every session's channels of this kind
def batch_schema_data(kind: BatchKind) -> bytes:
    """JSON description of a batch kind: header layout, kind code and the numpy dtype fields."""
    fields = []
    for name in kind.dtype.names or ():
        sub, offset = kind.dtype.fields[name][:2]
        base = sub.base if sub.shape else sub
        fields.append({"name": name, "dtype": base.str, "shape": list(sub.shape), "offset": offset})
    doc = {
        "kind": kind.name,
        "code": kind.code,
        "doc": kind.doc,
        "header": "8 bytes: magic 'KS', version u8, kind u8, count u32 little-endian",
        "itemsize": kind.dtype.itemsize,
        "fields": fields,
    }
    return json.dumps(doc, separators=(",", ":")).encode()


def json_schema_name(model: type[Message]) -> str:
    return f"{JSON_SCHEMA_PREFIX}{model.__name__}"


def part_id(session_id: str, part: int) -> str:
    """The id of part `part` (2, 3, ...) of a session: `<session-id>-p<part>`, the session id
    shortened if need be to stay a valid id (64 characters)."""
    suffix = f"-p{part}"
    return keys.check_id(f"{session_id[: 64 - len(suffix)]}{suffix}", what="session part id")


def session_path(data_dir: str | Path, *, site: str, bed: str, session_id: str) -> Path:
    """`<data>/<site>/<bed>/<session-id>.mcap` (ids checked as key chunks)."""
    keys.check_id(site, what="site")
    keys.check_id(bed, what="bed")
    keys.check_id(session_id, what="session id")
    return Path(data_dir) / site / bed / f"{session_id}.mcap"


def reprocessed_path(original: str | Path) -> Path:
    """`<dir>/<stem>.reprocessed.mcap` beside a recording (the default reprocess output)."""
    p = Path(original)
    return p.with_name(p.name.removesuffix(".mcap") + REPROCESSED_SUFFIX)
