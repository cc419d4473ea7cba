"""Bundles: many streams' batches in one Zenoh message (documented in docs/encoding.md).

A Zenoh message costs about the same whatever its size, so the hot path carries one bundle per
ingest drain, fusion pass or kinematics pass (`schemas.keys.data`) instead of one message per
sensor: at clinic scale that is a few hundred messages a second instead of tens of thousands.

    offset  size  field
    0       2     magic b"KS"
    2       1     version (1)
    3       1     kind code 16 (bundle)
    4       4     S, stream count, uint32 little-endian
    then S times:
            4     N, sample count, uint32 little-endian (at least 1)
            1     the stream's batch kind code (schemas.batches.KINDS)
            1     owner length, bytes (1-64)
            1     name length, bytes (1-64)
            ...   owner, name (ASCII, the key grammar `schemas.keys.ID_PATTERN`)
            N*itemsize  the samples, exactly as in a batch of that kind

`owner` is the unit (raw and orientation streams) or the bed (segment and joint streams);
`name` the sensor number, segment name or joint key (`right_elbow`). Every identifier is
checked here, once, so nothing downstream sees a name the key space refuses.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterator, Mapping
from itertools import chain
from typing import NamedTuple

import numpy as np

from schemas.batches import HEADER_SIZE, KINDS, MAGIC, VERSION, BatchKind, encode
from schemas.errors import BatchDecodeError
from schemas.keys import check_id

BUNDLE_CODE = 16
_HEAD = struct.Struct("<2sBBI")
_STREAM = struct.Struct("<IBBB")
MAX_STREAMS = 65_536  # a bundle claiming more is refused before anything is read
_NAMES_MAX = 100_000  # validated (owner, name) byte strings remembered


class Stream(NamedTuple):
    """One stream of a bundle: its kind, owner (unit or bed id), name and samples (N,)."""

    kind: BatchKind
    owner: str
    name: str
    samples: np.ndarray

    def batch(self) -> bytes:
        """The same samples as a plain batch payload (`schemas.batches.encode`)."""
        return encode(self.kind, self.samples)


class RawStream(NamedTuple):
    """One stream as its records' bytes (no array yet): for receivers that join many
    streams' records before building arrays (the fusion pass). Named tuples: one per stream
    of every bundle, built at a third of a frozen dataclass's cost."""

    kind: BatchKind
    owner: str
    name: str
    records: bytes
    n: int


class BundleWriter:
    """Collects streams, then `finish()` gives the payload (empty streams are left out)."""

    __slots__ = ("_count", "_parts")

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def add(self, kind: BatchKind, owner: str, name: str, samples: np.ndarray) -> None:
        """Append `samples` (N,) of `kind.dtype`."""
        if samples.dtype != kind.dtype:
            samples = samples.astype(kind.dtype)
        self.add_records(kind, owner, name, samples.tobytes(), len(samples))

    def add_records(self, kind: BatchKind, owner: str, name: str, records: bytes, n: int) -> None:
        """Append `n` samples given as their packed bytes (a batch payload less its header)."""
        if not n:
            return
        o, m = owner.encode(), name.encode()
        if len(records) != n * kind.dtype.itemsize:
            raise ValueError(f"{n} {kind.name} samples need {n * kind.dtype.itemsize} bytes")
        self._parts.append(_STREAM.pack(n, kind.code, len(o), len(m)) + o + m)
        self._parts.append(records)
        self._count += 1

    def finish(self) -> bytes:
        return _HEAD.pack(MAGIC, VERSION, BUNDLE_CODE, self._count) + b"".join(self._parts)


def stream_head(kind: BatchKind, owner: str, name: str) -> bytes:
    """A stream's header less its sample count (kind code, lengths, owner, name), for
    `join_streams`; the identity is checked against the key grammar."""
    o = check_id(owner, what="stream owner").encode()
    m = check_id(name, what="stream name").encode()
    return bytes((kind.code, len(o), len(m))) + o + m


def join_streams(kind: BatchKind, heads: list[bytes], records: bytes, ends: list[int]) -> bytes:
    """One bundle of streams of `kind`: stream k has header `heads[k]` (`stream_head`) and the
    packed records ends[k-1]:ends[k] (ends[-1] = 0) of `records`; empty ones are left out. The
    same bytes as `BundleWriter.add_records` of each, made with no Python call per stream
    (a fusion pass writes a thousand)."""
    size = kind.dtype.itemsize
    e = np.asarray(ends, dtype=np.int64)
    total = int(e[-1]) if len(e) else 0
    if len(records) != total * size:
        raise ValueError(f"{total} {kind.name} samples need {total * size} bytes")
    n = np.diff(e, prepend=0)
    if (n < 0).any():
        raise ValueError("stream ends must not decrease")
    if not n.all():  # rare: keep the streams with samples
        keep = np.flatnonzero(n > 0).tolist()
        heads, e, n = [heads[k] for k in keep], e[keep], n[keep]
    # Views, not copies: the join copies every byte once.
    counts, recs = memoryview(n.astype("<u4").tobytes()), memoryview(records)
    cut = range(0, 4 * len(n) + 1, 4)
    b = (e * size).tolist()
    parts = zip(
        map(counts.__getitem__, map(slice, cut, cut[1:])),
        heads,
        map(recs.__getitem__, map(slice, [0, *b[:-1]], b)),
        strict=True,
    )
    head = _HEAD.pack(MAGIC, VERSION, BUNDLE_CODE, len(n))
    return b"".join(chain((head,), chain.from_iterable(parts)))


_names: dict[bytes, tuple[str, str]] = {}


def _ids(raw: bytes, lo: int, hi: int, split: int) -> tuple[str, str]:
    """Owner and name from raw[lo:hi] (the owner its first `split` bytes), checked against the
    key grammar (cached)."""
    both = raw[lo - 2 : hi]  # with the two lengths: "ab"+"c" and "a"+"bc" differ
    got = _names.get(both)
    if got is None:
        try:
            text = raw[lo:hi].decode("ascii")
            got = (
                check_id(text[:split], what="stream owner"),
                check_id(text[split:], what="stream name"),
            )
        except (UnicodeDecodeError, ValueError) as err:
            raise BatchDecodeError(f"bad stream identity: {err}") from None
        if len(_names) >= _NAMES_MAX:  # bounded: names come from the network
            _names.clear()
        _names[both] = got
    return got


def iter_raw(payload: bytes) -> Iterator[RawStream]:
    """The streams of a bundle as records' bytes; raises BatchDecodeError on the first fault
    (a truncated, oversized, empty or unknown-kind stream). Receivers take a bundle whole or
    not at all: `list(iter_raw(...))` before using any stream."""
    raw = bytes(payload)
    size = len(raw)
    if size < HEADER_SIZE:
        raise BatchDecodeError(f"bundle too short: {size} bytes")
    magic, version, code, count = _HEAD.unpack_from(raw)
    if magic != MAGIC or version != VERSION or code != BUNDLE_CODE:
        raise BatchDecodeError(f"not a bundle (magic {magic!r}, version {version}, kind {code})")
    if count > MAX_STREAMS:
        raise BatchDecodeError(f"bundle claims {count} streams (at most {MAX_STREAMS})")
    off = HEADER_SIZE
    unpack, kinds = _STREAM.unpack_from, KINDS
    for _ in range(count):
        if off + 7 > size:
            raise BatchDecodeError("bundle truncated in a stream header")
        n, kcode, lo, ln = unpack(raw, off)
        kind = kinds.get(kcode)
        if kind is None:
            raise BatchDecodeError(f"unknown batch kind {kcode} in a bundle")
        a = off + 7
        b = a + lo + ln
        end = b + n * kind.dtype.itemsize
        if end > size or not lo or not ln or not n:
            raise BatchDecodeError("bundle truncated, or a stream without owner, name or samples")
        owner, name = _ids(raw, a, b, lo)
        yield RawStream(kind, owner, name, raw[b:end], n)
        off = end
    if off != size:
        raise BatchDecodeError(f"{size - off} bytes after the last stream of a bundle")


class KnownStream(NamedTuple):
    """A stream of a bundle walked by `known_streams`: the caller's value for its identity,
    its records' bytes `start:end` of the bundle and its sample count."""

    value: object
    start: int
    end: int
    n: int


def known_streams(
    payload: bytes, known: Mapping[bytes, object], item_size: Callable[[object], int]
) -> tuple[bytes, list[KnownStream]] | None:
    """The hot path of a receiver that has seen a bundle's streams before: if every stream's
    identity (the `stream_head` bytes) is a key of `known` and the bundle is whole (what
    `iter_raw` checks besides the identities: header, counts, sizes), the bundle's bytes and
    each stream's value and records, in one walk with one lookup per stream; `item_size(value)`
    the stream's record size, bytes. None for anything else (then `iter_raw` decodes it)."""
    raw = payload if payload.__class__ is bytes else bytes(payload)
    size = len(raw)
    if size < HEADER_SIZE:
        return None
    magic, version, code, count = _HEAD.unpack_from(raw)
    if magic != MAGIC or version != VERSION or code != BUNDLE_CODE or count > MAX_STREAMS:
        return None
    unpack, get, new = _STREAM.unpack_from, known.get, tuple.__new__
    missing = _MISSING
    out: list[KnownStream] = []
    off = HEADER_SIZE
    for _ in range(count):
        if off + 7 > size:
            return None
        n, _, lo, ln = unpack(raw, off)
        b = off + 7 + lo + ln
        value = get(raw[off + 4 : b], missing)
        if value is missing:
            return None
        end = b + n * item_size(value)
        if end > size or not n:
            return None
        out.append(new(KnownStream, (value, b, end, n)))
        off = end
    return (raw, out) if off == size else None


_MISSING = object()  # no identity maps to it


def decode_streams(payload: bytes) -> list[Stream]:
    """Every stream of a bundle as a read-only structured array (see `iter_raw`)."""
    return [
        Stream(s.kind, s.owner, s.name, np.frombuffer(s.records, dtype=s.kind.dtype, count=s.n))
        for s in iter_raw(payload)
    ]


def encode_streams(streams: list[Stream]) -> bytes:
    """One bundle of `streams` (a convenience for tests, tools and replay)."""
    w = BundleWriter()
    for s in streams:
        w.add(s.kind, s.owner, s.name, s.samples)
    return w.finish()
