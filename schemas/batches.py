"""Compact batch encoding for the hot path (documented in docs/encoding.md).

A batch is N samples of one stream (one sensor, one segment or one joint) as a numpy
structured array, little-endian, packed (no padding), behind an 8-byte header:

    offset  size  field
    0       2     magic b"KS"
    2       1     version (1)
    3       1     kind code (see KINDS)
    4       4     N, sample count, uint32 little-endian
    8       N*itemsize  the structured array's bytes

A per-sample pydantic object costs far more each way than a batch, which is one header check
plus a zero-copy `np.frombuffer` (docs/encoding.md), so the pipeline carries batches and only
control messages are JSON.
Units are SI: m/s², rad/s, µT, radians, nanoseconds. Quaternions are `w, x, y, z`.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from schemas.errors import BatchDecodeError

MAGIC = b"KS"
VERSION = 1
_HEADER = struct.Struct("<2sBBI")
HEADER_SIZE = _HEADER.size  # 8

# The unit-clock and host-time range every stage can compute in (int64 ns: t_us * 1000 must
# not overflow): 2^53 µs is 285 years of uptime; host times are ns since the Unix epoch.
T_US_MAX = 1 << 53
T_HOST_NS_MAX = 1 << 62  # the year 2116

# Orientation/segment flag bits.
FLAG_REST = 1  # the filter detected rest
FLAG_MAG_DIST = 2  # magnetic disturbance detected (heading held on gyro)
FLAG_DEVICE = 4  # orientation came from the unit's on-board fusion (kind Q/E)
FLAG_RESYNC = 8  # first sample after a filter reset or re-synchronisation
FLAG_CALIBRATED = 16  # segment: a static-pose calibration is applied


@dataclass(frozen=True)
class BatchKind:
    """One stream type: its code on the wire, name and numpy dtype (fields with units)."""

    code: int
    name: str
    dtype: np.dtype
    doc: str

    def empty(self, n: int) -> np.ndarray:
        return np.zeros(n, dtype=self.dtype)


def _dt(fields: list[tuple]) -> np.dtype:
    return np.dtype(fields, align=False)


IMU = BatchKind(
    1,
    "imu",
    _dt(
        [
            ("t_us", "<i8"),  # unit clock, µs since power-on
            ("t_host_ns", "<i8"),  # host receive time, ns since the Unix epoch
            ("seq", "<u4"),  # record counter
            ("acc", "<f8", (3,)),  # specific force, m/s², sensor frame
            ("gyr", "<f8", (3,)),  # angular rate, rad/s, sensor frame
            ("mag", "<f8", (3,)),  # magnetic field, µT, sensor frame
        ]
    ),
    "raw 9-DOF samples of one sensor (kind R), SI units",
)

DEVICE_QUAT = BatchKind(
    2,
    "device_quat",
    _dt(
        [
            ("t_us", "<i8"),
            ("t_host_ns", "<i8"),
            ("seq", "<u4"),
            ("quat", "<f8", (4,)),  # w, x, y, z; sensor -> ENU
        ]
    ),
    "on-board orientation of one sensor (kind Q)",
)

DEVICE_EULER = BatchKind(
    3,
    "device_euler",
    _dt(
        [
            ("t_us", "<i8"),
            ("t_host_ns", "<i8"),
            ("seq", "<u4"),
            ("euler", "<f8", (3,)),  # yaw, pitch, roll, rad; intrinsic z-y'-x'', ENU
        ]
    ),
    "on-board Euler angles of one sensor (kind E), radians",
)

ORIENTATION = BatchKind(
    4,
    "orientation",
    _dt(
        [
            ("t_us", "<i8"),  # unit clock
            ("t_ns", "<i8"),  # session clock, ns since the Unix epoch (host clock)
            ("quat", "<f8", (4,)),  # w, x, y, z; sensor -> ENU
            ("bias", "<f8", (3,)),  # gyroscope bias estimate, rad/s (0 for device data)
            ("flags", "u1"),  # FLAG_* bits
        ]
    ),
    "orientation of one sensor, from fusion or the unit",
)

SEGMENT = BatchKind(
    5,
    "segment",
    _dt(
        [
            ("t_ns", "<i8"),  # session clock
            ("quat", "<f8", (4,)),  # w, x, y, z; segment (ISB) frame -> ENU
            ("flags", "u1"),
        ]
    ),
    "orientation of one body segment of a bed",
)

JOINT = BatchKind(
    6,
    "joint",
    _dt(
        [
            ("t_ns", "<i8"),  # session clock
            ("angles", "<f8", (3,)),  # rad, in the order of the joint's motions; NaN padding
        ]
    ),
    "angles of one joint of a bed (see schemas.joints for the motions)",
)

KINDS: dict[int, BatchKind] = {
    k.code: k for k in (IMU, DEVICE_QUAT, DEVICE_EULER, ORIENTATION, SEGMENT, JOINT)
}
BY_NAME: dict[str, BatchKind] = {k.name: k for k in KINDS.values()}


def encode(kind: BatchKind, samples: np.ndarray) -> bytes:
    """Serialise a structured array of `kind.dtype` (shape (N,)) into one batch payload."""
    if samples.dtype != kind.dtype:
        samples = samples.astype(kind.dtype)
    return header(kind, len(samples)) + samples.tobytes()


def header(kind: BatchKind, n: int) -> bytes:
    """The 8 bytes before `n` samples' packed records in a batch payload."""
    return _HEADER.pack(MAGIC, VERSION, kind.code, n)


def decode(
    payload: bytes | bytearray | memoryview, expect: BatchKind | None = None
) -> tuple[BatchKind, np.ndarray]:
    """Parse one batch payload; returns the kind and a read-only structured array view.

    Raises BatchDecodeError for a wrong magic, version, kind (or not `expect`) or length.
    """
    mv = memoryview(payload)
    if len(mv) < HEADER_SIZE:
        raise BatchDecodeError(f"batch too short: {len(mv)} bytes")
    magic, version, code, n = _HEADER.unpack_from(mv)
    if magic != MAGIC:
        raise BatchDecodeError(f"bad batch magic {bytes(magic)!r}")
    if version != VERSION:
        raise BatchDecodeError(f"unsupported batch version {version}")
    kind = KINDS.get(code)
    if kind is None:
        raise BatchDecodeError(f"unknown batch kind {code}")
    if expect is not None and kind is not expect:
        raise BatchDecodeError(f"expected a {expect.name} batch, got {kind.name}")
    size = HEADER_SIZE + n * kind.dtype.itemsize
    if len(mv) != size:
        raise BatchDecodeError(
            f"{kind.name} batch of {n} samples must be {size} bytes, got {len(mv)}"
        )
    return kind, np.frombuffer(mv, dtype=kind.dtype, count=n, offset=HEADER_SIZE)


# The header as (magic + version + kind code: 4 bytes, count), for a receiver that checks one
# expected kind with a single compare: `unpack_prefix(payload) == (prefix(kind), n)`.
unpack_prefix = struct.Struct("<4sI").unpack_from


def prefix(kind: BatchKind) -> bytes:
    """The first 4 header bytes of every `kind` batch (see `unpack_prefix`)."""
    return _HEADER.pack(MAGIC, VERSION, kind.code, 0)[:4]


def peek(payload: bytes | bytearray | memoryview) -> tuple[BatchKind, int]:
    """The kind and sample count of a batch payload, checked as `decode` checks it, without
    building the array (for receivers that join many payloads' records,
    `payload[HEADER_SIZE:]`, into one array first). Raises BatchDecodeError."""
    if len(payload) < HEADER_SIZE:
        raise BatchDecodeError(f"batch too short: {len(payload)} bytes")
    magic, version, code, n = _HEADER.unpack_from(payload)
    kind = KINDS.get(code)
    if (
        kind is None
        or magic != MAGIC
        or version != VERSION
        or len(payload) != HEADER_SIZE + n * kind.dtype.itemsize
    ):
        decode(payload)  # raises with the precise reason
        raise BatchDecodeError("bad batch")  # not reached
    return kind, n


def encode_split(kind: BatchKind, samples: np.ndarray, ends: list[int]) -> list[bytes]:
    """`encode` of samples[0:ends[0]], samples[ends[0]:ends[1]], ... (ascending `ends`, the last
    = len(samples)): one copy of the array, then only bytes per payload, for a sender that
    builds many streams' batches in one array."""
    if samples.dtype != kind.dtype:
        samples = samples.astype(kind.dtype)
    raw = samples.tobytes()
    size = kind.dtype.itemsize
    pack, code = _HEADER.pack, kind.code
    out = []
    a = 0
    for e in ends:
        out.append(pack(MAGIC, VERSION, code, e - a) + raw[a * size : e * size])
        a = e
    return out


def concat(kind: BatchKind, parts: Sequence[np.ndarray | bytes]) -> np.ndarray:
    """Join batches of one kind, structured arrays or their packed records (`RawStream.records`),
    into one new writable array (an empty list gives an empty array).

    The records are joined as bytes, one copy: `np.concatenate` of structured arrays copies
    field by field and costs far more per batch (docs/benchmarks.md)."""
    if not parts:
        return kind.empty(0)
    dt = kind.dtype
    bufs = [p.astype(dt) if isinstance(p, np.ndarray) and p.dtype != dt else p for p in parts]
    try:
        raw = bytearray().join(bufs)
    except TypeError:  # a strided view has no contiguous buffer to join
        raw = bytearray().join(
            [np.ascontiguousarray(p) if isinstance(p, np.ndarray) else p for p in bufs]
        )
    return np.frombuffer(raw, dtype=dt)
