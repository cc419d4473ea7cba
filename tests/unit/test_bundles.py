"""schemas.bundles: many streams' batches in one message, and the data keys they travel on."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from schemas import bundles, keys
from schemas.batches import (
    DEVICE_EULER,
    DEVICE_QUAT,
    HEADER_SIZE,
    IMU,
    JOINT,
    ORIENTATION,
    SEGMENT,
    BatchKind,
    encode,
)
from schemas.bundles import (
    MAX_STREAMS,
    BundleWriter,
    Stream,
    decode_streams,
    encode_streams,
    iter_raw,
)
from schemas.errors import BatchDecodeError, KinestreamError


def filled(kind: BatchKind, n: int, *, seed: int) -> np.ndarray:
    """`n` samples of `kind` with every byte of every field drawn at random (NaNs included:
    the bundle carries bytes, it judges no values)."""
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 256, size=n * kind.dtype.itemsize, dtype=np.uint8).tobytes()
    return np.frombuffer(raw, dtype=kind.dtype).copy()


STREAMS = [
    (IMU, "imocap-3f2a9c", "0", 5),
    (IMU, "imocap-3f2a9c", "1", 1),
    (DEVICE_QUAT, "unit-B", "4", 3),
    (DEVICE_EULER, "unit-B", "5", 2),
    (ORIENTATION, "unit-B", "4", 7),
    (SEGMENT, "bed-1", "right_forearm", 4),
    (JOINT, "bed-1", "right_elbow", 6),
    (JOINT, "bed_2", "left_knee", 64),
]


def sample_streams() -> list[Stream]:
    return [Stream(k, o, m, filled(k, n, seed=i)) for i, (k, o, m, n) in enumerate(STREAMS)]


def test_round_trip_of_every_kind_keeps_order_names_and_bytes() -> None:
    want = sample_streams()
    w = BundleWriter()
    for s in want:
        w.add(s.kind, s.owner, s.name, s.samples)
    assert len(w) == len(want)
    payload = w.finish()
    assert payload == encode_streams(want)
    # The layout of docs/encoding.md: header, then per stream 7 bytes + ids + records.
    ids = sum(len(s.owner) + len(s.name) for s in want)
    records = sum(s.samples.nbytes for s in want)
    assert len(payload) == HEADER_SIZE + 7 * len(want) + ids + records
    assert payload[:4] == b"KS\x01\x10" and struct.unpack_from("<I", payload, 4) == (len(want),)
    got = decode_streams(payload)
    assert [(s.kind, s.owner, s.name, len(s.samples)) for s in got] == [
        (k, o, m, n) for k, o, m, n in STREAMS
    ]
    for g, s in zip(got, want, strict=True):
        assert g.samples.dtype == s.kind.dtype
        assert g.samples.tobytes() == s.samples.tobytes()  # NaN payloads too, bit for bit
        assert g.batch() == encode(s.kind, s.samples)  # the plain batch of the same samples
        assert not g.samples.flags.writeable  # a view of the received bytes
    raw = list(iter_raw(payload))
    assert [(r.kind, r.owner, r.name, r.n) for r in raw] == [(k, o, m, n) for k, o, m, n in STREAMS]
    assert [r.records for r in raw] == [s.samples.tobytes() for s in want]


def test_writer_leaves_out_empty_streams_and_converts_dtypes() -> None:
    w = BundleWriter()
    w.add(IMU, "u1", "0", IMU.empty(0))
    w.add_records(SEGMENT, "b", "thorax", b"", 0)
    assert len(w) == 0
    x = SEGMENT.empty(2)
    x["t_ns"], x["quat"], x["flags"] = [5, 6], [[1, 0, 0, 0], [0, 1, 0, 0]], [0, 3]
    # The same fields in narrower types (quaternions in float32, as a tool might hold them).
    other = np.zeros(2, dtype=[("t_ns", "<i4"), ("quat", "<f4", (4,)), ("flags", "<u2")])
    for n in SEGMENT.dtype.names:
        other[n] = x[n]
    w.add(SEGMENT, "b", "thorax", other)
    (s,) = decode_streams(w.finish())
    assert (s.owner, s.name) == ("b", "thorax") and s.samples.tobytes() == x.tobytes()
    with pytest.raises(ValueError, match="need"):
        BundleWriter().add_records(IMU, "u1", "0", b"\0" * (IMU.dtype.itemsize - 1), 1)


def test_a_bundle_of_no_streams() -> None:
    payload = BundleWriter().finish()
    assert payload == encode_streams([]) and len(payload) == HEADER_SIZE
    assert decode_streams(payload) == [] and list(iter_raw(payload)) == []
    with pytest.raises(BatchDecodeError):  # but it must still say so whole
        decode_streams(payload[:-1])


def test_every_truncation_is_refused() -> None:
    payload = encode_streams(sample_streams()[:3])
    for cut in range(len(payload)):
        with pytest.raises(BatchDecodeError):
            decode_streams(payload[:cut])


def test_oversized_and_trailing_bytes_are_refused() -> None:
    one = encode_streams([Stream(IMU, "u1", "0", filled(IMU, 2, seed=1))])
    with pytest.raises(BatchDecodeError, match="after the last stream"):
        decode_streams(one + b"\0")
    # More samples claimed than sent.
    n_at = HEADER_SIZE
    bigger = bytearray(one)
    struct.pack_into("<I", bigger, n_at, 3)
    with pytest.raises(BatchDecodeError, match="truncated"):
        decode_streams(bytes(bigger))
    struct.pack_into("<I", bigger, n_at, 0xFFFFFFFF)
    with pytest.raises(BatchDecodeError):
        decode_streams(bytes(bigger))
    # More streams claimed than any bundle may hold: refused before anything is read.
    many = bytearray(one)
    struct.pack_into("<I", many, 4, MAX_STREAMS + 1)
    with pytest.raises(BatchDecodeError, match="claims"):
        decode_streams(bytes(many))
    # A count larger than what follows.
    struct.pack_into("<I", many, 4, 2)
    with pytest.raises(BatchDecodeError, match="truncated"):
        decode_streams(bytes(many))


def test_not_a_bundle_and_unknown_kinds_are_refused() -> None:
    x = filled(IMU, 2, seed=2)
    one = bytearray(encode_streams([Stream(IMU, "u1", "0", x)]))
    with pytest.raises(BatchDecodeError, match="not a bundle"):
        decode_streams(encode(IMU, x))  # a plain batch
    for at, value in ((0, ord("X")), (2, 2), (3, 1)):  # magic, version, kind
        bad = bytearray(one)
        bad[at] = value
        with pytest.raises(BatchDecodeError, match="not a bundle"):
            decode_streams(bytes(bad))
    for code in (0, 7, bundles.BUNDLE_CODE, 255):  # no batch kind; a bundle in a bundle
        bad = bytearray(one)
        bad[HEADER_SIZE + 4] = code
        with pytest.raises(BatchDecodeError, match="unknown batch kind"):
            decode_streams(bytes(bad))
    assert issubclass(BatchDecodeError, KinestreamError)


def _with_ids(owner: bytes, name: bytes, n: int = 1) -> bytes:
    """A one-IMU-stream bundle with raw identity bytes (what a writer would refuse to check)."""
    head = struct.pack("<2sBBI", b"KS", 1, bundles.BUNDLE_CODE, 1)
    rec = filled(IMU, n, seed=3).tobytes()
    return head + struct.pack("<IBBB", n, IMU.code, len(owner), len(name)) + owner + name + rec


@pytest.mark.parametrize(
    ("owner", "name"),
    [
        (b"a/b", b"0"),  # a key separator
        (b"u1", b"*"),  # a wildcard
        (b"u1", b"$x"),
        (b"u 1", b"0"),
        (b"\xc3\xa9", b"0"),  # not ASCII
        (b"\xff", b"0"),  # not even UTF-8
        (b"u" * 65, b"0"),  # longer than the key grammar allows
        (b"", b"0"),
        (b"u1", b""),
    ],
)
def test_identities_outside_the_key_grammar_are_refused(owner: bytes, name: bytes) -> None:
    with pytest.raises(BatchDecodeError):
        decode_streams(_with_ids(owner, name))
    with pytest.raises(BatchDecodeError):  # the same again: a refusal is not cached as good
        decode_streams(_with_ids(owner, name))


def test_the_identity_cache_tells_the_split_apart() -> None:
    """("ab", "c") and ("a", "bc") have the same bytes; the cache keys on the lengths too."""
    x = filled(JOINT, 1, seed=4)
    both = encode_streams([Stream(JOINT, "ab", "c", x), Stream(JOINT, "a", "bc", x)])
    assert [(s.owner, s.name) for s in decode_streams(both)] == [("ab", "c"), ("a", "bc")]
    # And across bundles, in the other order, after both are cached.
    for owner, name in (("a", "bc"), ("ab", "c"), ("a", "bc")):
        (s,) = decode_streams(encode_streams([Stream(JOINT, owner, name, x)]))
        assert (s.owner, s.name) == (owner, name)
    # A good identity cached does not make a bad one with the same letters pass.
    decode_streams(_with_ids(b"ab", b"c"))
    with pytest.raises(BatchDecodeError):
        decode_streams(_with_ids(b"abc", b""))


def test_data_keys() -> None:
    assert keys.data("clinic-a", "raw", "0") == "kinestream/clinic-a/data/raw/0"
    assert keys.data("clinic-a", "joint", "k-2") == "kinestream/clinic-a/data/joint/k-2"
    assert keys.data_any("clinic-a", "segment") == "kinestream/clinic-a/data/segment/*"
    assert keys.data_any("clinic-a") == "kinestream/clinic-a/data/*/*"
    for stage in keys.STAGES:
        p = keys.parse(keys.data("s", stage, "7"))
        assert (p["site"], p["scope"], p["stage"], p["instance"]) == ("s", "data", stage, "7")
    with pytest.raises(ValueError, match="stage"):
        keys.data("s", "imu", "0")
    with pytest.raises(ValueError):
        keys.data("s", "raw", "a/b")
    with pytest.raises(ValueError):
        keys.data("bad/site", "raw", "0")
    # A raw stream's MCAP topic: the old per-stream key of its kind.
    assert keys.raw_stream_topic("s", IMU.name, "u1", "2") == keys.unit_imu("s", "u1", 2)
    assert keys.raw_stream_topic("s", DEVICE_QUAT.name, "u1", 3) == keys.unit_device_quat(
        "s", "u1", 3
    )
    assert keys.raw_stream_topic("s", DEVICE_EULER.name, "u", 0) == keys.unit_device_euler(
        "s", "u", 0
    )
    with pytest.raises(ValueError, match="raw stream kind"):
        keys.raw_stream_topic("s", SEGMENT.name, "u1", 0)


def test_a_stream_without_samples_is_refused() -> None:
    import struct

    # The writer never writes one; anyone else on the bus could: N = 0 is not a stream.
    empty = b"KS\x01\x10" + struct.pack("<I", 1) + struct.pack("<IBBB", 0, IMU.code, 2, 1) + b"u10"
    with pytest.raises(BatchDecodeError, match="without owner, name or samples"):
        list(iter_raw(empty))


def test_known_streams_walks_what_iter_raw_reads_and_nothing_else() -> None:
    want = sample_streams()
    payload = encode_streams(want)
    known = {
        bundles.stream_head(s.kind, s.owner, s.name): (i, s.kind.dtype.itemsize)
        for i, s in enumerate(want)
    }
    raw, got = bundles.known_streams(memoryview(payload), known, lambda v: v[1])
    assert raw == payload
    assert [(v[0], raw[a:b], n) for v, a, b, n in got] == [
        (i, r.records, r.n) for i, r in enumerate(iter_raw(payload))
    ]
    # One identity not known, a truncation, a trailing byte, another kind of message: None.
    partial = dict(list(known.items())[1:])
    assert bundles.known_streams(payload, partial, lambda v: v[1]) is None
    for cut in range(len(payload)):
        assert bundles.known_streams(payload[:cut], known, lambda v: v[1]) is None
    assert bundles.known_streams(payload + b"\0", known, lambda v: v[1]) is None
    assert bundles.known_streams(b"KS\x01\x01" + payload[4:], known, lambda v: v[1]) is None
