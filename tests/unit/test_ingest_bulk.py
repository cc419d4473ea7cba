"""The bulk path (a large drain of kind-R records as one byte buffer) gives exactly what the
datagram-by-datagram reference (`parse_lines`) gives: the same accepted records, value bits,
streams, rejections by reason and order, and examples, on drains of good and bad records."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.ingest.protocol import (
    BULK_MIN_DATAGRAMS,
    MAX_DATAGRAM,
    Parsed,
    _bulk,
    parse_datagrams,
    parse_lines,
)

SOME = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FULL_SCALE = [16.0] * 3 + [2000.0] * 3 + [4900.0] * 3


def spell(x: float, style: int) -> str:
    """The spellings of a number a firmware (or a fuzzer) may send."""
    return [
        f"{x:.6f}",
        f"{x:.6g}",  # exponents for small values
        repr(x),  # up to 17 significant digits
        f"{x:+.4f}",
        f"{x:.3e}",
        f"{x:.0f}.",  # "12."
        f"{x:.5f}".replace("0.", ".", 1) if abs(x) < 1 else f"{x:.2f}",  # ".5", "-.25"
        f"000{abs(x):.3f}" if x >= 0 else f"-00{-x:.3f}",  # leading zeros
        f"{x:.20f}",  # more digits than the numpy path takes: float() one by one
    ][style]


@st.composite
def good_record(draw) -> str:
    unit = draw(st.from_regex(r"\A[A-Za-z0-9_-]{1,32}\Z", fullmatch=True))
    sensor = draw(st.integers(0, 15))
    pad = draw(st.integers(0, 3))
    seq = draw(st.sampled_from([0, 1, 2**32 - 1]) | st.integers(0, 2**32 - 1))
    t_us = draw(st.sampled_from([0, 2**53, 10**12]) | st.integers(0, 2**53))
    style = draw(st.integers(0, 8))
    vals = [draw(st.floats(-lim, lim, allow_subnormal=False)) for lim in FULL_SCALE]
    if draw(st.booleans()):  # an edge: zero, negative zero, tiny, full scale
        i = draw(st.integers(0, 8))
        vals[i] = draw(st.sampled_from([0.0, -0.0, 1e-7, -FULL_SCALE[i], FULL_SCALE[i]]))
    fields = [f"{sensor:0{pad + 1}d}", str(seq), str(t_us).zfill(draw(st.integers(1, 16)))]
    return ",".join(["IMC1", unit, *fields, "R", *(spell(v, style) for v in vals)])


BAD = [
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8",  # field_count
    "IMC1,u1,16,1,2,R,1,2,3,4,5,6,7,8,9",  # bad_sensor
    "IMC1,u1,0,4294967296,2,R,1,2,3,4,5,6,7,8,9",  # bad_seq
    "IMC1,u1,0,1,9007199254740993,R,1,2,3,4,5,6,7,8,9",  # bad_t_us
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,1e999",  # bad_number (overflow)
    "IMC1,u1,0,1,2,R,1.2.3,2,3,4,5,6,7,8,9",  # bad_number
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,--9",  # bad_number
    "IMC1,u1,0,1,2,R,e5,2,3,4,5,6,7,8,9",  # bad_number
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,.",  # bad_number
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,9.........................9",  # bad_number
    "IMC1,u1,0,1,2,R,17,2,3,4,5,6,7,8,9",  # out_of_range
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,9\r",  # good, with \r: the reference path
    "IMC1,u1,0,1,2,Q,1,0,0,0",  # another kind
    "IMC1,u1,0,1,2,S,battery=80",
    "IMC2,u1,0,1,2,R,1,2,3,4,5,6,7,8,9",  # bad_magic
    "IMC1,u\u00e91,0,1,2,R,1,2,3,4,5,6,7,8,9",  # non_ascii
    "IMC1,u 1,0,1,2,R,1,2,3,4,5,6,7,8,9",  # bad_unit
    "IMC1,,0,1,2,R,1,2,3,4,5,6,7,8,9",  # bad_unit
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,9_0",  # bad_number (float() would take 9_0)
    "IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8, 9",  # bad_number (float() would take " 9")
    "",  # empty
]


def same(a: Parsed, b: Parsed) -> None:
    assert a.streams == b.streams
    assert list(a.columns) == list(b.columns)
    for kind, col in a.columns.items():
        other = b.columns[kind]
        assert col.samples.dtype == other.samples.dtype
        assert col.samples.tobytes() == other.samples.tobytes()  # every bit of every value
        assert np.array_equal(col.stream, other.stream) and col.stream.dtype == other.stream.dtype
        assert np.array_equal(col.pos, other.pos) and col.pos.dtype == other.pos.dtype
    assert a.status == b.status
    assert (a.datagrams, a.oversize_datagrams, a.records) == (
        b.datagrams,
        b.oversize_datagrams,
        b.records,
    )
    assert list(a.rejected.items()) == list(b.rejected.items())
    assert a.examples == b.examples


def pack(lines: list[str], per: list[int]) -> list[bytes]:
    """Records into datagrams of `per[i % len(per)]` records each."""
    out, i, k = [], 0, 0
    while i < len(lines):
        n = per[k % len(per)]
        out.append("\n".join(lines[i : i + n]).encode())
        i, k = i + n, k + 1
    return out


@SOME
@given(
    st.lists(good_record(), min_size=1, max_size=8),
    st.integers(BULK_MIN_DATAGRAMS, 3 * BULK_MIN_DATAGRAMS),
    st.lists(st.integers(1, 4), min_size=1, max_size=3),
)
def test_good_drains_take_the_bulk_path_and_equal_the_reference(recs, n, per) -> None:
    lines = [recs[i % len(recs)] for i in range(n * 2)]
    dgrams = [d for d in pack(lines, per) if len(d) <= MAX_DATAGRAM]
    t_host = [10**18 + 1000 * i for i in range(len(dgrams))]
    bulk = _bulk(dgrams, t_host)
    ref = parse_lines(dgrams, t_host_ns=t_host)
    assert ref.rejected == {} and ref.accepted == sum(d.count(b"\n") + 1 for d in dgrams)
    assert bulk is not None  # the path is taken, not silently skipped
    same(bulk, ref)
    same(parse_datagrams(dgrams, t_host_ns=t_host), ref)


@SOME
@given(
    st.lists(good_record(), min_size=1, max_size=6),
    st.lists(st.sampled_from(BAD), min_size=1, max_size=3),
    st.integers(BULK_MIN_DATAGRAMS, 2 * BULK_MIN_DATAGRAMS),
    st.lists(st.integers(1, 3), min_size=1, max_size=3),
    st.randoms(use_true_random=False),
    st.booleans(),
)
def test_mixed_drains_equal_the_reference(recs, bad, n, per, rng, trailing_newline) -> None:
    """Random good and bad records (and datagrams ending in a newline): whichever path the
    drain takes, the outcome is the reference's."""
    lines = [recs[rng.randrange(len(recs))] for _ in range(n * 2)]
    for b in bad:
        lines.insert(rng.randrange(len(lines) + 1), b)
    dgrams = pack(lines, per)
    if trailing_newline:
        dgrams[rng.randrange(len(dgrams))] += b"\n"
    t_host = list(range(len(dgrams)))
    ref = parse_lines(dgrams, t_host_ns=t_host)
    same(parse_datagrams(dgrams, t_host_ns=t_host), ref)
    bulk = _bulk(dgrams, t_host)
    if bulk is not None:
        same(bulk, ref)


def test_a_bad_record_sends_the_drain_to_the_reference() -> None:
    good = "IMC1,imocap-0001,1,5,1000,R,0.1,-0.2,0.98,1.5,-2.5,0.25,21.5,-4.75,-38.125"
    for bad in BAD:
        lines = [good] * (2 * BULK_MIN_DATAGRAMS)
        lines[37] = bad
        dgrams = pack(lines, [2])
        assert _bulk(dgrams, list(range(len(dgrams)))) is None, bad
    dgrams = pack([good] * (2 * BULK_MIN_DATAGRAMS), [2])
    p = _bulk(dgrams, list(range(len(dgrams))))
    assert p is not None and p.streams == [("imocap-0001", 1)] and p.accepted == len(dgrams) * 2
    r = p.columns["R"].samples[0]
    assert r["acc"].tolist() == [0.1 * 9.80665, -0.2 * 9.80665, 0.98 * 9.80665]
    assert r["mag"].tolist() == [21.5, -4.75, -38.125] and int(r["seq"]) == 5


def test_blocked_or_oversize_datagrams_take_the_reference_path() -> None:
    good = b"IMC1,u1,0,1,2,R,1,2,3,4,5,6,7,8,9"
    dgrams = [good] * BULK_MIN_DATAGRAMS + [b"\n".join([good] * 60)]  # > 1472 bytes
    t_host = list(range(len(dgrams)))
    assert _bulk(dgrams, t_host) is None
    p = parse_datagrams(dgrams, t_host_ns=t_host, blocked={3})
    same(p, parse_lines(dgrams, t_host_ns=t_host, blocked={3}))
    assert p.rejected["oversize"] == 60 and p.rejected["source_not_allowed"] == 1


EDIT_CHARS = ",.-+eE0123456789\n\rRQS_ xI=\x00\x80"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(good_record(), min_size=1, max_size=4),
    st.lists(
        st.tuples(st.integers(0, 10**6), st.integers(0, 2), st.sampled_from(EDIT_CHARS)),
        min_size=1,
        max_size=3,
    ),
    st.lists(st.integers(1, 3), min_size=1, max_size=2),
)
def test_mutated_drains_are_the_reference_or_refused(recs, edits, per) -> None:
    """One to three byte edits (replace, insert, delete) anywhere in a good drain: the bulk
    path either refuses the drain or gives exactly the reference's outcome (it never takes a
    record the reference rejects, nor reads a value differently)."""
    text = "\n".join(recs[i % len(recs)] for i in range(2 * BULK_MIN_DATAGRAMS))
    for at, op, ch in edits:
        i = at % (len(text) + 1)
        text = (
            text[:i] + ch + text[i + 1 :]
            if op == 0
            else text[:i] + ch + text[i:]
            if op == 1
            else text[:i] + text[i + 1 :]
        )
    lines = text.split("\n")
    dgrams = [d.replace("\x80", "\u00e9").encode() for d in pack_text(lines, per)]
    t_host = list(range(len(dgrams)))
    ref = parse_lines(dgrams, t_host_ns=t_host)
    bulk = _bulk(dgrams, t_host)
    if bulk is not None:
        same(bulk, ref)
    same(parse_datagrams(dgrams, t_host_ns=t_host), ref)


def pack_text(lines: list[str], per: list[int]) -> list[str]:
    out, i, k = [], 0, 0
    while i < len(lines):
        n = per[k % len(per)]
        out.append("\n".join(lines[i : i + n]))
        i, k = i + n, k + 1
    return out


def test_edits_that_keep_a_record_good_still_take_the_bulk_path() -> None:
    """The mutation test above has cases where the bulk path answers: a changed digit, a
    dropped leading zero, a sign added."""
    base = "IMC1,u-1,03,77,1000,R,0.5,-1.25,+2,.5,7.,-0.0,1e-3,00.10,4899.999"
    for line in (base, base.replace(",77,", ",78,"), base.replace(",03,", ",3,"),
                 base.replace(",0.5,", ",-0.5,"), base.replace("1e-3", "1E+1")):  # fmt: skip
        dgrams = pack([line] * (2 * BULK_MIN_DATAGRAMS), [2])
        t_host = list(range(len(dgrams)))
        bulk = _bulk(dgrams, t_host)
        assert bulk is not None, line
        same(bulk, parse_lines(dgrams, t_host_ns=t_host))
