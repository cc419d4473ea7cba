"""IMC1 datagram parser (shared/protocol/imocap-udp-v1.md), pure: bytes in, numpy batches out.

`parse_datagrams` takes every datagram of one receive drain and returns the accepted records
grouped per (unit, sensor, kind) as structured arrays of the `schemas.batches` dtypes, in SI
units (m/s², rad/s, µT, rad), plus rejections counted by reason (`REASONS`). A bad record never
spoils the good ones beside it; a datagram over 1472 bytes is rejected whole.

Speed: a large drain of good kind-R records (a busy clinic's) is checked and converted as one
byte buffer with numpy (`_bulk`); any other drain goes datagram by datagram (`parse_lines`,
the reference): a datagram whose every record matches one compiled regex is handled in C
(`findall`), then all records of the drain are converted at once (numpy); only a datagram
holding a bad or non-ASCII record falls back to the line-by-line path, which names each
record's fault.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field, replace
from itertools import pairwise

import numpy as np

from schemas.batches import DEVICE_EULER, DEVICE_QUAT, IMU, T_US_MAX, BatchKind
from schemas.errors import KinestreamError
from schemas.keys import SENSOR_MAX, UNIT_PATTERN

MAX_DATAGRAM = 1472  # bytes: one Ethernet frame
G = 9.80665  # m/s² per g (standard gravity)
DEG = math.pi / 180.0
MAGIC = "IMC1"
SEQ_MAX = 2**32 - 1
T_US_WIRE_MAX = 2**63 - 1  # the datasheet's range of t_us
# ... but ingest accepts t_us up to `schemas.batches.T_US_MAX` = 2^53 µs only (285 years of
# uptime, so no real unit gets near it): beyond, downstream clock arithmetic breaks (fusion
# works in int64 ns, and t_us * 1000 overflows from ~9.2e15 µs), and float64 (2^53) no longer
# holds every µs. Checked here, once, at the boundary: such records are rejected as `bad_t_us`.

# Physically plausible ranges (MPU-9250 full scale), inclusive, in the wire units.
ACC_MAX_G = 16.0
GYR_MAX_DPS = 2000.0
MAG_MAX_UT = 4900.0  # AK8963 full scale is ±4912 µT
QUAT_NORM_TOL = 1e-3
YAW_MAX_DEG = 360.0
PITCH_MAX_DEG = 90.0
ROLL_MAX_DEG = 360.0

# Rejection reasons, in the order a record is checked (the first broken rule names it).
REASONS: tuple[str, ...] = (
    "oversize",  # the datagram is longer than 1472 bytes: all its records
    "non_ascii",  # a byte outside 0x00-0x7F
    "empty",  # nothing between two separators
    "bad_magic",  # first field is not IMC1
    "field_count",  # too few header fields, or wrong number of values for the kind
    "bad_unit",  # not 1-32 of A-Z a-z 0-9 _ - (schemas.keys.UNIT_PATTERN)
    "bad_sensor",  # not an integer 0..15
    "bad_seq",  # not an integer 0..2^32-1
    "bad_t_us",  # not an integer 0..2^53 (the wire allows up to 2^63-1: see T_US_MAX)
    "bad_kind",  # not one of R Q E S
    "bad_number",  # not a finite decimal number (nan, inf, empty, hex, _, spaces, overflow)
    "bad_status",  # an S value that is not key=value
    "out_of_range",  # R beyond full scale, E beyond its angle range
    "quat_norm",  # Q with |norm - 1| > 1e-3
)


SOURCE_REASON = "source_not_allowed"  # a datagram from outside `allow_sources`: all its records


class IngestError(KinestreamError, ValueError):
    """Invalid arguments to the ingest cores (never raised for bad input data)."""


KIND_BATCH: dict[str, BatchKind] = {"R": IMU, "Q": DEVICE_QUAT, "E": DEVICE_EULER}
N_VALUES: dict[str, int] = {"R": 9, "Q": 4, "E": 3}

# --- the record grammar ---------------------------------------------------------------------
_UNIT = UNIT_PATTERN
_SENSOR = r"[0-9]{1,5}"  # range-checked after conversion
_SEQ = r"[0-9]{1,10}"  # fits int64; range-checked after conversion
_T_US = r"[0-9]{1,19}"  # fits uint64; range-checked after conversion
# A value: only the characters of a decimal number (no letters but e/E, so no nan/inf/hex, no
# "_" or spaces); whether it is *one* well-formed number is float()'s verdict afterwards.
_NUM = r"[-+.0-9eE]+"
_PAIR_KEY = r"[A-Za-z0-9_.-]{1,32}"
_PAIR_VAL = r"[!-+\--<>-~]{0,64}"  # printable ASCII except space , =
_PAIR = rf"{_PAIR_KEY}={_PAIR_VAL}"


def _values(n: int) -> str:
    return rf"(?:{_NUM},){{{n - 1}}}{_NUM}"


_BODY = (
    rf"IMC1,({_UNIT}),({_SENSOR}),({_SEQ}),({_T_US}),"
    rf"(?:R,({_values(9)})|Q,({_values(4)})|E,({_values(3)})|S,((?:{_PAIR},)*{_PAIR}))\r?"
)
# Groups: 1 unit, 2 sensor, 3 seq, 4 t_us, 5 R values, 6 Q values, 7 E values, 8 S pairs.
_DATAGRAM_RE = re.compile(rf"^{_BODY}$", re.MULTILINE | re.ASCII)
_RECORD_RE = re.compile(_BODY, re.ASCII)

_UNIT_RE = re.compile(_UNIT, re.ASCII)
_SENSOR_RE = re.compile(_SENSOR, re.ASCII)
_SEQ_RE = re.compile(_SEQ, re.ASCII)
_T_US_RE = re.compile(_T_US, re.ASCII)


@dataclass(frozen=True)
class StatusRecord:
    """One accepted kind-S record (informational `key=value` pairs)."""

    unit: str
    sensor: int
    seq: int
    t_us: int
    t_host_ns: int
    fields: dict[str, str]
    index: int  # arrival position in the drain (see `Parsed.order`)
    stream: int = -1  # index of (unit, sensor) in `Parsed.streams`


@dataclass(frozen=True)
class Column:
    """The accepted samples of one data kind in a drain, in arrival order: `samples` (N,) of
    the kind's batch dtype, `stream` (N,) int64 index into `Parsed.streams`, `pos` (N,) int64
    arrival position."""

    samples: np.ndarray
    stream: np.ndarray
    pos: np.ndarray

    def select(self, mask: np.ndarray) -> Column:
        return Column(self.samples[mask], self.stream[mask], self.pos[mask])


@dataclass
class Parsed:
    """The outcome of parsing one drain of datagrams.

    `streams`: the (unit, sensor) pairs with accepted records, first-seen order; `columns`:
    kind R/Q/E -> `Column` (SI units, arrival order); `status`: the S records. `batches` and
    `order` give the same per stream. `records`: records seen (accepted + rejected);
    `rejected`: reason -> count; `examples`: reason -> (datagram index, first offending record).
    """

    streams: list[tuple[str, int]] = field(default_factory=list)
    columns: dict[str, Column] = field(default_factory=dict)
    status: list[StatusRecord] = field(default_factory=list)
    datagrams: int = 0
    oversize_datagrams: int = 0
    records: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    examples: dict[str, tuple[int, str]] = field(default_factory=dict)

    @property
    def accepted(self) -> int:
        return sum(len(c.stream) for c in self.columns.values()) + len(self.status)

    def groups(self) -> Iterator[tuple[tuple[str, int, str], np.ndarray, np.ndarray]]:
        """((unit, sensor, kind), samples, arrival positions) per stream and data kind, in
        arrival order within each; streams in first-seen order within each kind."""
        for kind, col in self.columns.items():
            n = len(col.stream)
            if not n:
                continue
            code = col.stream
            if n == 1 or (code[0] == code).all():
                yield (*self.streams[int(code[0])], kind), col.samples, col.pos
                continue
            order = np.argsort(code, kind="stable")  # stable: arrival order within a stream
            sc = code[order]
            cut = np.flatnonzero(sc[1:] != sc[:-1]) + 1
            bounds = [0, *cut.tolist(), n]
            firsts = sc[bounds[:-1]]
            # First-seen order of the streams = order of their first arrival position.
            seen = np.argsort(col.pos[order][bounds[:-1]], kind="stable")
            samples, pos = col.samples[order], col.pos[order]
            for g in seen.tolist():
                a, b = bounds[g], bounds[g + 1]
                yield (*self.streams[int(firsts[g])], kind), samples[a:b], pos[a:b]

    def stream_records(self) -> Iterator[tuple[str, int, str, bytes, int]]:
        """(unit, sensor, kind, packed samples, count) per stream and kind, as `groups()`
        orders them (for the bundle: one sort and one copy per kind, not per stream)."""
        for kind, col in self.columns.items():
            n = len(col.stream)
            if not n:
                continue
            code = col.stream
            size = col.samples.dtype.itemsize
            cl = code.tolist() if n <= 64 else None  # small: plain Python tests are cheaper
            if cl is not None:
                one = cl.count(cl[0]) == n
                each = not one and all(a < b for a, b in pairwise(cl))
            else:
                one = bool((code[0] == code).all())
                each = not one and bool((code[1:] > code[:-1]).all())
            if one:
                yield (*self.streams[int(code[0])], kind, col.samples.tobytes(), n)
                continue
            if each:  # one record per stream (a small drain's usual shape): as is
                raw, streams = col.samples.tobytes(), self.streams
                for i, c in enumerate(code.tolist() if cl is None else cl):
                    yield (*streams[c], kind, raw[i * size : (i + 1) * size], 1)
                continue
            order = np.argsort(code, kind="stable")
            sc = code[order]
            cut = np.flatnonzero(sc[1:] != sc[:-1]) + 1
            bounds = [0, *cut.tolist(), n]
            firsts = sc[bounds[:-1]].tolist()
            raw = col.samples[order].tobytes()
            # Streams in first-seen order = the order of their first arrival.
            seen = np.argsort(col.pos[order][bounds[:-1]], kind="stable").tolist()
            streams = self.streams
            for g in seen:
                a, b = bounds[g], bounds[g + 1]
                yield (*streams[firsts[g]], kind, raw[a * size : b * size], b - a)

    @property
    def batches(self) -> dict[tuple[str, int, str], np.ndarray]:
        """(unit, sensor, kind) -> structured array (N,) of `KIND_BATCH[kind].dtype`."""
        return {key: arr for key, arr, _ in self.groups()}

    @property
    def order(self) -> dict[tuple[str, int, str], np.ndarray]:
        """(unit, sensor, kind) -> (N,) int64 arrival position of each sample in the drain
        (status records share the numbering): one sensor's kinds can be put back in wire
        order."""
        return {key: pos for key, _, pos in self.groups()}

    def reject(self, reason: str, example: str | bytes, *, datagram: int, n: int = 1) -> None:
        self.rejected[reason] += n
        if reason not in self.examples:
            if isinstance(example, bytes):
                example = example[:120].decode("ascii", "backslashreplace")
            self.examples[reason] = (datagram, example[:120])

    def refuse_streams(self, reasons: dict[int, str]) -> None:
        """Reject every record of the streams `reasons` names (index -> reason)."""
        for kind, col in list(self.columns.items()):
            hit = np.isin(col.stream, list(reasons))
            if not hit.any():
                continue
            for i in np.unique(col.stream[hit]).tolist():
                unit, sensor = self.streams[i]
                n = int((col.stream == i).sum())
                self.reject(reasons[i], f"unit {unit} sensor {sensor}", datagram=-1, n=n)
            self.columns[kind] = col.select(~hit)
        if any(r.stream in reasons for r in self.status):
            for r in self.status:
                if r.stream in reasons:
                    self.reject(reasons[r.stream], f"unit {r.unit} sensor {r.sensor}", datagram=-1)
            self.status = [r for r in self.status if r.stream not in reasons]


# A record that passed the grammar: (unit, sensor, seq, t_us, r, q, e, s) strings, as findall
# returns them; `dg` lists, per row, the index of its datagram in the drain.
_Row = tuple[str, str, str, str, str, str, str, str]


def diagnose(line: str) -> str:
    """The rejection reason of one ASCII record (without separator) that fails the grammar."""
    if line.endswith("\r"):
        line = line[:-1]
    if not line:
        return "empty"
    f = line.split(",")
    if f[0] != MAGIC:
        return "bad_magic"
    if len(f) < 7:
        return "field_count"
    if not _UNIT_RE.fullmatch(f[1]):
        return "bad_unit"
    for value, pattern, limit, reason in (
        (f[2], _SENSOR_RE, SENSOR_MAX, "bad_sensor"),
        (f[3], _SEQ_RE, SEQ_MAX, "bad_seq"),
        (f[4], _T_US_RE, T_US_MAX, "bad_t_us"),
    ):
        if not pattern.fullmatch(value) or int(value) > limit:
            return reason
    kind = f[5]
    if kind == "S":
        return "bad_status"  # the grammar failed, so some pair is not key=value
    if kind not in N_VALUES:
        return "bad_kind"
    if len(f) - 6 != N_VALUES[kind]:
        return "field_count"
    return "bad_number"  # the grammar failed on a value


def _lines(data: bytes) -> list[bytes]:
    """The records of a datagram: split on \\n; one trailing \\n ends the last record."""
    if data.endswith(b"\n"):
        data = data[:-1]
    return data.split(b"\n")


def count_records(data: bytes) -> int:
    """How many records a datagram holds (an empty datagram is one empty record)."""
    nl = data.count(b"\n")
    return nl if data.endswith(b"\n") else nl + 1


def _slow(data: bytes, d: int, rows: list[_Row], dg: list[int], out: Parsed) -> None:
    """Line by line: keep every record that matches the grammar, name the fault of the rest."""
    for raw in _lines(data):
        if not raw.isascii():
            out.reject("non_ascii", raw, datagram=d)
            continue
        line = raw.decode("ascii")
        m = _RECORD_RE.fullmatch(line)
        if m is None:
            out.reject(diagnose(line), line, datagram=d)
            continue
        rows.append(m.groups(""))  # type: ignore[arg-type]
        dg.append(d)


def parse_datagram(data: bytes, *, t_host_ns: int = 0) -> Parsed:
    """Parse one datagram; `t_host_ns` its host receive time (ns since the Unix epoch)."""
    return parse_datagrams([data], t_host_ns=[t_host_ns])


def parse_datagrams(
    datagrams: Sequence[bytes], *, t_host_ns: Sequence[int], blocked: Collection[int] = ()
) -> Parsed:
    """Parse the datagrams of one drain, in arrival order.

    `t_host_ns` (len(datagrams),): host receive time of each datagram, ns since the Unix epoch;
    every record of a datagram carries it. `blocked`: indices of datagrams from senders outside
    the allowed networks: rejected whole (every record counted) as `source_not_allowed`.
    """
    if len(t_host_ns) != len(datagrams):
        raise IngestError("one t_host_ns per datagram")
    if not blocked and len(datagrams) >= BULK_MIN_DATAGRAMS:  # a large drain: see _bulk
        bulk = _bulk(datagrams, t_host_ns)
        if bulk is not None:
            return bulk
    return parse_lines(datagrams, t_host_ns=t_host_ns, blocked=blocked)


def parse_lines(
    datagrams: Sequence[bytes], *, t_host_ns: Sequence[int], blocked: Collection[int] = ()
) -> Parsed:
    """`parse_datagrams` datagram by datagram (the reference the bulk path must equal)."""
    out = Parsed(datagrams=len(datagrams))
    rows: list[_Row] = []
    dg: list[int] = []
    for d, data in enumerate(datagrams):
        n_lines = count_records(data)
        out.records += n_lines
        if blocked and d in blocked:
            out.reject(SOURCE_REASON, data, datagram=d, n=n_lines)
            continue
        if len(data) > MAX_DATAGRAM:
            out.oversize_datagrams += 1
            out.reject("oversize", data, datagram=d, n=n_lines)
            continue
        if data.isascii():
            text = data.decode("ascii")
            if text.endswith("\n"):
                text = text[:-1]
            found = _DATAGRAM_RE.findall(text)
            # A match spans exactly one whole line, so equal counts mean every line matched.
            if len(found) == n_lines:
                rows.extend(found)
                dg.extend([d] * n_lines)
                continue
        _slow(data, d, rows, dg, out)
    if rows:
        _convert(rows, dg, t_host_ns, out)
    return out


def _compact(out: Parsed) -> None:
    """Keep in `out.streams` only the streams with accepted records (renumbered)."""
    used = [c.stream for c in out.columns.values()]
    if out.status:
        used.append(np.array([r.stream for r in out.status], dtype=np.int64))
    present = np.unique(np.concatenate(used)) if used else np.zeros(0, np.int64)
    if len(present) == len(out.streams):
        return
    remap = np.full(len(out.streams), -1, dtype=np.int64)
    remap[present] = np.arange(len(present))
    out.streams = [out.streams[i] for i in present.tolist()]
    for kind, col in out.columns.items():
        out.columns[kind] = Column(col.samples, remap[col.stream], col.pos)
    out.status = [replace(r, stream=int(remap[r.stream])) for r in out.status]


# Per-value limits in wire units (|v| <= limit), one row per data kind.
_LIMITS: dict[str, np.ndarray] = {
    "R": np.array([ACC_MAX_G] * 3 + [GYR_MAX_DPS] * 3 + [MAG_MAX_UT] * 3),
    "E": np.array([YAW_MAX_DEG, PITCH_MAX_DEG, ROLL_MAX_DEG]),
}


def _header_faults(rows: list[_Row], dg: list[int], out: Parsed) -> tuple[list, list]:
    """Drop rows whose sensor, seq or t_us is out of range (the grammar only bounds digits)."""
    good_rows, good_dg = [], []
    for row, d in zip(rows, dg, strict=True):
        for value, limit, reason in (
            (row[1], SENSOR_MAX, "bad_sensor"),
            (row[2], SEQ_MAX, "bad_seq"),
            (row[3], T_US_MAX, "bad_t_us"),
        ):
            if int(value) > limit:
                out.reject(reason, ",".join((MAGIC, *row[:4])), datagram=d)
                break
        else:
            good_rows.append(row)
            good_dg.append(d)
    return good_rows, good_dg


def _convert(rows: list[_Row], dg: list[int], t_host_ns: Sequence[int], out: Parsed) -> None:
    """Grammar-clean rows of a drain -> range checks, SI conversion, grouping.

    Row i has arrival position i (`Parsed.order`). Written for few numpy calls per drain, so
    that a one-record drain stays cheap while a large one is vectorised.
    """
    units, sensor_s, seq_s, tus_s, r_s, q_s, e_s, _ = zip(*rows, strict=True)
    sensor = list(map(int, sensor_s))
    seq = list(map(int, seq_s))
    t_us = list(map(int, tus_s))
    if max(sensor) > SENSOR_MAX or max(seq) > SEQ_MAX or max(t_us) > T_US_MAX:
        rows, dg = _header_faults(rows, dg, out)
        if rows:
            _convert(rows, dg, t_host_ns, out)  # now clean; arrival order is kept
        return
    index: dict[tuple[str, int], int] = {}
    setdefault = index.setdefault
    code = [setdefault(k, len(index)) for k in zip(units, sensor, strict=True)]
    out.streams = list(index)
    dropped = False
    if all(r_s):
        by_kind = {"R": list(range(len(rows)))}
    else:
        by_kind = {}
        for i, row in enumerate(rows):
            kind = "R" if row[4] else "Q" if row[5] else "E" if row[6] else "S"
            by_kind.setdefault(kind, []).append(i)
    for kind, sel in by_kind.items():
        if kind == "S":
            for i in sel:
                out.status.append(
                    StatusRecord(
                        unit=rows[i][0],
                        sensor=sensor[i],
                        seq=seq[i],
                        t_us=t_us[i],
                        t_host_ns=int(t_host_ns[dg[i]]),
                        fields=dict(p.split("=", 1) for p in rows[i][7].split(",")),
                        index=i,
                        stream=code[i],
                    )
                )
            continue
        col = {"R": r_s, "Q": q_s, "E": e_s}[kind]
        values = col if len(sel) == len(rows) else [col[i] for i in sel]
        v = _floats(values, N_VALUES[kind])
        keep = _value_faults(kind, v, values, dg, sel, out)
        if keep is not None:
            dropped = True
            sel = [sel[i] for i in keep.tolist()]
            if not sel:
                continue
            v = v[keep]
        t_host = (
            [t_host_ns[d] for d in dg] if len(sel) == len(rows) else [t_host_ns[dg[i]] for i in sel]
        )
        _emit(kind, sel, v, code, seq, t_us, t_host, out)
    if dropped:  # a stream may have lost all its records
        _compact(out)


LOADTXT_MIN_ROWS = 16  # numpy's C text reader beats split + float() from here on (~20%)


def _floats(values: Sequence[str], n: int) -> np.ndarray:
    """(N,) strings of `n` comma-separated numbers -> (N, n) float64; a row holding something
    that is not one number ("1.2.3", "--1", "e5") becomes NaN (then rejected as bad_number).

    Both readers convert with Python's correctly rounded `float()` rules; the grammar has
    already excluded what they would accept beyond decimals (nan, inf, spaces, "_").
    """
    try:
        if len(values) >= LOADTXT_MIN_ROWS:
            return np.loadtxt(values, delimiter=",", dtype=np.float64, ndmin=2, comments=None)
        return np.array(",".join(values).split(","), dtype=np.float64).reshape(-1, n)
    except ValueError:
        arr = np.empty((len(values), n))
        for i, v in enumerate(values):
            try:
                arr[i] = [float(x) for x in v.split(",")]
            except ValueError:
                arr[i] = np.nan
        return arr


def _value_faults(
    kind: str, v: np.ndarray, values: Sequence[str], dg: list[int], sel: list[int], out: Parsed
) -> np.ndarray | None:
    """Check (N, n) wire values of rows `sel` of one kind (`dg[row]`: their datagrams); None if
    all are good, else the indices into `sel` to keep."""
    limits = _LIMITS.get(kind)
    if limits is not None and (np.abs(v) <= limits).all():  # the usual case: all good (NaN fails)
        return None
    with np.errstate(invalid="ignore"):
        if kind == "Q":
            dev = np.abs(np.sqrt(np.einsum("ij,ij->i", v, v)) - 1.0)
            in_range = dev <= QUAT_NORM_TOL  # False for NaN
        else:
            in_range = (np.abs(v) <= _LIMITS[kind]).all(axis=1)  # False for NaN and inf
    if in_range.all():
        return None
    finite = np.isfinite(v).all(axis=1)  # not finite: nan from _floats, or overflow (1e999)
    for mask, reason in (
        (~finite, "bad_number"),
        (finite & ~in_range, "quat_norm" if kind == "Q" else "out_of_range"),
    ):
        bad = np.flatnonzero(mask)
        if len(bad):
            j = int(bad[0])
            out.reject(reason, values[j], datagram=dg[sel[j]], n=len(bad))
    return np.flatnonzero(finite & in_range)


def _emit(
    kind: str,
    sel: list[int],
    v: np.ndarray,
    code: list[int],
    seq: list[int],
    t_us: list[int],
    t_host: list[int],
    out: Parsed,
) -> None:
    """Accepted rows `sel` (arrival positions) of one data kind with values `v` (len(sel), n)
    in wire units and host times `t_host` (len(sel),) -> the kind's column (SI units)."""
    every = len(sel) == len(code)  # the common case: no gathering needed
    arr = np.empty(len(sel), dtype=KIND_BATCH[kind].dtype)
    arr["t_us"] = t_us if every else [t_us[i] for i in sel]
    arr["t_host_ns"] = t_host
    arr["seq"] = seq if every else [seq[i] for i in sel]
    if kind == "R":
        arr["acc"] = v[:, 0:3] * G
        arr["gyr"] = v[:, 3:6] * DEG
        arr["mag"] = v[:, 6:9]
    elif kind == "Q":
        arr["quat"] = v
    else:
        arr["euler"] = v * DEG
    stream = np.array(code if every else [code[i] for i in sel], dtype=np.int64)
    out.columns[kind] = Column(arr, stream, np.array(sel, dtype=np.int64))


# --- the bulk path: a drain of kind-R records as one byte buffer ---------------------------
# At clinic load a drain holds hundreds of datagrams of R records. The bulk path joins them by
# newlines, finds the fields from the separator positions, checks them against the grammar
# above (for kind R: 15 comma-separated fields, each of its character class and length) and
# converts every number with numpy on the bytes themselves. Anything it does not cover exactly
# (another kind, \r, a bad field, a value out of range) sends the drain to the path above,
# which is the reference: the bulk path gives its output or none (tests/unit/test_ingest_bulk).
# Below, the per-datagram path is cheaper (the bulk path's ~60 numpy calls cost the same for
# any size): measured by benchmarks/ingest.py --arm.
BULK_MIN_DATAGRAMS = 64
_R_FIELDS = 6 + N_VALUES["R"]
_MAX_TOKEN = 40  # a longer number token: the reference path (bounds the char matrix)
# Clinger's fast path: a decimal m / 10^k with m <= 2^53 and k <= 22 is one correctly rounded
# IEEE division of two exact doubles, hence float()'s exact result.
_P10 = 10.0 ** np.arange(23)
_MANT_MAX = 2**53
_CH_0, _CH_PLUS, _CH_MINUS, _CH_DOT, _CH_COMMA, _CH_NL = 48, 43, 45, 46, 44, 10
_NUM_RE = re.compile(_NUM.encode(), re.ASCII)


def _longest(pattern: str, char: str) -> int:
    """The longest run of `char` that `pattern` matches whole (a field's length limit)."""
    return max(n for n in range(1, 65) if re.fullmatch(pattern, char * n, re.ASCII))


# The grammar's character classes and lengths, read off the patterns above (one home).
_UNIT_CHARS = np.array([re.fullmatch(_UNIT, chr(i), re.ASCII) is not None for i in range(256)])
_UNIT_MAX = _longest(_UNIT, "A")
_DIGITS_MAX = tuple(_longest(p, "0") for p in (_SENSOR, _SEQ, _T_US))


def _columns(b: np.ndarray, start: np.ndarray, width: int) -> np.ndarray:
    """(width, M) uint8: bytes start[i] .. start[i] + width - 1 of `b` in column i (`b` padded
    with `width` zeros); column-major, so that each step over the characters is one vector
    operation over all tokens. Bytes past a token's end are the ones after it in `b`: mask
    them with the token's length."""
    return b.take(start + np.arange(width)[:, None])


def _uints(b: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray | None:
    """Tokens of 1-18 digits -> int64; None if a token is empty, longer or not all digits."""
    width = int(length.max())
    if width > 18 or length.min() < 1:
        return None
    inside = np.arange(width)[:, None] < length
    d = _columns(b, start, width) - np.uint8(_CH_0)  # uint8: non-digits wrap to >= 10
    if (inside & (d > 9)).any():
        return None
    # Horner over the columns; past a token's end: times 1 plus 0. (Arithmetic, not np.where:
    # a data-dependent choice per byte costs a branch each.)
    mul, add = inside * np.uint8(9) + np.uint8(1), d * inside
    v = add[0].astype(np.int64)
    for j in range(1, width):
        v *= mul[j]
        v += add[j]
    return v


_CHUNK = 4096


def _numbers(
    data: bytes, b: np.ndarray, start: np.ndarray, length: np.ndarray
) -> np.ndarray | None:
    """`_numbers_of` in chunks of `_CHUNK` tokens (their char matrices stay in the cache)."""
    if len(start) <= _CHUNK:
        return _numbers_of(data, b, start, length)
    out = np.empty(len(start))
    for a in range(0, len(start), _CHUNK):
        v = _numbers_of(data, b, start[a : a + _CHUNK], length[a : a + _CHUNK])
        if v is None:
            return None
        out[a : a + _CHUNK] = v
    return out


def _numbers_of(
    data: bytes, b: np.ndarray, start: np.ndarray, length: np.ndarray
) -> np.ndarray | None:
    """Number tokens -> float64, each exactly float()'s value; None if a token is not of the
    grammar's characters (`_NUM`), not one number (float() would raise) or too long.

    Plain decimals ([sign] digits [. digits], at most 18 digits) are converted here, in a few
    operations over all tokens; the rest (exponents, long mantissas) by float() one by one.
    Arithmetic on masks rather than np.where: a data-dependent choice per byte costs a
    mispredicted branch each."""
    width = int(length.max())
    if width > _MAX_TOKEN:
        return None
    j = np.arange(width, dtype=np.uint8)[:, None]
    c = _columns(b, start, width) * (j < length)  # 0 past a token's end
    d = c - np.uint8(_CH_0)  # uint8: non-digits wrap to >= 10
    digit = d < 10
    is_dot = c == _CH_DOT
    nd = digit.sum(axis=0, dtype=np.uint8)
    n_dot = is_dot.sum(axis=0, dtype=np.uint8)
    dot_at = (is_dot * j).sum(axis=0, dtype=np.uint8)  # where the dot is, if one
    c0 = c[0]
    signed = (c0 == _CH_PLUS) | (c0 == _CH_MINUS)
    # Plain iff every byte is a digit or the one dot, but a leading sign; then the digits
    # after the dot are the bytes after it.
    plain = (nd + n_dot + signed == length) & (n_dot <= 1) & (nd >= 1) & (nd <= 18)
    frac = (n_dot == 1) * (length - 1 - dot_at)  # >= 0
    # Horner over the columns; a non-digit: times 1 plus 0.
    mul, add = digit * np.uint8(9) + np.uint8(1), d * digit
    m = add[0].astype(np.int64)
    for k in range(1, width):
        m *= mul[k]
        m += add[k]
    plain &= (m <= _MANT_MAX) & (frac <= 22)
    v = m.astype(np.float64) / _P10[np.minimum(frac, 22)]  # exact inputs: correctly rounded
    v *= 1.0 - 2.0 * (c0 == _CH_MINUS)  # exact: times 1 or -1
    for i in np.flatnonzero(~plain).tolist():  # rare: an exponent, many digits, not a number
        a = int(start[i])
        token = data[a : a + int(length[i])]
        if not _NUM_RE.fullmatch(token):
            return None
        try:
            v[i] = float(token)
        except ValueError:
            return None
    return v


def _bulk(datagrams: Sequence[bytes], t_host_ns: Sequence[int]) -> Parsed | None:
    """`parse_datagrams` of a drain whose datagrams all fit and hold only good kind-R records
    (the usual drain); None when the drain is anything else."""
    lens = list(map(len, datagrams))
    if max(lens) > MAX_DATAGRAM or min(lens) == 0:
        return None
    data = b"\n".join(datagrams)
    if not data.isascii() or b"\r" in data:
        return None
    # Padded so that a window of _MAX_TOKEN bytes from any field start stays inside.
    b = np.frombuffer(data + bytes(_MAX_TOKEN + 1), dtype=np.uint8)
    size = np.asarray(lens, dtype=np.int64)
    off = np.zeros(len(lens), dtype=np.int64)  # each datagram's first byte in `data`
    np.cumsum(size[:-1] + 1, out=off[1:])
    if (b[off + size - 1] == _CH_NL).any():
        return None  # a trailing newline: the reference path counts its records
    body = b[: len(data)]
    sep = np.flatnonzero((body == _CH_COMMA) | (body == _CH_NL))
    n = int(np.count_nonzero(body[sep] == _CH_NL)) + 1
    # Every line has exactly 15 fields iff there are 15 per record and every 15th separator
    # is a newline (there are n - 1 newlines, so then no other separator is one).
    if len(sep) + 1 != n * _R_FIELDS or (body[sep[_R_FIELDS - 1 :: _R_FIELDS]] != _CH_NL).any():
        return None
    start = np.empty(len(sep) + 1, dtype=np.int64)
    start[0] = 0
    start[1:] = sep + 1
    end = np.empty_like(start)
    end[:-1] = sep
    end[-1] = len(data)
    start, end = start.reshape(n, _R_FIELDS), end.reshape(n, _R_FIELDS)
    length = end - start
    # IMC1, then kind R.
    magic = _columns(b, start[:, 0], 4)
    if (
        (length[:, 0] != 4).any()
        or (magic != np.frombuffer(MAGIC.encode(), np.uint8)[:, None]).any()
        or (length[:, 5] != 1).any()
        or (b[start[:, 5]] != ord("R")).any()
    ):
        return None
    # The unit: 1-32 of its characters.
    u0, ul = start[:, 1], length[:, 1]
    uw = int(ul.max())
    if uw > _UNIT_MAX or ul.min() < 1:
        return None
    ucols = _columns(b, u0, uw)
    inside = np.arange(uw)[:, None] < ul
    if not (_UNIT_CHARS[ucols] | ~inside).all():
        return None
    if (length[:, 2:5] > _DIGITS_MAX).any():
        return None
    heads = _uints(b, start[:, 2:5].ravel(), length[:, 2:5].ravel())
    if heads is None:
        return None
    heads = heads.reshape(n, 3)
    sensor, seq, t_us = heads[:, 0], heads[:, 1], heads[:, 2]
    if sensor.max() > SENSOR_MAX or seq.max() > SEQ_MAX or t_us.max() > T_US_MAX:
        return None
    v = _numbers(data, b, start[:, 6:].ravel(), length[:, 6:].ravel())
    if v is None:
        return None
    v = v.reshape(n, N_VALUES["R"])
    if not (np.abs(v) <= _LIMITS["R"]).all():  # inf fails here
        return None
    out = Parsed(datagrams=len(datagrams), records=n)
    # Streams (unit, sensor) in first-seen order: the unit's bytes and the sensor number as
    # one fixed-width key per record.
    u0, ul = start[:, 1], length[:, 1]
    uw = int(ul.max())
    key = np.zeros((n, uw + 1), dtype=np.uint8)
    key[:, :uw] = (ucols * inside).T
    key[:, uw] = sensor
    _, first, inverse = np.unique(
        np.ascontiguousarray(key).view(np.dtype((np.void, uw + 1))).ravel(),
        return_index=True,
        return_inverse=True,
    )
    seen = np.argsort(first, kind="stable")
    rank = np.empty(len(first), dtype=np.int64)
    rank[seen] = np.arange(len(first))
    code = rank[inverse.ravel()]
    firsts = first[seen].tolist()
    sensors = sensor[first[seen]].tolist()
    text = data.decode("ascii")
    out.streams = [
        (text[a : a + k], s)
        for a, k, s in zip(u0[firsts].tolist(), ul[firsts].tolist(), sensors, strict=True)
    ]
    dg = np.searchsorted(off, start[:, 0], side="right") - 1
    arr = np.empty(n, dtype=IMU.dtype)
    arr["t_us"] = t_us
    arr["t_host_ns"] = np.asarray(t_host_ns, dtype=np.int64)[dg]
    arr["seq"] = seq
    arr["acc"] = v[:, 0:3] * G
    arr["gyr"] = v[:, 3:6] * DEG
    arr["mag"] = v[:, 6:9]
    out.columns["R"] = Column(arr, code, np.arange(n, dtype=np.int64))
    return out
