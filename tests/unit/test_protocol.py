"""Every rule of the IMC1 datasheet (shared/protocol/imocap-udp-v1.md), property-based."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from schemas.batches import DEVICE_EULER, DEVICE_QUAT, IMU
from services.ingest.protocol import (
    DEG,
    LOADTXT_MIN_ROWS,
    MAX_DATAGRAM,
    REASONS,
    G,
    Parsed,
    count_records,
    parse_datagram,
    parse_datagrams,
)

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- strategies: valid records ------------------------------------------------------------------
units = st.from_regex(r"\A[A-Za-z0-9_-]{1,32}\Z", fullmatch=True)
sensors = st.integers(0, 15)
seqs = st.integers(0, 2**32 - 1)
t_uss = st.integers(0, 2**53)  # ingest accepts 0..2^53 (docs/ingest.md: bad_t_us)
LIMITS = {"R": [16.0] * 3 + [2000.0] * 3 + [4900.0] * 3, "E": [360.0, 90.0, 360.0]}


def fmt(x: float, style: int) -> str:
    """Decimal spellings a firmware may use: %g, repr, exponent, fixed, explicit +."""
    if style == 0:
        return f"{x:.6g}"
    if style == 1:
        return repr(float(x))
    if style == 2:
        return f"{x:.3e}"
    if style == 3:
        return f"{x:.4f}"
    return f"{x:+.5g}"


@st.composite
def values_for(draw, kind: str) -> list[float]:
    if kind == "Q":
        v = np.array([draw(st.floats(-1, 1)) for _ in range(4)])
        assume(np.linalg.norm(v) > 0.1)
        return list(v / np.linalg.norm(v))
    return [draw(st.floats(-lim, lim)) for lim in LIMITS[kind]]


@st.composite
def records(draw, kind: str | None = None) -> tuple[str, dict]:
    """A valid record line and what it must parse to (wire units)."""
    kind = kind or draw(st.sampled_from("RQE"))
    rec = {
        "unit": draw(units),
        "sensor": draw(sensors),
        "seq": draw(seqs),
        "t_us": draw(t_uss),
        "kind": kind,
    }
    style = draw(st.integers(0, 4))
    vals = draw(values_for(kind))
    texts = [fmt(v, style if kind != "Q" else 1) for v in vals]  # Q: keep the norm exact
    rec["values"] = [float(t) for t in texts]
    line = ",".join(
        ["IMC1", rec["unit"], str(rec["sensor"]), str(rec["seq"]), str(rec["t_us"]), kind, *texts]
    )
    return line, rec


def line_of(unit="imocap-3f2a9c", sensor=0, seq=1207, t_us=20116667, kind="R", values=None):
    if values is None:
        values = {"R": ["0.012", "-0.998", "0.031", "1.22", "-0.40", "0.05", "21.3", "-4.8",
                        "-38.9"], "Q": ["1", "0", "0", "0"], "E": ["10", "20", "30"],
                  "S": ["battery=87", "rate=60", "mode=STA"]}[kind]  # fmt: skip
    return ",".join(["IMC1", unit, str(sensor), str(seq), str(t_us), kind, *values])


def accepted_rows(p: Parsed) -> list[tuple]:
    """Every accepted data sample as (arrival position, unit, sensor, kind, seq, t_us, values)."""
    out = []
    for (unit, sensor, kind), arr in p.batches.items():
        for pos, row in zip(p.order[(unit, sensor, kind)].tolist(), arr, strict=True):
            if kind == "R":
                vals = [*row["acc"], *row["gyr"], *row["mag"]]
            else:
                vals = list(row["quat" if kind == "Q" else "euler"])
            out.append((pos, unit, sensor, kind, int(row["seq"]), int(row["t_us"]), vals))
    return sorted(out)


def reject_total(p: Parsed) -> int:
    return sum(p.rejected.values())


def single_reason(line: str | bytes) -> str:
    p = parse_datagram(line.encode() if isinstance(line, str) else line)
    assert p.accepted == 0 and reject_total(p) == 1, (line, p.rejected)
    return next(iter(p.rejected))


# --- valid records: exact values and SI conversion ----------------------------------------------
RAD_PER_DEG = math.pi / 180


def to_si(kind: str, v: list[float]) -> list[float]:
    """g -> m/s² (x 9.80665), deg/s and deg -> rad (x pi/180), µT and quaternions as sent."""
    if kind == "R":
        return [x * 9.80665 for x in v[:3]] + [x * RAD_PER_DEG for x in v[3:6]] + v[6:]
    if kind == "E":
        return [x * RAD_PER_DEG for x in v]
    return v


@FAST
@given(st.lists(records(), min_size=1, max_size=12), st.booleans(), st.booleans())
def test_valid_records_parse_exactly(recs, crlf, trailing) -> None:
    text = ("\r\n" if crlf else "\n").join(line for line, _ in recs) + ("\n" if trailing else "")
    data = text.encode()
    assume(len(data) <= MAX_DATAGRAM)
    p = parse_datagram(data, t_host_ns=123)
    assert p.rejected == {} and p.records == len(recs) == p.accepted
    got = accepted_rows(p)
    for (_, unit, sensor, kind, seq, t_us, vals), (_, want) in zip(got, recs, strict=True):
        assert (unit, sensor, kind, seq, t_us) == (
            want["unit"], want["sensor"], want["kind"], want["seq"], want["t_us"]
        )  # fmt: skip
        assert vals == to_si(kind, want["values"])  # exactly
    for (_, _, kind), arr in p.batches.items():
        assert arr.dtype == {"R": IMU, "Q": DEVICE_QUAT, "E": DEVICE_EULER}[kind].dtype
        assert (arr["t_host_ns"] == 123).all()


@FAST
@given(st.lists(records(), min_size=LOADTXT_MIN_ROWS, max_size=60), st.data())
def test_large_drains_convert_exactly(recs, data) -> None:
    """Drains large enough for the bulk float reader give float()'s values, and a bad value
    among them is still found and rejected alone."""
    lines = [line for line, _ in recs]
    bad = data.draw(st.sampled_from(["", "1.2.3", "--1", "1e999", "e5"]))
    k = data.draw(st.integers(0, len(lines) - 1))
    f = lines[k].split(",")
    f[6] = bad
    dgrams = [ln.encode() for ln in lines] + [",".join(f).encode()]
    p = parse_datagrams(dgrams, t_host_ns=list(range(len(dgrams))))
    assert p.accepted == len(recs) and sum(p.rejected.values()) == 1
    for (_, unit, sensor, kind, seq, _, vals), (_, want) in zip(
        accepted_rows(p), recs, strict=True
    ):
        assert (unit, sensor, kind, seq) == (want["unit"], want["sensor"], kind, want["seq"])
        assert vals == to_si(kind, want["values"])  # exactly, not approximately


def test_si_conversion_values() -> None:
    p = parse_datagram(
        b"IMC1,u,0,1,2,R,1,-0.5,0,180,-90,0,21.3,-4.8,-38.9\n"
        b"IMC1,u,1,1,2,E,180,-45,90\nIMC1,u,2,1,2,Q,0.5,0.5,0.5,0.5"
    )
    r = p.batches[("u", 0, "R")][0]
    np.testing.assert_array_equal(r["acc"], [9.80665, -4.903325, 0.0])
    np.testing.assert_allclose(r["gyr"], [math.pi, -math.pi / 2, 0.0], rtol=1e-15)
    np.testing.assert_array_equal(r["mag"], [21.3, -4.8, -38.9])  # µT as sent
    np.testing.assert_allclose(
        p.batches[("u", 1, "E")][0]["euler"], [math.pi, -math.pi / 4, math.pi / 2]
    )
    np.testing.assert_array_equal(p.batches[("u", 2, "Q")][0]["quat"], [0.5] * 4)
    assert math.pi / 180 == DEG and G == 9.80665


def test_datasheet_example() -> None:
    data = (
        b"IMC1,imocap-3f2a9c,0,1207,20116667,R,0.012,-0.998,0.031,1.22,-0.40,0.05,21.3,-4.8,-38.9\n"
        b"IMC1,imocap-3f2a9c,1,1207,20116667,R,0.007,-1.003,0.015,0.90,2.11,-0.33,19.8,-6.1,-39.4\n"
    )
    p = parse_datagram(data, t_host_ns=1_700_000_000_000_000_000)
    assert set(p.batches) == {("imocap-3f2a9c", 0, "R"), ("imocap-3f2a9c", 1, "R")}
    s1 = p.batches[("imocap-3f2a9c", 1, "R")][0]
    assert (s1["seq"], s1["t_us"], s1["t_host_ns"]) == (1207, 20116667, 1_700_000_000_000_000_000)
    np.testing.assert_allclose(s1["acc"], np.array([0.007, -1.003, 0.015]) * 9.80665)


def test_status_record() -> None:
    p = parse_datagram(line_of(kind="S", seq=9, t_us=55).encode(), t_host_ns=7)
    (s,) = p.status
    assert (s.unit, s.sensor, s.seq, s.t_us, s.t_host_ns) == ("imocap-3f2a9c", 0, 9, 55, 7)
    assert s.fields == {"battery": "87", "rate": "60", "mode": "STA"}
    assert p.batches == {}
    for bad in (["battery"], ["=5"], ["a=b=c"], ["a=b c"], ["a=1", ""]):
        assert single_reason(line_of(kind="S", values=bad)) == "bad_status"
    assert single_reason(line_of(kind="S", values=[])) == "field_count"


# --- header fields: ranges and syntax -----------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value", "ok"),
    [
        ("sensor", "0", True), ("sensor", "15", True), ("sensor", "16", False),
        ("sensor", "-1", False), ("sensor", "+1", False), ("sensor", "1.0", False),
        ("sensor", "", False), ("sensor", "a", False), ("sensor", "000007", False),
        ("seq", "0", True), ("seq", "4294967295", True), ("seq", "4294967296", False),
        ("seq", "-1", False), ("seq", "1e3", False), ("seq", "99999999999", False),
        ("t_us", "0", True), ("t_us", str(2**53), True), ("t_us", str(2**53 + 1), False),
        ("t_us", str(2**63 - 1), False), ("t_us", str(2**63), False),
        ("t_us", "9999999999999999999", False), ("t_us", "-5", False), ("t_us", " 5", False),
    ],
)  # fmt: skip
def test_integer_fields(field: str, value: str, ok: bool) -> None:
    args = {"sensor": 3, "seq": 10, "t_us": 100, field: value}
    p = parse_datagram(line_of(**args).encode())
    if ok:
        (arr,) = p.batches.values()
        assert int(arr[0][field] if field != "sensor" else next(iter(p.batches))[1]) == int(value)
    else:
        assert p.rejected == {f"bad_{field}": 1}


@given(st.integers(16, 10**5), st.integers(2**32, 10**10 - 1), st.integers(2**53 + 1, 10**19 - 1))
def test_integer_ranges_property(sensor: int, seq: int, t_us: int) -> None:
    assert single_reason(line_of(sensor=sensor)) == "bad_sensor"
    assert single_reason(line_of(seq=seq)) == "bad_seq"
    assert single_reason(line_of(t_us=t_us)) == "bad_t_us"


@pytest.mark.parametrize(
    ("unit", "ok"),
    [("a", True), ("x" * 32, True), ("A-z_09", True), ("x" * 33, False), ("", False),
     ("a b", False), ("a/b", False), ("a.b", False), ("a*", False), ("é", False)],
)  # fmt: skip
def test_unit_ids(unit: str, ok: bool) -> None:
    p = parse_datagram(line_of(unit=unit).encode())
    if ok:
        assert list(p.batches) == [(unit, 0, "R")]
    else:
        assert p.accepted == 0 and list(p.rejected) == ["non_ascii" if unit == "é" else "bad_unit"]


@pytest.mark.parametrize("magic", ["IMC2", "imc1", "", "IMC", " IMC1", "IMC1 "])
def test_magic(magic: str) -> None:
    assert single_reason(line_of().replace("IMC1", magic, 1)) == "bad_magic"


@pytest.mark.parametrize("kind", ["X", "r", "", "RR", "1"])
def test_unknown_kind(kind: str) -> None:
    assert single_reason(line_of(values=["1", "2", "3"]).replace(",R,", f",{kind},")) == "bad_kind"


# --- field counts -------------------------------------------------------------------------------
@given(st.sampled_from("RQE"), st.integers(0, 20))
@example("R", 8)
@example("R", 10)
@example("Q", 3)
@example("E", 4)
def test_field_count(kind: str, n: int) -> None:
    want = {"R": 9, "Q": 4, "E": 3}[kind]
    values = ["1" if kind == "Q" and i == 0 else "0" for i in range(n)]
    p = parse_datagram(line_of(kind=kind, values=values).encode())
    if n == want:
        assert p.accepted == 1 and p.rejected == {}
    else:
        assert p.rejected == {"field_count": 1} and p.accepted == 0


@pytest.mark.parametrize(
    "line", ["IMC1", "IMC1,u", "IMC1,u,0,1,2", "IMC1,u,0,1,2,R", "IMC1,u,0,1,2,R,"]
)
def test_truncated_records(line: str) -> None:
    assert single_reason(line) == "field_count"


# --- numbers ------------------------------------------------------------------------------------
BAD_NUMBERS = ["nan", "NaN", "-nan", "inf", "-inf", "+inf", "Infinity", "", " 1", "1 ", "1_0",
               "0x10", "0x1p3", "1e", "e5", "1.2.3", "--1", "+-1", "1e999", "-1e400", "1,", "1d5",
               "\t1", "1\r", "0b1", "½"]  # fmt: skip


@pytest.mark.parametrize("bad", BAD_NUMBERS)
@pytest.mark.parametrize("kind", ["R", "Q", "E"])
def test_non_numbers_rejected(kind: str, bad: str) -> None:
    good = line_of(kind=kind)
    fields = good.split(",")
    fields[7] = bad  # second value
    reason = single_reason(",".join(fields).encode("utf-8"))
    want = "non_ascii" if not bad.isascii() else "field_count" if "," in bad else "bad_number"
    assert reason == want


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="0123456789.eE+-", min_size=1, max_size=8), st.integers(0, 20))
def test_number_syntax_matches_python_decimal(token: str, neighbours: int) -> None:
    """Any token made of number characters is accepted iff it is one finite decimal number,
    with float()'s value, whether its drain is small or large (two conversion paths)."""
    try:
        ok = math.isfinite(float(token))
    except ValueError:
        ok = False
    in_range = not ok or abs(float(token)) <= 16  # the first value is ax, in g
    fields = line_of().split(",")
    fields[6] = token
    drain = [line_of(unit="other", seq=i).encode() for i in range(neighbours)]
    drain.append(",".join(fields).encode())
    p = parse_datagrams(drain, t_host_ns=[0] * len(drain))
    assert len(p.batches.get(("other", 0, "R"), ())) == neighbours
    if ok and in_range:
        assert p.rejected == {}
        assert p.batches[("imocap-3f2a9c", 0, "R")][0]["acc"][0] == float(token) * G
    else:
        assert ("imocap-3f2a9c", 0, "R") not in p.batches
        assert p.rejected == ({"bad_number": 1} if not ok else {"out_of_range": 1})


# --- physical ranges ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("index", "limit"), [(0, 16.0), (2, 16.0), (3, 2000.0), (5, 2000.0), (6, 4900.0), (8, 4900.0)]
)
@pytest.mark.parametrize("sign", [1, -1])
def test_raw_full_scale(index: int, limit: float, sign: int) -> None:
    for value, ok in ((limit, True), (limit * 1.0001, False), (limit * 10, False)):
        vals = ["0"] * 9
        vals[index] = repr(sign * value)
        p = parse_datagram(line_of(values=vals).encode())
        assert (p.accepted == 1) is ok, (index, value)
        if not ok:
            assert p.rejected == {"out_of_range": 1}


@pytest.mark.parametrize(
    ("euler", "ok"),
    [([360, 90, 360], True), ([-360, -90, -360], True), ([360.01, 0, 0], False),
     ([0, 90.001, 0], False), ([0, -91, 0], False), ([0, 0, -360.5], False), ([0, 0, 0], True)],
)  # fmt: skip
def test_euler_ranges(euler: list[float], ok: bool) -> None:
    p = parse_datagram(line_of(kind="E", values=[repr(float(v)) for v in euler]).encode())
    assert (p.accepted == 1) is ok
    if not ok:
        assert p.rejected == {"out_of_range": 1}


@given(st.floats(0.5, 1.5), st.integers(0, 3))
def test_quaternion_norm(scale: float, axis: int) -> None:
    q = [0.0] * 4
    q[axis] = scale
    p = parse_datagram(line_of(kind="Q", values=[repr(v) for v in q]).encode())
    if abs(scale - 1) <= 1e-3:
        assert p.accepted == 1
    else:
        assert p.rejected == {"quat_norm": 1}


def test_quaternion_norm_boundary() -> None:
    assert parse_datagram(line_of(kind="Q", values=["1.0009", "0", "0", "0"]).encode()).accepted
    assert not parse_datagram(line_of(kind="Q", values=["1.0011", "0", "0", "0"]).encode()).accepted
    assert not parse_datagram(line_of(kind="Q", values=["0.9989", "0", "0", "0"]).encode()).accepted


# --- ASCII, separators, size --------------------------------------------------------------------
@FAST
@given(st.lists(records(), min_size=2, max_size=6), st.data())
def test_non_ascii_byte_rejects_only_its_record(recs, data) -> None:
    lines = [line.encode() for line, _ in recs]
    k = data.draw(st.integers(0, len(lines) - 1))
    at = data.draw(st.integers(0, len(lines[k])))
    byte = bytes([data.draw(st.integers(0x80, 0xFF))])
    lines[k] = lines[k][:at] + byte + lines[k][at:]
    dgram = b"\n".join(lines)
    assume(len(dgram) <= MAX_DATAGRAM)
    p = parse_datagram(dgram)
    assert p.rejected == {"non_ascii": 1}
    assert p.accepted == len(recs) - 1
    kept = {(r["unit"], r["sensor"], r["seq"]) for i, (_, r) in enumerate(recs) if i != k}
    assert {(u, s, q) for _, u, s, _, q, _, _ in accepted_rows(p)} == kept


def test_separators() -> None:
    a, b = line_of(seq=1), line_of(seq=2)
    for text, n_ok, empty in [
        (f"{a}\n{b}", 2, 0), (f"{a}\n{b}\n", 2, 0), (f"{a}\r\n{b}\r\n", 2, 0),
        (f"{a}\r\n{b}", 2, 0), (f"{a}\n\n{b}", 2, 1), (f"{a}\n{b}\n\n", 2, 1), ("", 0, 1),
        ("\n", 0, 1), ("\r\n", 0, 1), (f"{a}\r\r\n{b}", 1, 0),
    ]:  # fmt: skip
        p = parse_datagram(text.encode())
        assert p.accepted == n_ok, text
        assert p.rejected.get("empty", 0) == empty, text
        assert p.records == count_records(text.encode()) == n_ok + reject_total(p)
    # A lone CR is not a separator: the two records run into one with too many fields.
    assert parse_datagram(f"{a}\r{b}".encode()).rejected == {"field_count": 1}
    assert parse_datagram(f"{a}\r,1\n{b}".encode()).rejected == {"field_count": 1}


def test_oversize_datagram_rejected_whole() -> None:
    line = line_of()
    n = MAX_DATAGRAM // (len(line) + 1)
    fits = "\n".join([line] * n).encode()
    pad = MAX_DATAGRAM - len(fits)
    exact = fits + b"\n" + b"x" * (pad - 1) if pad > 1 else fits
    assert len(exact) == MAX_DATAGRAM
    p = parse_datagram(exact)
    assert p.accepted == n and p.oversize_datagrams == 0
    over = exact + b"y"
    p = parse_datagram(over)
    assert p.accepted == 0 and p.oversize_datagrams == 1
    assert p.rejected == {"oversize": n + 1} and p.records == n + 1


@given(st.integers(MAX_DATAGRAM + 1, 9000), st.booleans())
def test_oversize_property(size: int, ascii_only: bool) -> None:
    line = (line_of() + "\n").encode()
    data = (line * (size // len(line) + 1))[:size]
    if not ascii_only:
        data = data[:-1] + b"\xff"
    p = parse_datagram(data)
    assert p.accepted == 0 and p.oversize_datagrams == 1
    assert p.rejected == {"oversize": count_records(data)}


# --- mixed good and bad, fuzzing ----------------------------------------------------------------
BAD_LINES = {
    "bad_magic": "IMC2,u,0,1,2,R,0,0,0,0,0,0,0,0,0",
    "field_count": "IMC1,u,0,1,2,R,0,0,0",
    "bad_unit": "IMC1,u!,0,1,2,R,0,0,0,0,0,0,0,0,0",
    "bad_sensor": "IMC1,u,16,1,2,R,0,0,0,0,0,0,0,0,0",
    "bad_seq": "IMC1,u,0,4294967296,2,R,0,0,0,0,0,0,0,0,0",
    "bad_t_us": f"IMC1,u,0,1,{2**63},R,0,0,0,0,0,0,0,0,0",
    "bad_kind": "IMC1,u,0,1,2,Z,0,0,0",
    "bad_number": "IMC1,u,0,1,2,R,nan,0,0,0,0,0,0,0,0",
    "out_of_range": "IMC1,u,0,1,2,R,17,0,0,0,0,0,0,0,0",
    "quat_norm": "IMC1,u,0,1,2,Q,0.9,0,0,0",
    "bad_status": "IMC1,u,0,1,2,S,battery",
    "empty": "",
    "non_ascii": "IMC1,u,0,1,2,R,0,0,0,0,0,0,0,0,0\xb0",
}


def test_every_reason_is_known() -> None:
    assert set(BAD_LINES) | {"oversize"} == set(REASONS)
    for reason, line in BAD_LINES.items():
        assert single_reason(line.encode("latin-1")) == reason


@FAST
@given(
    st.lists(
        st.one_of(records().map(lambda r: (r[0], True)),
                  st.sampled_from(sorted(BAD_LINES.items())).map(lambda kv: (kv[1], False))),
        min_size=1, max_size=12,
    )
)  # fmt: skip
def test_mixed_good_and_bad(items) -> None:
    data = "".join(line + "\n" for line, _ in items).encode("latin-1")
    assume(len(data) <= MAX_DATAGRAM)
    p = parse_datagram(data)
    n_good = sum(ok for _, ok in items)
    assert p.accepted == n_good
    assert reject_total(p) == len(items) - n_good
    want = {}
    for line, ok in items:
        if not ok:
            r = next(k for k, v in BAD_LINES.items() if v == line)
            want[r] = want.get(r, 0) + 1
    assert dict(p.rejected) == want
    # Same records, same verdicts, whether the good ones arrive together or one per datagram.
    q = parse_datagrams([line.encode("latin-1") for line, _ in items], t_host_ns=[0] * len(items))
    assert dict(q.rejected) == want
    assert [r[1:] for r in accepted_rows(p)] == [r[1:] for r in accepted_rows(q)]


@FAST
@given(st.lists(records(), min_size=1, max_size=8), st.data())
def test_mutated_records_never_crash_and_all_are_counted(recs, data) -> None:
    lines = [bytearray(line.encode()) for line, _ in recs]
    for _ in range(data.draw(st.integers(1, 4))):
        k = data.draw(st.integers(0, len(lines) - 1))
        if not lines[k]:
            continue
        at = data.draw(st.integers(0, len(lines[k]) - 1))
        op = data.draw(st.integers(0, 2))
        if op == 0:
            lines[k][at] = data.draw(st.integers(0, 255))
        elif op == 1:
            del lines[k][at]
        else:
            lines[k][at:at] = data.draw(st.sampled_from([b",", b"\n", b"\r", b"x", b"9", b"."]))
    dgram = b"\n".join(bytes(x) for x in lines)
    p = parse_datagram(dgram)
    assert p.records == count_records(dgram) == p.accepted + reject_total(p)
    assert set(p.rejected) <= set(REASONS)
    if len(dgram) + 2 > MAX_DATAGRAM:
        return
    # The whole-datagram path and the line-by-line path give the same verdicts: one record per
    # datagram, and a datagram that a non-ASCII record forces onto the slow path.
    parts = dgram[:-1].split(b"\n") if dgram.endswith(b"\n") else dgram.split(b"\n")
    q = parse_datagrams(parts, t_host_ns=[0] * len(parts))
    slow = parse_datagram(dgram + (b"\xff" if dgram.endswith(b"\n") else b"\n\xff"))
    assert q.rejected == p.rejected
    assert slow.rejected == p.rejected + Counter(non_ascii=1)
    rows = [r[1:] for r in accepted_rows(p)]
    assert [r[1:] for r in accepted_rows(q)] == rows == [r[1:] for r in accepted_rows(slow)]
    assert [(s.unit, s.seq, s.fields) for s in p.status] == [
        (s.unit, s.seq, s.fields) for s in slow.status
    ]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=1600), min_size=1, max_size=5))
def test_random_bytes_never_crash(datagrams: list[bytes]) -> None:
    p = parse_datagrams(datagrams, t_host_ns=list(range(len(datagrams))))
    assert p.records == sum(count_records(d) for d in datagrams) == p.accepted + reject_total(p)
    assert set(p.rejected) <= set(REASONS)


# --- grouping and order -------------------------------------------------------------------------
def test_grouping_keeps_arrival_order_across_datagrams() -> None:
    d1 = "\n".join([line_of(unit="a", sensor=0, seq=1), line_of(unit="b", sensor=0, seq=7),
                    line_of(unit="a", sensor=1, seq=1, kind="Q")])  # fmt: skip
    d2 = "\n".join([line_of(unit="a", sensor=0, seq=2), line_of(unit="a", sensor=0, seq=3,
                    kind="S"), line_of(unit="b", sensor=0, seq=8)])  # fmt: skip
    p = parse_datagrams([d1.encode(), d2.encode()], t_host_ns=[10, 20])
    assert set(p.batches) == {("a", 0, "R"), ("b", 0, "R"), ("a", 1, "Q")}
    a0 = p.batches[("a", 0, "R")]
    assert a0["seq"].tolist() == [1, 2] and a0["t_host_ns"].tolist() == [10, 20]
    assert p.order[("a", 0, "R")].tolist() == [0, 3]
    assert p.order[("b", 0, "R")].tolist() == [1, 5]
    assert p.order[("a", 1, "Q")].tolist() == [2]
    (s,) = p.status
    assert (s.index, s.seq, s.t_host_ns) == (4, 3, 20)


def test_t_host_ns_per_datagram_length_checked() -> None:
    with pytest.raises(ValueError):
        parse_datagrams([b"x", b"y"], t_host_ns=[1])
