"""Viewer channels: batches -> one viewer message per sample, vectorised (pure core).

Foxglove and rerun do not know kinestream's batch encoding, so the recorder also writes:

- joints: ROS 2 `sensor_msgs/msg/JointState` (CDR), positions in radians (ROS convention),
  names = the joint's motion columns without `_deg` (`right_elbow_flexion`, ...), radians;
- raw IMU: `sensor_msgs/msg/Imu` (acc m/s², gyr rad/s, orientation unknown: covariance[0] = -1)
  and `sensor_msgs/msg/MagneticField` (tesla = µT * 1e-6);
- segments: protobuf `foxglove.FrameTransform`, parent `world` (ENU), child = segment name,
  rotation = the segment orientation, translation = a nominal body layout (below) so a 3D panel
  shows the limb as a chain rather than every frame at the origin.

CDR here is little-endian XCDR1 (`00 01 00 00`), fields aligned to their size relative to the
byte after the 4-byte encapsulation header. Every message of one topic has the same length, so
N messages are one numpy structured array filled column-wise: the encoders return them as an
(N, L) uint8 array (one message per row), which the writer appends to a chunk in one go.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from schemas.quat import to_rotation

CDR_LE = b"\x00\x01\x00\x00"

_TIME = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
_VECTOR3 = """================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""
_QUATERNION = """================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_STATE_MSGDEF = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
    "float64[] effort\n" + _TIME
)
IMU = "sensor_msgs/msg/Imu"
IMU_MSGDEF = (
    "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance\n" + _TIME + _QUATERNION + _VECTOR3
)
MAGNETIC_FIELD = "sensor_msgs/msg/MagneticField"
MAGNETIC_FIELD_MSGDEF = (
    "std_msgs/Header header\ngeometry_msgs/Vector3 magnetic_field\n"
    "float64[9] magnetic_field_covariance\n" + _TIME + _VECTOR3
)
ROS2_MSGDEFS: dict[str, str] = {
    JOINT_STATE: JOINT_STATE_MSGDEF,
    IMU: IMU_MSGDEF,
    MAGNETIC_FIELD: MAGNETIC_FIELD_MSGDEF,
}


class _CdrLayout:
    """Builds the constant bytes of a CDR message and records where the variable fields go."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE)

    @property
    def pos(self) -> int:  # offset relative to the CDR origin (after the encapsulation header)
        return len(self.buf) - 4

    def align(self, n: int) -> None:
        self.buf += b"\x00" * (-self.pos % n)

    def u32(self, v: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", v)

    def string(self, s: str) -> None:
        raw = s.encode() + b"\x00"
        self.u32(len(raw))
        self.buf += raw

    def reserve(self, n_bytes: int, *, align: int) -> int:
        """Reserve `n_bytes` of zeros aligned to `align`; returns their absolute offset."""
        self.align(align)
        at = len(self.buf)
        self.buf += b"\x00" * n_bytes
        return at


def rows(payloads: np.ndarray) -> list[bytes]:
    """(N, L) uint8 messages -> N byte strings."""
    buf, size = payloads.tobytes(), payloads.shape[1]
    return [buf[i : i + size] for i in range(0, len(buf), size)]


def _stamp(t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """builtin_interfaces/Time from ns since the epoch: (sec int32, nanosec uint32)."""
    t = np.asarray(t_ns, dtype=np.int64)
    return (t // 1_000_000_000).astype(np.int32), (t % 1_000_000_000).astype(np.uint32)


@dataclass(frozen=True)
class _Template:
    dtype: np.dtype
    record: bytes

    def fill(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(raw bytes (n*itemsize,) uint8, structured view of them): writing a field of the view
        keeps the constant bytes between fields (a structured copy would not)."""
        raw = np.frombuffer(self.record * n, dtype=np.uint8).copy()
        return raw, raw.view(self.dtype)


def _template(
    buf: bytes | bytearray, fields: dict[str, tuple[int, str, tuple[int, ...]]]
) -> _Template:
    """The record `buf` with `fields` (name: offset, format, shape) as a structured dtype."""
    names = list(fields)
    dt = np.dtype(
        {
            "names": names,
            "formats": [
                (fields[n][1], fields[n][2]) if fields[n][2] else fields[n][1] for n in names
            ],
            "offsets": [fields[n][0] for n in names],
            "itemsize": len(buf),
        }
    )
    return _Template(dt, bytes(buf))


_JS_CACHE: dict[tuple[str, ...], _Template] = {}
_FRAME_CACHE: dict[tuple[str, str], _Template] = {}


def _joint_state_template(names: tuple[str, ...]) -> _Template:
    tpl = _JS_CACHE.get(names)
    if tpl is None:
        lay = _CdrLayout()
        stamp = lay.reserve(8, align=4)
        lay.string("")  # frame_id
        lay.u32(len(names))
        for n in names:
            lay.string(n)
        lay.u32(len(names))  # position count
        pos = lay.reserve(8 * len(names), align=8)
        lay.u32(0)  # velocity: empty
        lay.u32(0)  # effort: empty
        tpl = _template(
            lay.buf,
            {
                "sec": (stamp, "<i4", ()),
                "nsec": (stamp + 4, "<u4", ()),
                "pos": (pos, "<f8", (len(names),)),
            },
        )
        _JS_CACHE[names] = tpl
    return tpl


def joint_state_cdr(
    *, t_ns: np.ndarray, positions_rad: np.ndarray, names: list[str] | tuple[str, ...]
) -> np.ndarray:
    """One CDR `sensor_msgs/msg/JointState` per sample.

    t_ns: (N,) int64 ns since the epoch (header.stamp); positions_rad: (N, k) radians;
    names: k joint names (motion columns). velocity and effort are empty.
    """
    names = tuple(names)
    pos = np.asarray(positions_rad, dtype=np.float64).reshape(len(t_ns), len(names))
    return _stamped(_joint_state_template(names), t_ns, pos=pos)


def _sensor_template(
    kind: str,
    frame_id: str,
    body_words: int,
    fields: dict[str, tuple[int, tuple[int, ...]]],
    constants: tuple[tuple[int, float], ...] = (),
) -> _Template:
    """The cached template of a ROS 2 sensor message: header (stamp, `frame_id`), then a body
    of `body_words` float64s; `fields` name -> (word, shape) in the body, `constants` (word,
    value) fixed in every message."""
    key = (kind, frame_id)
    tpl = _FRAME_CACHE.get(key)
    if tpl is None:
        lay = _CdrLayout()
        stamp = lay.reserve(8, align=4)
        lay.string(frame_id)
        body = lay.reserve(8 * body_words, align=8)
        for word, value in constants:
            lay.buf[body + 8 * word : body + 8 * word + 8] = struct.pack("<d", value)
        layout = {"sec": (stamp, "<i4", ()), "nsec": (stamp + 4, "<u4", ())}
        layout |= {name: (body + 8 * w, "<f8", shape) for name, (w, shape) in fields.items()}
        tpl = _FRAME_CACHE[key] = _template(lay.buf, layout)
    return tpl


def _stamped(tpl: _Template, t_ns: np.ndarray, **values: np.ndarray) -> np.ndarray:
    """One message of `tpl` per sample (N, itemsize) uint8: header.stamp from `t_ns` (N,) ns,
    the named fields from `values`."""
    raw, arr = tpl.fill(len(t_ns))
    arr["sec"], arr["nsec"] = _stamp(t_ns)
    for name, v in values.items():
        arr[name] = v
    return raw.reshape(len(t_ns), tpl.dtype.itemsize)


def _bounds(counts) -> np.ndarray:
    """Stream i's rows of a concatenation: [ends[i] - counts[i], ends[i]) (ends returned)."""
    return np.cumsum(np.asarray(counts, dtype=np.int64))


def _stamped_streams(
    tpls: list[_Template], counts, t_ns: np.ndarray, **values: np.ndarray
) -> list[np.ndarray]:
    """`_stamped` of several streams at once: stream i is the next counts[i] rows of `t_ns`
    and `values`, of template tpls[i]; returns each one's (counts[i], itemsize) messages.
    Streams whose templates share a layout (the same fields at the same offsets: e.g. frame
    ids of similar length) are filled in one go, their constant bytes repeated per row."""
    ends = _bounds(counts)
    out: list[np.ndarray] = [np.empty((0, 0), np.uint8)] * len(tpls)
    groups: dict[np.dtype, list[int]] = {}
    for i, tpl in enumerate(tpls):
        groups.setdefault(tpl.dtype, []).append(i)
    for dt, idx in groups.items():
        n = np.asarray([counts[i] for i in idx], dtype=np.int64)
        if len(idx) == len(tpls):
            sel: slice | np.ndarray = slice(None)
        else:
            sel = np.concatenate([np.arange(ends[i] - counts[i], ends[i]) for i in idx])
        consts = b"".join(tpls[i].record for i in idx)
        raw = np.repeat(np.frombuffer(consts, np.uint8).reshape(len(idx), dt.itemsize), n, 0)
        arr = raw.reshape(-1).view(dt)  # writing a field keeps the constant bytes around it
        arr["sec"], arr["nsec"] = _stamp(t_ns[sel])
        for name, v in values.items():
            arr[name] = v[sel]
        for i, rows in zip(idx, np.split(raw, np.cumsum(n)[:-1]), strict=True):
            out[i] = rows
    return out


def imu_cdr_streams(
    *, t_ns: np.ndarray, acc: np.ndarray, gyr: np.ndarray, frame_ids: list[str], counts
) -> list[np.ndarray]:
    """`imu_cdr` of several streams at once: stream i is the next counts[i] samples of the
    arrays, of frame frame_ids[i]; returns each one's (counts[i], L) messages."""
    tpls = [_imu_template(f) for f in frame_ids]
    return _stamped_streams(tpls, counts, np.asarray(t_ns), gyr=gyr, acc=acc)


def magnetic_field_cdr_streams(
    *, t_ns: np.ndarray, mag_ut: np.ndarray, frame_ids: list[str], counts
) -> list[np.ndarray]:
    """`magnetic_field_cdr` of several streams at once (as `imu_cdr_streams`)."""
    tpls = [_mag_template(f) for f in frame_ids]
    tesla = np.asarray(mag_ut, dtype=np.float64) * 1e-6
    return _stamped_streams(tpls, counts, np.asarray(t_ns), mag=tesla)


def joint_state_cdr_streams(
    *, t_ns: np.ndarray, angles: np.ndarray, names: list[tuple[str, ...]], counts
) -> list[np.ndarray]:
    """`joint_state_cdr` of several streams at once: stream i is the next counts[i] samples,
    its positions the first len(names[i]) columns of `angles` (N, k) radians."""
    ends, out = _bounds(counts), []
    tpls = [_joint_state_template(tuple(n)) for n in names]
    by_names: dict[tuple[str, ...], list[int]] = {}
    for i, n in enumerate(names):
        by_names.setdefault(tuple(n), []).append(i)
    out = [np.empty((0, 0), np.uint8)] * len(names)
    for n, idx in by_names.items():  # one width of positions per set of names
        sel = np.concatenate([np.arange(ends[i] - counts[i], ends[i]) for i in idx])
        pos = np.asarray(angles[sel, : len(n)], dtype=np.float64)
        rows = _stamped_streams([tpls[i] for i in idx], [counts[i] for i in idx],
                                np.asarray(t_ns)[sel], pos=pos)  # fmt: skip
        for i, r in zip(idx, rows, strict=True):
            out[i] = r
    return out


def imu_cdr(*, t_ns: np.ndarray, acc: np.ndarray, gyr: np.ndarray, frame_id: str) -> np.ndarray:
    """One CDR `sensor_msgs/msg/Imu` per sample.

    t_ns: (N,) ns; acc: (N, 3) m/s² (linear_acceleration); gyr: (N, 3) rad/s (angular_velocity);
    covariances 0 (unknown), orientation flagged absent.
    """
    return _stamped(_imu_template(frame_id), t_ns, gyr=gyr, acc=acc)


def _imu_template(frame_id: str) -> _Template:
    # 37 float64s: orientation (x y z w) = (0 0 0 1) and orientation_covariance[0] = -1 ("no
    # orientation"), angular_velocity at 13, linear_acceleration at 25.
    return _sensor_template(
        "imu", frame_id, 37, {"gyr": (13, (3,)), "acc": (25, (3,))}, ((3, 1.0), (4, -1.0))
    )


def _mag_template(frame_id: str) -> _Template:
    return _sensor_template("mag", frame_id, 12, {"mag": (0, (3,))})


def magnetic_field_cdr(*, t_ns: np.ndarray, mag_ut: np.ndarray, frame_id: str) -> np.ndarray:
    """One CDR `sensor_msgs/msg/MagneticField` per sample. mag_ut: (N, 3) µT -> tesla."""
    return _stamped(_mag_template(frame_id), t_ns, mag=np.asarray(mag_ut, dtype=np.float64) * 1e-6)


_VARINT_STEPS = np.array([1 << (7 * k) for k in range(1, 9)], dtype=np.int64)


def _varint_len(v: np.ndarray) -> np.ndarray:
    """(N,) int64 -> the length of each one's base-128 varint (1 for negatives, as written)."""
    return np.searchsorted(_VARINT_STEPS, v, side="right") + 1


def _varint(v: np.ndarray, k: int, lengths: np.ndarray | None = None) -> np.ndarray:
    """(N,) non-negative ints -> (N, k) uint8, the canonical k-byte base-128 varints; with
    `lengths` (N,) each row's varint is its first lengths[i] bytes (the rest are padding)."""
    b = ((v[:, None] >> (7 * np.arange(k, dtype=np.int64))) & 0x7F).astype(np.uint8)
    if lengths is None:
        b[:, :-1] |= 0x80
    else:
        b |= np.where(np.arange(k) < (lengths[:, None] - 1), 0x80, 0).astype(np.uint8)
    return b


_FT_CACHE: dict[tuple[str, str, int, int], _Template] = {}


def _ft_template(parent: str, child: str, ks: int, kn: int) -> _Template:
    """FrameTransform wire layout with every field present (explicit zeros are valid proto3),
    so that only the timestamp varints change length: one template per (ks, kn)."""
    key = (parent, child, ks, kn)
    tpl = _FT_CACHE.get(key)
    if tpl is None:
        pb, cb = parent.encode(), child.encode()
        if len(pb) > 127 or len(cb) > 127:
            raise ValueError("frame ids longer than 127 bytes are not supported")
        buf = bytearray([0x0A, 2 + ks + kn, 0x08])  # 1: timestamp {1: seconds, 2: nanos}
        sec = len(buf)
        buf += bytes(ks) + b"\x10"
        nsec = len(buf)
        buf += bytes(kn)
        buf += bytes([0x12, len(pb)]) + pb + bytes([0x1A, len(cb)]) + cb  # 2, 3: frame ids
        fields = {"sec": (sec, "u1", (ks,)), "nsec": (nsec, "u1", (kn,))}
        buf += bytes([0x22, 27])  # 4: translation {1: x, 2: y, 3: z} as fixed64 doubles
        for i, name in enumerate(("tx", "ty", "tz")):
            buf.append(0x09 + 8 * i)
            fields[name] = (len(buf), "<f8", ())
            buf += bytes(8)
        buf += bytes([0x2A, 36])  # 5: rotation {1: x, 2: y, 3: z, 4: w}
        for i, name in enumerate(("qx", "qy", "qz", "qw")):
            buf.append(0x09 + 8 * i)
            fields[name] = (len(buf), "<f8", ())
            buf += bytes(8)
        tpl = _FT_CACHE[key] = _template(buf, fields)
    return tpl


def frame_transforms_packed(
    *,
    t_ns: np.ndarray,
    quat_wxyz: np.ndarray,
    translation_m: np.ndarray,
    parent: str,
    child: str,
) -> tuple[np.ndarray, np.ndarray]:
    """One serialised `foxglove.FrameTransform` per sample, vectorised.

    t_ns: (N,) ns; quat_wxyz: (N, 4) child -> parent rotation, w x y z; translation_m: (N, 3)
    or (3,) metres, child origin in the parent frame. Returns (bytes of all messages
    concatenated in sample order, (N,) uint8, and their sizes (N,) int64)."""
    rows, keep = frame_transforms_rows(
        t_ns=t_ns, quat_wxyz=quat_wxyz, translation_m=translation_m, parent=parent, child=child
    )
    return rows[keep], keep.sum(axis=1)


def frame_transforms_rows(
    *,
    t_ns: np.ndarray,
    quat_wxyz: np.ndarray,
    translation_m: np.ndarray,
    parent: str,
    child: str,
) -> tuple[np.ndarray, np.ndarray]:
    """The messages of `frame_transforms_packed` as (rows (N, L) uint8, keep (N, L) bool):
    message i is the bytes of rows[i] where keep[i] (what `SessionWriter.write_many` takes
    without a copy of its own)."""
    n = len(t_ns)
    t = np.asarray(t_ns, dtype=np.int64)
    sec, nsec = t // 1_000_000_000, t % 1_000_000_000
    q = np.asarray(quat_wxyz, dtype=np.float64).reshape(n, 4)
    tr = np.broadcast_to(np.asarray(translation_m, dtype=np.float64), (n, 3))
    ks, kn = _varint_len(sec), _varint_len(nsec)
    # Every message is the head [0x0A, len, 0x08, seconds varint, 0x10, nanos varint] and a
    # tail of fixed size (frame ids, translation, rotation): rows of the longest head plus the
    # tail, of which each message keeps its own varints' bytes (one boolean mask, row order).
    tpl = _ft_template(parent, child, 5, 5)  # the tail at the end of the 5+5-byte layout
    raw, arr = tpl.fill(n)
    arr["tx"], arr["ty"], arr["tz"] = tr[:, 0], tr[:, 1], tr[:, 2]
    arr["qw"], arr["qx"], arr["qy"], arr["qz"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    rows = raw.reshape(n, tpl.dtype.itemsize)
    rows[:, 1] = 2 + ks + kn
    rows[:, 3:8] = _varint(sec, 5, ks)
    rows[:, 9:14] = _varint(nsec, 5, kn)
    keep = np.ones(rows.shape, dtype=bool)
    j = np.arange(5)
    keep[:, 3:8] = j < ks[:, None]
    keep[:, 9:14] = j < kn[:, None]
    return rows, keep


def frame_transforms_streams(
    *,
    t_ns: np.ndarray,
    quat_wxyz: np.ndarray,
    translation_m: np.ndarray,
    parent: str,
    children: list[str],
    counts,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`frame_transforms_rows` of several streams at once: stream i is the next counts[i]
    samples of the arrays (translation_m (N, 3)), child frame children[i]; one pass per child
    frame (rows of one child share a layout)."""
    ends = _bounds(counts)
    by_child: dict[str, list[int]] = {}
    for i, c in enumerate(children):
        by_child.setdefault(c, []).append(i)
    out: list[tuple[np.ndarray, np.ndarray]] = [(np.empty((0, 0), np.uint8),) * 2] * len(counts)
    for child, idx in by_child.items():
        sel = np.concatenate([np.arange(ends[i] - counts[i], ends[i]) for i in idx])
        rows, keep = frame_transforms_rows(t_ns=t_ns[sel], quat_wxyz=quat_wxyz[sel],
                                           translation_m=translation_m[sel], parent=parent,
                                           child=child)  # fmt: skip
        cuts = np.cumsum([counts[i] for i in idx])[:-1]
        for i, r, k in zip(idx, np.split(rows, cuts), np.split(keep, cuts), strict=True):
            out[i] = (r, k)
    return out


def split_packed(flat: np.ndarray, sizes: np.ndarray) -> list[bytes]:
    """(concatenated bytes, sizes) -> one byte string per message."""
    buf = flat.tobytes()
    ends = np.cumsum(sizes).tolist()
    return [buf[a:b] for a, b in zip([0, *ends[:-1]], ends, strict=True)]


# --- nominal body layout for the 3D view ----------------------------------------------------------
# Segment lengths in metres (adult, rounded from anthropometric tables); only for display.
SEGMENT_LENGTH_M: dict[str, float] = {
    "head": 0.20,
    "thorax": 0.45,
    "pelvis": 0.10,
    "upper_arm": 0.30,
    "forearm": 0.26,
    "hand": 0.09,
    "thigh": 0.42,
    "shank": 0.41,
    "foot": 0.20,
}
# Where a root segment's origin sits in ENU when no parent is present (person facing east).
_ROOT_M: dict[str, tuple[float, float, float]] = {
    "thorax": (0.0, 0.0, 1.40),  # origin at the shoulder line, centre
    "pelvis": (0.0, 0.0, 0.95),  # origin at the hip line, centre
    "head": (0.0, 0.0, 1.50),
}
_SHOULDER_HALF_M = 0.18
_HIP_HALF_M = 0.09


def _base(segment: str) -> tuple[str, str]:
    for side in ("right", "left"):
        if segment.startswith(side + "_"):
            return side, segment[len(side) + 1 :]
    return "", segment


def _parent_link(segment: str) -> tuple[str, np.ndarray] | None:
    """(parent segment, this segment's origin in the parent's frame, metres) or None for roots.

    Segment frames (ISB): Y points proximal, so a distal segment hangs at -Y of its parent;
    Z points right, so the right shoulder/hip is at +Z of thorax/pelvis."""
    side, base = _base(segment)
    sz = 1.0 if side == "right" else -1.0
    if base == "upper_arm":
        return "thorax", np.array([0.0, 0.0, sz * _SHOULDER_HALF_M])
    if base == "thigh":
        return "pelvis", np.array([0.0, -SEGMENT_LENGTH_M["pelvis"], sz * _HIP_HALF_M])
    if base == "head":
        return "thorax", np.array([0.0, 0.05, 0.0])
    chain = {"forearm": "upper_arm", "hand": "forearm", "shank": "thigh", "foot": "shank"}
    if base in chain:
        parent = f"{side}_{chain[base]}"
        return parent, np.array([0.0, -SEGMENT_LENGTH_M[chain[base]], 0.0])
    return None


def _root_position(segment: str) -> np.ndarray:
    side, base = _base(segment)
    if base in _ROOT_M:
        return np.array(_ROOT_M[base])
    # A limb without its proximal segment: hang it where it would attach (facing east, so the
    # right side is south, -Y in ENU).
    sy = -1.0 if side == "right" else 1.0
    if base in ("upper_arm", "forearm", "hand"):
        return np.array([0.0, sy * _SHOULDER_HALF_M, _ROOT_M["thorax"][2]])
    return np.array([0.0, sy * _HIP_HALF_M, _ROOT_M["pelvis"][2] - SEGMENT_LENGTH_M["pelvis"]])


_DEPTH = {"thorax": 0, "pelvis": 0, "head": 1, "upper_arm": 1, "thigh": 1, "forearm": 2}
_DEPTH |= {"shank": 2, "hand": 3, "foot": 3}


@dataclass
class SegmentLayout:
    """Places each segment's origin in the chain from its parent's orientation at each sample.

    Keeps the last sample (time, orientation, origin) of every segment between calls, so a
    child sample before its parent's first new sample uses the parent's previous one."""

    last: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)

    def origins(self, streams: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
        """streams: segment -> (t_ns (N,), quat w x y z (N, 4)) -> segment -> origin (N, 3) m."""
        prev = dict(self.last)
        seen: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        out: dict[str, np.ndarray] = {}
        for seg in sorted(streams, key=lambda s: _DEPTH.get(_base(s)[1], 9)):
            t, q = streams[seg]
            t = np.asarray(t, dtype=np.int64)
            org = np.broadcast_to(_root_position(seg), (len(t), 3)).copy()
            link = _parent_link(seg)
            if link is not None and len(t):
                parent, offset = link
                parts = [x for x in (prev.get(parent), seen.get(parent)) if x is not None]
                if parts:
                    pt = np.concatenate([p[0] for p in parts])
                    pq = np.concatenate([p[1] for p in parts])
                    po = np.concatenate([p[2] for p in parts])
                    i = np.clip(np.searchsorted(pt, t, side="right") - 1, 0, len(pt) - 1)
                    org = po[i] + to_rotation(pq[i]).apply(offset)
            seen[seg] = (t, np.asarray(q, dtype=np.float64), org)
            out[seg] = org
            if len(t):
                self.last[seg] = (t[-1:], seen[seg][1][-1:], org[-1:])
        return out

    def origin(self, segment: str) -> np.ndarray:
        """Where `segment` would sit now, from its parents' last samples (ENU metres)."""
        link = _parent_link(segment)
        if link is None:
            return _root_position(segment)
        parent, offset = link
        p = self.last.get(parent)
        if p is None:
            return _root_position(segment)
        return p[2][-1] + to_rotation(p[1][-1]).apply(offset)


def decimate_mask(n: int, *, start: int, every: int) -> np.ndarray:
    """Keep one sample in `every` across consecutive batches; `start` = samples seen before."""
    if every <= 1:
        return np.ones(n, dtype=bool)
    return (start + np.arange(n)) % every == 0


def rate_mask(t_ns: np.ndarray, *, period_ns: int, last_bucket: int) -> tuple[np.ndarray, int]:
    """Keep the first sample of each `period_ns` time bucket (t_ns (N,) ns) that is newer than
    every bucket kept before (`last_bucket`, -1 at first); returns the mask and the newest
    bucket. Buckets of the session clock, so every segment of a bed keeps the same instants."""
    b = np.asarray(t_ns, dtype=np.int64) // period_ns
    before = np.maximum.accumulate(np.concatenate([[last_bucket], b]))[:-1]
    keep = b > before
    return keep, int(max(last_bucket, int(b.max()) if len(b) else last_bucket))


def rate_masks(
    t_ns: np.ndarray, counts, *, period_ns: int, last_buckets: list[int]
) -> tuple[np.ndarray, list[int]]:
    """`rate_mask` of several streams at once: stream i is the next counts[i] (>= 1) of `t_ns`
    with its newest kept bucket last_buckets[i]; returns the mask of them all and each one's
    newest bucket. (Each stream's buckets are lifted into a range of their own, so one running
    maximum serves them all.)"""
    n = np.asarray(counts, dtype=np.int64)
    b = np.asarray(t_ns, dtype=np.int64) // period_ns
    # |b| < 2**63 / period < 2**44 for periods >= 1 ms (viewer_rate_hz <= 1000): streams
    # 2**45 apart stay apart, and inside int64 for < 2**18 streams.
    lift = np.repeat(np.arange(len(n), dtype=np.int64) << 45, n)
    starts = np.cumsum(n) - n
    lifted = b + lift
    # Each stream's rows after its `last`: the running maximum before a row is then its
    # stream's rate_mask `before` (lifted): every earlier stream's values are below.
    last = np.asarray(last_buckets, dtype=np.int64) + lift[starts]
    seq = np.insert(lifted, starts, last)
    rowpos = np.arange(len(b)) + np.repeat(np.arange(1, len(n) + 1), n)
    keep = lifted > np.maximum.accumulate(seq)[rowpos - 1]
    last -= lift[starts]
    newest = np.maximum(np.maximum.reduceat(b, starts), last)
    return keep, newest.tolist()
