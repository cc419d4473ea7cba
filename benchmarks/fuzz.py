"""Wire and bus fuzzers against a real `kinestream run` (issue 11).

    python benchmarks/fuzz.py [--datagrams 1000000] [--bus 200000] [--beds 4] [--seed 1]
                              [--min-seconds 20] [--keep DIR]

One fresh `kinestream run --config clinic.toml --data DIR` (default settings but ingest's
health period, 0.2 s, so the sender can pace itself on ingest's progress; loopback, explicit
tcp/127.0.0.1 Zenoh endpoints, no multicast scouting). A good stream of simulated patients
(`capacity.build_wire`: N beds x 1 unit x 2 sensors x 120 Hz, a 5 s still pose and then
movement, real time) goes to ingest's UDP port; between its datagrams go

- the wire fuzzer's hostile datagrams (`WireFuzzer`), as fast as ingest takes them (at most
  `INFLIGHT_BYTES` of datagrams not yet counted in ingest's health, so the kernel's receive
  buffer never overflows and a good datagram is never lost to it):
  - `boundary`: every field of the datagram format at and past its limits (t_us 0, 2^53,
    2^53+1, 2^63-1, 2^64, negative; seq 2^32-1, 2^32; sensor 15, 16; unit ids of 32 and 33
    characters and outside the grammar; NaN, inf, 1e999, hex; full-scale values and just
    beyond; quaternion norms; status pairs; empty, 1472- and 1473-byte and 64 KB datagrams;
    CR/LF placement). Each case's outcome is written down by hand (`BOUNDARY`): the rejections
    counted by reason must be exactly those; the rejected ones often carry a good unit's id
    (a refused record must not disturb its unit's stream);
  - `dup`: a good datagram sent again (its records are duplicates: counted per sensor, not
    published), and `spoof`: a good record again with the same seq and t_us but other values
    (a duplicate too: the first one stays, bit for bit);
  - `random`: random bytes, random text of the record alphabet; `mutated`: records of made-up
    units (`fz-*`, never a good unit's id) with bit flips, truncation, splices, duplicated,
    dropped or inserted fields and bytes. Their outcome is not written down: the parser's own
    verdict on each datagram (`parse_datagrams`, the oracle) must be what the live service
    counted — no record lost or counted twice by the edge;
- and, with `--bus N`, the bus fuzzer's payloads (`BusFuzzer`) on every key the services
  subscribe to (bundles of every stage, commands, calibrations, calibrate and assignment
  queries with payloads, health, events, summaries, status, keys outside the grammar).

Checked at the end, and printed (the last line is one JSON object with every figure):
- crashes: the services of `kinestream run` are the processes it started (no restart, no
  exit), and its output holds no traceback;
- every good sample delivered exactly: the IMU samples in each bed's MCAP file equal those the
  good sender sent (seq, t_us and every value's bits, in SI units: g x 9.80665, deg/s x pi/180),
  each once; every frame has its joint angles (recorded, once each);
- ingest's health: every datagram counted, rejected + accepted = records sent, the rejections
  by reason = the boundary cases' + the oracle's, the duplicates per good sensor = those sent,
  nothing lost, no host drops;
- each service's refusal counters (fusion decode_errors, kinematics rejected by reason,
  recorder decode_errors/unrouted) against the bus payloads sent.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import capacity  # the good stream and the recordings' reader
import numpy as np
from _local import ROOT, free_port

sys.path.insert(0, str(ROOT))

SITE = "capacity"  # capacity.clinic_toml's site
G = 9.80665
DEG = math.pi / 180.0
MAX_DATAGRAM = 1472
INFLIGHT_BYTES = 2_500_000  # datagram bytes (with a kernel overhead each) not yet acknowledged
SKB_OVERHEAD = 1_024  # bytes the kernel charges a datagram beyond its payload, rounded up
HEALTH_PERIOD_S = 0.2  # ingest's health period in a fuzz run: the sender's acknowledgements


# --- the wire fuzzer -------------------------------------------------------------------------
R_VALUES = "0.012,-0.998,0.031,1.22,-0.40,0.05,21.3,-4.8,-38.9"
FUZZ_UNITS = tuple(f"fz-{i}" for i in range(8))  # the mutators' units: never a good unit's id
BOUNDARY_UNIT = "fzb"  # accepted boundary records' unit (and its 32-character sibling)
LONG_UNIT = "Z" * 32


def _rec(unit="U", sensor="0", seq="1", t_us="1000", kind="R", values=R_VALUES) -> str:
    return f"IMC1,{unit},{sensor},{seq},{t_us},{kind},{values}"


def _r(i: int, v: str) -> str:
    """R values with value i replaced by `v`."""
    vals = R_VALUES.split(",")
    vals[i] = v
    return ",".join(vals)


# Boundary cases: (name, records joined by "\n" into one datagram, the expected reason of each
# record; None = accepted). "U" is replaced by a good unit's id for rejected records (a refused
# record must not disturb the unit it names) and by the boundary unit for accepted ones.
BOUNDARY: list[tuple[str, list[str], list[str | None]]] = []


def _case(name: str, record: str, reason: str | None) -> None:
    BOUNDARY.append((name, [record], [reason]))


for _v, _why in (
    ("0", None), ("0" * 19, None), (str(2**53), None), (str(2**53 + 1), "bad_t_us"),
    (str(2**63 - 1), "bad_t_us"), (str(2**63), "bad_t_us"), (str(2**64), "bad_t_us"),
    ("9" * 19, "bad_t_us"), ("-1", "bad_t_us"), ("", "bad_t_us"), ("1e6", "bad_t_us"),
    (" 5", "bad_t_us"), ("+5", "bad_t_us"), ("1.0", "bad_t_us"),
):  # fmt: skip
    _case(f"t_us={_v!r}", _rec(t_us=_v), _why)
for _v, _why in (
    ("0", None), (str(2**32 - 1), None), (str(2**32), "bad_seq"), ("9" * 10, "bad_seq"),
    ("9" * 11, "bad_seq"), ("-1", "bad_seq"), ("", "bad_seq"), ("1.0", "bad_seq"),
    (str(2**63), "bad_seq"),
):  # fmt: skip
    _case(f"seq={_v!r}", _rec(seq=_v), _why)
for _v, _why in (
    ("0", None), ("15", None), ("00015", None), ("16", "bad_sensor"), ("000015", "bad_sensor"),
    ("99999", "bad_sensor"), ("-1", "bad_sensor"), ("", "bad_sensor"), ("1.0", "bad_sensor"),
    (str(2**63), "bad_sensor"),
):  # fmt: skip
    _case(f"sensor={_v!r}", _rec(sensor=_v), _why)
for _v, _why in (
    (LONG_UNIT, None), ("Z" * 33, "bad_unit"), ("", "bad_unit"), ("a.b", "bad_unit"),
    ("..", "bad_unit"), ("a b", "bad_unit"), ("a/b", "bad_unit"), ("a*", "bad_unit"),
    ("$x", "bad_unit"), ("Z" * 70, "bad_unit"), ("\u00fc", "non_ascii"),
):  # fmt: skip
    _case(f"unit={_v!r}", _rec(unit=_v), _why)
for _v, _why in (
    ("X", "bad_kind"), ("r", "bad_kind"), ("RR", "bad_kind"), ("", "bad_kind"),
    ("Q", "field_count"), ("E", "field_count"), ("S", "bad_status"),
):  # fmt: skip
    _case(f"kind={_v!r}", _rec(kind=_v), _why)
for _v, _why in (("IMC2", "bad_magic"), ("imc1", "bad_magic"), ("", "bad_magic"),
                 ("IMC1 ", "bad_magic"), ("IMC", "bad_magic")):  # fmt: skip
    _case(f"magic={_v!r}", _rec().replace("IMC1", _v, 1), _why)
for _n, _why in ((8, "field_count"), (10, "field_count"), (0, "field_count")):
    _case(f"R with {_n} values", _rec(values=",".join(["0.5"] * _n)), _why)
_case("header only", "IMC1,U,0,1,1000", "field_count")
_case("magic only", "IMC1", "field_count")
for _i, _v, _why in (
    (0, "nan", "bad_number"), (0, "NaN", "bad_number"), (1, "inf", "bad_number"),
    (2, "-inf", "bad_number"), (3, "Infinity", "bad_number"), (4, "1e999", "bad_number"),
    (5, "-1e999", "bad_number"), (6, "", "bad_number"), (7, "0x10", "bad_number"),
    (8, "1_0", "bad_number"), (0, "1.2.3", "bad_number"), (1, "e", "bad_number"),
    (2, "1e", "bad_number"), (3, "--1", "bad_number"), (4, ".", "bad_number"),
    (5, "+", "bad_number"), (6, "1 ", "bad_number"), (7, "\x00", "bad_number"),
    (0, "+.5", None), (1, "7.", None), (2, "-0", None), (3, "1e-320", None),
    (0, "16", None), (1, "-16", None), (2, "16.0001", "out_of_range"),
    (3, "2000", None), (4, "-2000", None), (5, "2000.001", "out_of_range"),
    (6, "4900", None), (7, "-4900", None), (8, "4900.0001", "out_of_range"),
    (8, "1E+05", "out_of_range"), (0, "1e308", "out_of_range"),
    (0, "0." + "0" * 300 + "1", None),
):  # fmt: skip
    _case(f"R value {_i}={_v[:12]!r}", _rec(values=_r(_i, _v)), _why)
for _v, _why in (
    ("1,0,0,0", None), ("0,0,0,-1", None), ("0.5,0.5,0.5,0.5", None), ("1.0009,0,0,0", None),
    ("1.0011,0,0,0", "quat_norm"), ("0,0,0,0", "quat_norm"), ("2,0,0,0", "quat_norm"),
    ("nan,0,0,0", "bad_number"), ("1,0,0", "field_count"), ("1,0,0,0,0", "field_count"),
    ("1e999,0,0,0", "bad_number"),
):  # fmt: skip
    _case(f"Q {_v}", _rec(kind="Q", values=_v), _why)
for _v, _why in (
    ("360,90,360", None), ("-360,-90,-360", None), ("360.001,0,0", "out_of_range"),
    ("0,90.001,0", "out_of_range"), ("0,0,-360.001", "out_of_range"), ("0,0", "field_count"),
    ("inf,0,0", "bad_number"),
):  # fmt: skip
    _case(f"E {_v}", _rec(kind="E", values=_v), _why)
for _v, _why in (
    ("battery=87,rate=60,mode=STA", None), ("k=", None), ("a.b-c_d=!~", None),
    ("K" * 32 + "=" + "v" * 64, None), ("=v", "bad_status"), ("k=v w", "bad_status"),
    ("K" * 33 + "=1", "bad_status"), ("k=" + "v" * 65, "bad_status"), ("k=v,", "bad_status"),
    ("k", "bad_status"), ("k=a=b", "bad_status"), ("", "bad_status"),
):  # fmt: skip
    _case(f"S {_v[:16]!r}", _rec(kind="S", values=_v), _why)
# Datagram-level cases: separators, CRs, mixtures, sizes.
BOUNDARY += [
    ("empty datagram", [""], ["empty"]),
    ("two good, CRLF", [_rec(seq="7") + "\r", _rec(seq="8") + "\r", ""], [None, None]),
    ("CR CR LF", [_rec() + "\r\r", ""], ["bad_number"]),
    ("blank line inside", [_rec(seq="9"), "", _rec(seq="10")], [None, "empty", None]),
    ("good, bad, good", [_rec(seq="11"), _rec(t_us="-5"), _rec(seq="12")],
     [None, "bad_t_us", None]),
    ("non-ASCII beside good", [_rec(seq="13"), _rec(values=_r(0, "1\u00b5")), _rec(seq="14")],
     [None, "non_ascii", None]),
]  # fmt: skip
del _v, _why, _i, _n


def _pad_to(size: int) -> str:
    """One accepted R record of exactly `size` bytes (a long zero-padded number)."""
    base = _rec(unit=BOUNDARY_UNIT, values=_r(0, "0.1"))
    return base.replace(",0.1,", ",0." + "0" * (size - len(base)) + "1,", 1)


@dataclass
class Hostile:
    """One hostile datagram: its category, bytes and, where written down, the reason of each of
    its records (None = accepted); `reasons` None: the oracle decides."""

    category: str
    data: bytes
    reasons: list[str | None] | None


class WireFuzzer:
    """Seeded hostile datagrams (see the module doc). `good_units`: the good stream's unit
    ids, named by refused boundary records; `datagram(i)` the i-th hostile datagram."""

    MIX = (
        ("boundary", 0.25),
        ("random", 0.2),
        ("text", 0.1),
        ("mutated", 0.41),
        ("new_unit", 0.04),
    )

    def __init__(self, seed: int, good_units: list[str], victim: str | None = None) -> None:
        self.rng = random.Random(seed)
        self.good_units = good_units
        self.victim = victim  # a good unit that also gets spoofed valid records (`victim`)
        self.seq = 0
        self._cases = [self._instantiate(c) for c in BOUNDARY]
        self._cases += self._size_cases()
        names, weights = zip(*self.MIX, strict=True)
        self._names, self._weights = names, weights

    def preamble(self) -> list[bytes]:
        """Datagrams to send first: one accepted record of every boundary unit and sensor, so
        that a full sensor table (made-up units fill it) never refuses a boundary record."""
        out = []
        for unit in (BOUNDARY_UNIT, LONG_UNIT):
            recs = [_rec(unit=unit, sensor=str(s), seq="1", t_us="1") for s in range(16)]
            out += [("\n".join(recs[:8])).encode(), ("\n".join(recs[8:])).encode()]
        return out

    def _instantiate(self, case) -> tuple[str, list[str], list[str | None]]:
        name, records, reasons = case
        return name, records, reasons

    def _size_cases(self) -> list[tuple[str, list[str], list[str | None]]]:
        one = _pad_to(MAX_DATAGRAM)
        assert len(one) == MAX_DATAGRAM
        big = [_rec(seq=str(i)) for i in range(600)]  # ~40 KB, 600 records
        n = MAX_DATAGRAM // (len(_rec(unit=BOUNDARY_UNIT)) + 1) + 1
        just = [_rec(seq=str(i)) for i in range(n)]  # a little over 1472 bytes
        return [
            ("1472 bytes", [one], [None]),
            ("1473 bytes", [_pad_to(MAX_DATAGRAM + 1)], ["oversize"]),
            ("1473 bytes, CRLF", [_pad_to(MAX_DATAGRAM - 1) + "\r", ""], ["oversize"]),
            ("oversize of many good", just, ["oversize"] * n),
            ("40 KB", big, ["oversize"] * len(big)),
        ]

    def _boundary(self) -> Hostile:
        _, records, reasons = self.rng.choice(self._cases)
        good = self.rng.choice(self.good_units)
        self.seq += 1
        out = []
        for rec, why in zip(records, reasons + [None] * (len(records) - len(reasons)), strict=True):
            if why is None:  # accepted: the boundary unit's own stream, fresh seq/t_us
                unit = LONG_UNIT if LONG_UNIT in rec else BOUNDARY_UNIT
                rec = rec.replace("IMC1,U,", f"IMC1,{unit},", 1)
            else:  # refused: it names a good unit (and sensor 0 or 1)
                rec = rec.replace("IMC1,U,0,", f"IMC1,{good},{self.rng.randrange(2)},", 1)
                rec = rec.replace("IMC1,U,", f"IMC1,{good},", 1)
            out.append(rec)
        data = "\n".join(out).encode("utf-8")
        return Hostile("boundary", data, list(reasons))

    def _good_like(self) -> str:
        """A valid record of a made-up unit, of any kind."""
        r = self.rng
        unit = r.choice(FUZZ_UNITS)
        kind = r.choice("RRRQES")
        if kind == "R":
            vals = ",".join(f"{r.uniform(-2, 2):.4f}" for _ in range(9))
        elif kind == "Q":
            q = np.array([r.gauss(0, 1) for _ in range(4)])
            vals = ",".join(f"{v:.6f}" for v in q / np.linalg.norm(q))
        elif kind == "E":
            vals = f"{r.uniform(-180, 180):.2f},{r.uniform(-90, 90):.2f},{r.uniform(-180, 180):.2f}"
        else:
            vals = f"battery={r.randrange(101)},rate=60,mode=STA"
        self.seq += 1
        return _rec(unit=unit, sensor=str(r.randrange(4)), seq=str(self.seq),
                    t_us=str(1_000_000 + self.seq * 8333), kind=kind, values=vals)  # fmt: skip

    def _mutated(self) -> Hostile:
        r = self.rng
        recs = [self._good_like() for _ in range(r.choice((1, 1, 2, 3, 8)))]
        data = bytearray("\n".join(recs).encode())
        for _ in range(r.choice((1, 1, 2, 3))):
            op = r.randrange(8)
            if op == 0 and data:  # bit flips
                for _ in range(r.randint(1, 3)):
                    i = r.randrange(len(data))
                    data[i] ^= 1 << r.randrange(8)
            elif op == 1 and data:  # truncation
                data = data[: r.randrange(len(data) + 1)]
            elif op == 2:  # splice with another record
                other = self._good_like().encode()
                data = data[: r.randrange(len(data) + 1)] + other[r.randrange(len(other) + 1) :]
            elif op in (3, 4):  # a field duplicated or dropped
                fields = data.split(b",")
                i = r.randrange(len(fields))
                if op == 3:
                    fields.insert(i, fields[i])
                elif len(fields) > 1:
                    del fields[i]
                data = bytearray(b",".join(fields))
            elif op == 5:  # a byte inserted
                i = r.randrange(len(data) + 1)
                data[i:i] = bytes([r.choice(b",\n\r.-+eE0123456789\x00\xff ")])
            elif op == 6:  # a field replaced by a boundary value
                fields = data.split(b",")
                i = r.randrange(len(fields))
                fields[i] = r.choice(
                    [b"", b"nan", b"inf", b"-1", b"1e999", str(2**63 - 1).encode(),
                     str(2**64).encode(), str(2**32).encode(), b"16", b"Z" * 33]
                )  # fmt: skip
                data = bytearray(b",".join(fields))
            else:  # records repeated (within one datagram)
                data = data + b"\n" + data
        return Hostile("mutated", bytes(data[:65507]), None)

    def _random(self) -> Hostile:
        r = self.rng
        n = r.choice((0, 1, 7, 64, 300, 1000, 1472, 1473, r.randrange(3000)))
        return Hostile("random", r.randbytes(n), None)

    def _text(self) -> Hostile:
        r = self.rng
        alphabet = "IMC1,RQES\n\r0123456789.-+eE=_abcdefz"
        n = r.choice((1, 20, 80, 400, 1400))
        return Hostile("text", "".join(r.choices(alphabet, k=n)).encode(), None)

    def _new_unit(self) -> Hostile:
        """Valid records of ever new made-up units: they fill the sensor table (1,024), then
        new sensors are refused (`sensor_limit`) while the tracked ones go on."""
        self.seq += 1
        unit = f"fzn-{self.seq}"
        recs = [_rec(unit=unit, sensor=str(s), seq="5", t_us="7") for s in range(4)]
        return Hostile("new_unit", "\n".join(recs).encode(), None)

    def _victim(self) -> Hostile:
        """Valid records that name the victim unit with boundary values (t_us 0 and 2^53, seq
        2^32-1, full-scale values): accepted and published (ingest cannot tell them from the
        unit's), so fusion's clock and filters meet them on an assigned sensor."""
        r = self.rng
        t_us = r.choice(["0", "1", str(2**53), str(2**53 - 1), str(2**52)])
        seq = r.choice(["0", str(2**32 - 1), str(2**31)])
        vals = r.choice(
            [R_VALUES, "16,-16,16,2000,-2000,2000,4900,-4900,4900", "0,0,0,0,0,0,0,0,0"]
        )
        recs = [
            _rec(unit=self.victim, sensor=str(s), seq=seq, t_us=t_us, values=vals) for s in (0, 1)
        ]
        return Hostile("victim", "\n".join(recs).encode(), None)

    def datagram(self) -> Hostile:
        if self.victim is not None and self.rng.random() < 0.02:
            return self._victim()
        kind = self.rng.choices(self._names, self._weights)[0]
        return getattr(self, f"_{kind}")()


def count_records(data: bytes) -> int:
    """How many records a datagram holds for the datasheet (an empty datagram is one record)."""
    nl = data.count(b"\n")
    return nl if data.endswith(b"\n") else nl + 1


# --- the good stream and what must come out ----------------------------------------------------
_GOOD_RE = re.compile(rb"^IMC1,([^,]+),(\d+),(\d+),(\d+),R,(.*)$")


@dataclass
class GoodSamples:
    """The good sender's IMU samples per (unit, sensor), as ingest must publish them: seq, t_us,
    acc (m/s²), gyr (rad/s), mag (µT); parsed here with `float()` and the datasheet's factors,
    independently of services/ingest."""

    rows: dict[tuple[str, int], list[tuple]] = field(default_factory=dict)

    def add(self, datagram: bytes) -> None:
        for line in datagram.split(b"\n"):
            m = _GOOD_RE.match(line)
            assert m, line
            unit, sensor, seq, t_us, vals = m.groups()
            v = [float(x) for x in vals.split(b",")]
            self.rows.setdefault((unit.decode(), int(sensor)), []).append(
                (int(seq), int(t_us), [x * G for x in v[0:3]], [x * DEG for x in v[3:6]], v[6:9])
            )

    def arrays(self) -> dict[tuple[str, int], dict[str, np.ndarray]]:
        out = {}
        for k, rows in self.rows.items():
            out[k] = {
                "seq": np.array([r[0] for r in rows], dtype=np.uint32),
                "t_us": np.array([r[1] for r in rows], dtype=np.int64),
                "acc": np.array([r[2] for r in rows], dtype=np.float64),
                "gyr": np.array([r[3] for r in rows], dtype=np.float64),
                "mag": np.array([r[4] for r in rows], dtype=np.float64),
            }
        return out

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.rows.values())


def recorded_imu(bed_dir: Path) -> dict[tuple[str, int], np.ndarray]:
    """Every IMU sample in a bed's MCAP files per (unit, sensor), in recorded order."""
    from recording.format import BATCH_ENCODING
    from recording.reader import scan
    from schemas import batches, keys

    parts: dict[tuple[str, int], list[np.ndarray]] = {}
    for path in sorted(bed_dir.glob("*.mcap")):
        for _, ch, msg in scan(path):
            if ch.message_encoding != BATCH_ENCODING or not ch.topic.endswith("/imu"):
                continue
            p = keys.parse(ch.topic)
            _, a = batches.decode(msg.data, expect=batches.IMU)
            parts.setdefault((p["unit"], int(p["sensor"])), []).append(a.copy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def recorded_joints(bed_dir: Path, joint: str = "right_elbow") -> tuple[np.ndarray, bool]:
    """t_ns of a joint's recorded samples, and whether the bed's static calibration was
    accepted (the recording also holds what the bus fuzzer put on the bed's keys: JSON that
    is no message is skipped here)."""
    from recording.format import BATCH_ENCODING
    from recording.reader import scan
    from schemas import batches, keys
    from schemas.errors import KinestreamError
    from schemas.messages import Calibration, from_bytes

    parts, calibrated = [], False
    for path in sorted(bed_dir.glob("*.mcap")):
        for _, ch, msg in scan(path):
            try:
                p = keys.parse(ch.topic)
            except ValueError:
                continue
            if ch.message_encoding == BATCH_ENCODING and p.get("leaf") == "joint":
                if p.get("name") == joint:
                    parts.append(batches.decode(msg.data, expect=batches.JOINT)[1]["t_ns"])
            elif p.get("leaf") == "calibration" and not calibrated:
                try:
                    cal = from_bytes(Calibration, msg.data)
                except KinestreamError:
                    continue
                calibrated = cal.ok and cal.method == "static" and cal.bed == bed_dir.name
    return (np.concatenate(parts) if parts else np.zeros(0, np.int64)), calibrated


def compare_good(
    expected: GoodSamples, data_dir: Path, beds: int, *, victim: str | None = None
) -> dict:
    """Good samples recorded exactly (bits of every field, each once) per good sensor. The
    victim unit's recording also holds the spoofed records that named it (`spoofed`): its good
    samples must all be there too, exactly."""
    want = expected.arrays()
    exact = mismatched = missing = extra = spoofed = repeated = 0
    problems: list[str] = []
    for b in range(beds):
        got_all = recorded_imu(data_dir / SITE / capacity.bed_id(b))
        for key in [k for k in want if k[0] == capacity.unit_id(b)]:
            w, got = want[key], got_all.get(key)
            n = len(w["seq"])
            if got is None:
                missing += n
                problems.append(f"{key}: nothing recorded")
                continue
            if key[0] == victim:
                mine = np.isin(got["t_us"], w["t_us"])
                spoofed += int((~mine).sum())
                got = got[mine]
                # A replay of its good records that lands as a plain step forward of a spoofed
                # record (seq 0, t_us 0: any later record "fits") is published again: the first
                # of each is the one that came first, the original.
                _, first = np.unique(got["t_us"], return_index=True)
                repeated += len(got) - len(first)
                got = got[np.sort(first)]
            got = got[np.argsort(got["t_us"], kind="stable")]
            order = np.argsort(w["t_us"], kind="stable")
            same_len = len(got) == n
            fields_ok = same_len and all(
                np.array_equal(got[f], w[f][order])
                and got[f].tobytes() == np.ascontiguousarray(w[f][order]).tobytes()
                for f in ("seq", "t_us", "acc", "gyr", "mag")
            )
            if fields_ok:
                exact += n
                continue
            common = np.intersect1d(got["t_us"], w["t_us"])
            missing += n - len(common)
            extra += len(got) - len(common)
            if same_len:
                mismatched += n
            problems.append(f"{key}: {len(got)} recorded, {n} sent")
    return {"exact": exact, "missing": missing, "extra": extra, "mismatched": mismatched,
            "spoofed": spoofed, "repeated": repeated, "problems": problems[:10]}  # fmt: skip


# --- the run: `kinestream run`, a watch on its health, the sender --------------------------------
def children(pid: int) -> dict[int, str]:
    """pid -> service name of the direct children of `pid` (/proc)."""
    return capacity.children(pid)


class Watch:
    """The newest health report of each service instance (decoded; garbage ignored), and the
    acknowledged datagram count of ingest instance 0."""

    def __init__(self, session) -> None:
        from schemas import keys

        self.health: dict[str, object] = {}
        self.changed = threading.Condition()
        self.session = session
        self.subs = [session.declare_subscriber(keys.health_any(SITE), self._on_health)]

    def _on_health(self, sample) -> None:
        from schemas import keys
        from schemas.errors import KinestreamError
        from schemas.messages import HEALTH_MESSAGES, from_bytes

        try:
            p = keys.parse(str(sample.key_expr))
            msg = from_bytes(HEALTH_MESSAGES[p["service"]], sample.payload.to_bytes())
        except (KeyError, ValueError, KinestreamError):
            return  # the bus fuzzer's, or another site's
        if msg.instance != p["instance"] or p["instance"] not in ("0",):
            return
        with self.changed:
            self.health[p["service"]] = msg
            self.changed.notify_all()

    @property
    def acked(self) -> int:
        h = self.health.get("ingest")
        return h.datagrams if h is not None else 0

    def wait(self, pred, timeout_s: float) -> bool:
        """Whether `pred(self.health)` held within `timeout_s` (checked on each report)."""
        with self.changed:
            return bool(self.changed.wait_for(lambda: pred(self.health), timeout_s))

    def settled(self, timeout_s: float, quiet_s: float = 1.5) -> dict:
        """The health reports once every service's counters have not moved for `quiet_s`
        (each has taken all its input) and the recorder's queue is empty."""

        def counters(h: dict) -> tuple:
            return tuple(
                h[s].model_dump_json(exclude={"t_ns", "uptime_s", "queue", "sensors"})
                for s in SERVICES
            )

        deadline = time.monotonic() + timeout_s
        last, since = None, time.monotonic()
        while time.monotonic() < deadline:
            with self.changed:
                self.changed.wait(0.2)
                now = counters(self.health)
                idle = self.health["recorder"].queue == 0
            if now != last or not idle:
                last, since = now, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                break
        with self.changed:
            return dict(self.health)

    def close(self) -> None:
        for s in self.subs:
            with contextlib.suppress(Exception):
                s.undeclare()


@dataclass
class Sent:
    """What the sender sent, counted."""

    good: GoodSamples = field(default_factory=GoodSamples)
    good_datagrams: int = 0
    frames_per_unit: Counter = field(default_factory=Counter)
    hostile: Counter = field(default_factory=Counter)  # category -> datagrams
    hostile_records: int = 0
    expected: Counter = field(default_factory=Counter)  # reason -> records (written-down cases)
    expected_accepted: int = 0  # written-down cases' accepted records
    oracle: Counter = field(default_factory=Counter)  # reason -> records (the parser's verdict)
    oracle_accepted: int = 0
    duplicates: Counter = field(default_factory=Counter)  # (unit, sensor) -> duplicates sent
    records: int = 0  # every record of every datagram
    datagrams: int = 0
    seconds: float = 0.0
    hostile_seconds: float = 0.0


class Oracle:
    """The parser's verdict on the datagrams whose outcome is not written down, counted in
    batches off the sender's thread."""

    def __init__(self) -> None:
        self.pending: list[bytes] = []

    def add(self, data: bytes) -> None:
        self.pending.append(data)

    def count(self, sent: Sent) -> None:
        from services.ingest.protocol import parse_datagrams

        for i in range(0, len(self.pending), 512):
            chunk = self.pending[i : i + 512]
            p = parse_datagrams(chunk, t_host_ns=[0] * len(chunk))
            sent.oracle.update(p.rejected)
            sent.oracle_accepted += p.accepted
        self.pending.clear()


class Sender:
    """The good stream in real time and hostile datagrams between its datagrams, paced on
    ingest's acknowledged count (`Watch.acked`) so that the kernel's buffer never overflows."""

    def __init__(self, wire, port: int, watch: Watch, fuzzer: WireFuzzer | None, seed: int):
        self.w, self.port, self.watch, self.fuzzer = wire, port, watch, fuzzer
        self.rng = random.Random(seed + 7)
        self.sent = Sent()
        self.oracle = Oracle()
        self.costs = [0]  # cumulative cost of the datagrams sent, in send order
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self.recent: list[bytes] = []
        self.error: BaseException | None = None
        self.progress_s = 0.0  # print progress this often (0: never)
        self._last_progress = 0.0

    def _send(self, data: bytes) -> None:
        while True:
            try:
                self.sock.sendto(data, ("127.0.0.1", self.port))
                break
            except BlockingIOError:  # the send buffer is full: wait a little
                time.sleep(0.0005)
        self.costs.append(self.costs[-1] + len(data) + SKB_OVERHEAD)
        self.sent.datagrams += 1
        self.sent.records += count_records(data)

    def inflight(self) -> int:
        acked = min(self.watch.acked, len(self.costs) - 1)
        return self.costs[-1] - self.costs[acked]

    def _hostile(self) -> None:
        s, r = self.sent, self.rng
        if self.recent and r.random() < 0.05:  # a good datagram again, or spoofed values
            d = r.choice(self.recent[-20:])
            lines = d.split(b"\n")
            if r.random() < 0.5:
                cat, data = "dup", d
            else:
                cat = "spoof"
                data = b"\n".join(
                    ln.rsplit(b",R,", 1)[0] + b",R," + R_VALUES.encode() for ln in lines
                )
            for ln in lines:
                f = ln.split(b",")
                s.duplicates[(f[1].decode(), int(f[2]))] += 1
            s.hostile[cat] += 1
            s.expected_accepted += len(lines)  # valid records (duplicates count as valid)
            s.hostile_records += len(lines)
            self._send(data)
            return
        h = self.fuzzer.datagram()
        s.hostile[h.category] += 1
        s.hostile_records += count_records(h.data)
        if h.reasons is None:
            self.oracle.add(h.data)
            if len(self.oracle.pending) >= 4096:
                self.oracle.count(s)
        else:
            for why in h.reasons:
                if why is None:
                    s.expected_accepted += 1
                else:
                    s.expected[why] += 1
        self._send(h.data)

    def run(self, *, min_seconds: float, hostile: int, hostile_after_s: float = 0.5) -> Sent:
        try:
            return self._run(min_seconds, hostile, hostile_after_s)
        except BaseException as err:
            self.error = err
            raise

    def _run(self, min_seconds: float, hostile: int, hostile_after_s: float) -> Sent:
        w, s = self.w, self.sent
        off, due = w.off.tolist(), w.due.tolist()
        n_d, mv = len(due), memoryview(w.buf)
        units = [capacity.unit_id(u) for u in w.unit.tolist()]
        i = c = 0
        t0 = time.perf_counter()
        t_hostile0 = None
        preamble = list(self.fuzzer.preamble()) if self.fuzzer else []
        while True:
            now = time.perf_counter() - t0
            next_due = c * w.cycle_s + due[i]
            while next_due <= now:
                if i == 0 and c:
                    w.patch(c)
                data = bytes(mv[off[i] : off[i + 1]])
                self._send(data)
                s.good.add(data)
                s.good_datagrams += 1
                s.frames_per_unit[units[i]] += 1
                self.recent.append(data)
                if len(self.recent) > 200:
                    del self.recent[:100]
                i += 1
                if i == n_d:
                    i, c = 0, c + 1
                next_due = c * w.cycle_s + due[i]
            done_hostile = sum(s.hostile.values()) >= hostile
            if now >= min_seconds and done_hostile:
                break
            if self.fuzzer is None or now < hostile_after_s or done_hostile:
                time.sleep(max(0.0, min(next_due - now, 0.002)))
                continue
            if t_hostile0 is None:
                t_hostile0 = now
                for d in preamble:  # the boundary units' sensors, before anything fills the table
                    s.expected_accepted += count_records(d)
                    s.hostile["preamble"] += 1
                    s.hostile_records += count_records(d)
                    self._send(d)
            if self.progress_s and now - self._last_progress >= self.progress_s:
                self._last_progress = now
                print(
                    f"  {now:6.0f} s: {sum(s.hostile.values()):,} hostile, {s.good_datagrams:,}"
                    f" good datagrams sent; ingest counted {self.watch.acked:,}",
                    flush=True,
                )
            slice_end = min(next_due, now + 0.002)
            sent_any = False
            while (
                time.perf_counter() - t0 < slice_end
                and sum(s.hostile.values()) < hostile
                and self.inflight() < INFLIGHT_BYTES
            ):
                self._hostile()
                sent_any = True
            if sum(s.hostile.values()) >= hostile:
                s.hostile_seconds = time.perf_counter() - t0 - t_hostile0
            if not sent_any:
                time.sleep(0.0005)
        s.seconds = time.perf_counter() - t0
        if not s.hostile_seconds and t_hostile0 is not None:
            s.hostile_seconds = s.seconds - t_hostile0
        self.oracle.count(s)
        self.sock.close()
        return s


class Pipeline:
    """`kinestream run` (capacity.Pipeline's stop and bookkeeping) with extra environment."""

    def __init__(self, clinic: Path, data: Path, anchor: str, log: Path, env: dict) -> None:
        self._p = capacity.Pipeline.__new__(capacity.Pipeline)
        self._p.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "run", "--config", str(clinic),
             "--data", str(data), "--connect", anchor, "--log-level", "WARNING"],
            cwd=ROOT, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True,
            env={**os.environ, **env},
        )  # fmt: skip
        self._p.kids, self._p.started = {}, {}
        self.proc = self._p.proc

    def refresh(self) -> dict[int, str]:
        return self._p.refresh()

    def identities(self) -> dict[int, tuple[str, int | None]]:
        """pid -> (service, start time) of every child alive now."""
        return {p: (n, capacity.start_time(p)) for p, n in self.refresh().items()}

    def stop(self, timeout_s: float) -> float:
        return self._p.stop(timeout_s)


SERVICES = ("ingest", "fusion", "kinematics", "recorder")


@dataclass
class Result:
    sent: Sent
    health: dict  # service -> its last health message
    log: str
    kids_before: dict
    kids_after: dict
    good: dict  # compare_good
    joints: dict  # bed -> (joint samples recorded for right_elbow, unique, frames sent)
    calibrated: dict  # bed -> its static calibration was accepted
    bus: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)

    @property
    def tracebacks(self) -> str:
        """The tracebacks in the run's output (the first ten), to say what a crash was."""
        lines, out, keep = self.log.splitlines(), [], 0
        for ln in lines:
            if ln.startswith("Traceback") or "restarting" in ln or "exited with" in ln:
                keep = 40
            if keep:
                out.append(ln)
                keep -= 1
        return "\n".join(out[:400])

    @property
    def crashes(self) -> list[str]:
        """Services that exited or were restarted."""
        out = [f"{n} (pid {p})" for p, n in self.kids_before.items() if p not in self.kids_after]
        out += [
            f"new {v[0]} (pid {p})" for p, v in self.kids_after.items() if p not in self.kids_before
        ]
        if "restarting" in self.log or "exited with" in self.log:
            out.append("a service exited")
        return out

    def handler_errors(self, known: tuple[str, ...] = ()) -> list[str]:
        """The last line (the exception) of every traceback in the run's output that a
        service's guard caught (the service went on: no crash, but a bug), less those that
        contain one of `known` (findings written down, not yet fixed)."""
        out, lines = [], self.log.splitlines()
        for i, ln in enumerate(lines):
            if not ln.startswith("Traceback"):
                continue
            j = i + 1
            while j < len(lines) and (lines[j].startswith(" ") or not lines[j].strip()):
                j += 1
            last = lines[j] if j < len(lines) else "?"
            if not any(k in last for k in known):
                out.append(last)
        return out


def fuzz_run(
    root: Path,
    *,
    beds: int = 4,
    seed: int = 1,
    min_seconds: float = 11.0,
    hostile: int = 20_000,
    bus: int = 0,
    bus_rate: float = 2500.0,
    victim: bool = False,
    progress_s: float = 0.0,
) -> Result:
    """One `kinestream run`: the good stream, `hostile` wire datagrams, `bus` bus payloads;
    `victim`: the last bed's unit also gets spoofed valid records with boundary values."""
    from runtime.transport import ZenohSettings, open_session

    root.mkdir(parents=True, exist_ok=True)
    shape = capacity.make_shape("arm")
    udp, anchor_port = free_port(socket.SOCK_DGRAM), free_port()
    anchor = f"tcp/127.0.0.1:{anchor_port}"
    clinic = root / "clinic.toml"
    clinic.write_text(capacity.clinic_toml(shape, beds, port=udp))
    wire = capacity.build_wire(shape, beds, cycle_s=12, n_patterns=1, seed=seed)  # one motion
    data = root / "data"
    env = {
        "KINESTREAM_INGEST_HEALTH_PERIOD_S": str(HEALTH_PERIOD_S),
        "KINESTREAM_CONSOLE_PORT": "0",
    }
    pipe = Pipeline(clinic, data, anchor, root / "run.log", env)
    session = watch = bus_fuzzer = None
    try:
        capacity.wait_port(anchor_port, 30.0)
        session = open_session(ZenohSettings(connect=[anchor], listen=["tcp/127.0.0.1:0"]))
        watch = Watch(session)
        if not watch.wait(lambda h: set(SERVICES) <= set(h), 60.0):
            raise RuntimeError(f"services did not report: {sorted(watch.health)}")
        kids_before = pipe.identities()
        good_units = [capacity.unit_id(b) for b in range(beds)]
        victim_unit = good_units[-1] if victim else None
        fuzzer = WireFuzzer(seed, good_units, victim=victim_unit) if hostile else None
        sender = Sender(wire, udp, watch, fuzzer, seed)
        sender.progress_s = progress_s
        if bus:
            bus_fuzzer = BusFuzzer(session, seed=seed,
                                   beds=[capacity.bed_id(b) for b in range(beds)],
                                   units=good_units, count=bus, rate_hz=bus_rate)  # fmt: skip
            bus_fuzzer.start(after_s=0.5)
        sent = sender.run(min_seconds=min_seconds, hostile=hostile)
        if bus_fuzzer is not None:
            bus_fuzzer.join(timeout_s=600.0)
        # Ingest has counted every datagram; fusion, kinematics and the recorder are idle.
        if not watch.wait(lambda h: h["ingest"].datagrams >= sent.datagrams, 60.0):
            raise RuntimeError(f"ingest counted {watch.acked} of {sent.datagrams} datagrams")
        health = watch.settled(60.0)
        kids_after = pipe.identities()
        pipe.stop(60.0)
    finally:
        if watch is not None:
            watch.close()
        if bus_fuzzer is not None:
            bus_fuzzer.stop()
        if session is not None:
            session.close()
        pipe.stop(5.0)
    log = (root / "run.log").read_text(errors="replace")
    good = compare_good(sent.good, data, beds, victim=good_units[-1] if victim else None)
    joints, calibrated = {}, {}
    for b in range(beds):
        t, cal = recorded_joints(data / SITE / capacity.bed_id(b))
        joints[capacity.bed_id(b)] = (
            len(t),
            len(np.unique(t)),
            sent.frames_per_unit[capacity.unit_id(b)],
        )
        calibrated[capacity.bed_id(b)] = cal
    res = Result(sent, health, log, kids_before, kids_after, good, joints, calibrated)
    if bus_fuzzer is not None:
        res.bus = bus_fuzzer.summary()
    return res


# --- the bus fuzzer --------------------------------------------------------------------------
FUZZ_BED = "fzbed-x9"  # a bed of the grammar that the clinic does not have
FUZZ_OWNERS = (FUZZ_BED, "Y" * 64)  # ... and one at the grammar's length limit
BAD_CHUNKS = ("a.b", "..", "Z" * 70, "a b", "~x", "\u00e9", "a-b.c")  # Zenoh carries them


def _random_json(r: random.Random, depth: int = 0):
    pick = r.randrange(9 if depth < 4 else 5)
    if pick == 0:
        return None
    if pick == 1:
        return r.choice([True, False])
    if pick == 2:
        return r.choice([0, -1, 2**63 - 1, 2**63, 2**64, -(2**63) - 1, 10**30, r.randrange(99)])
    if pick == 3:
        return r.choice([0.0, -0.0, 1e308, -1e308, 5e-324, r.random()])
    if pick == 4:
        return r.choice(["", "start", "stop", "a" * 65, "../../x", "\u00e9", "\x00", "a.b"])
    if pick < 7:
        return [_random_json(r, depth + 1) for _ in range(r.randrange(4))]
    keys = ["action", "session_id", "site", "bed", "t_ns", "ok", "kind", "duration_s",
            "timeout_s", "beds", "sensors", "x"]  # fmt: skip
    return {r.choice(keys): _random_json(r, depth + 1) for _ in range(r.randrange(5))}


class BusFuzzer:
    """Hostile payloads on every key the services subscribe to, from a thread, at `rate_hz`
    (the services' queues are bounded: a flood beyond what they process is lost, counted, and
    good data with it). What each payload must cost each service is counted as it is sent
    (`expect`): written-down rules (a payload that does not decode is refused and counted by
    the receiver's reason), the decoders (`schemas.bundles`, `schemas.messages`) as oracle for
    mutated payloads.

    Keys: bundles of all four stages (`data/<stage>/<instance>`, instances "fz", "0" and
    outside the grammar); every bed's command, calibration, event, summary, analytics (good
    beds get only payloads that do not parse: a well-formed command for a real bed is the
    operator's, not an attack the service can tell); health, unit status; and the two
    queryables with payloads: each good bed's `calibrate` (payloads that are no
    `CalibrateRequest`: each must get an error reply) and `control/assignment` (payloads that
    are no clinic configuration: each must be refused, the assignment unchanged)."""

    def __init__(self, session, *, seed: int, beds: list[str], units: list[str], count: int,
                 rate_hz: float = 2500.0, queries: float = 0.01) -> None:  # fmt: skip
        self.session, self.beds, self.units = session, beds, units
        self.rng = random.Random(seed + 99)
        self.count, self.rate_hz, self.queries = count, rate_hz, queries
        self.sent: Counter = Counter()  # family -> payloads
        self.expect: Counter = Counter()  # "service:reason" -> count
        self.replies: Counter = Counter()  # "calibrate:err", "assign:refused", ...
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._outstanding = 0  # queries whose replies are not all in
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self._good_bundles: dict[str, bytes] = {}

    # --- payloads ----------------------------------------------------------------------------
    def _samples(self, kind, n: int, *, hostile: bool):
        """`n` samples of a batch kind, in range or (hostile) with boundary values."""
        r = self.rng
        a = np.zeros(n, dtype=kind.dtype)
        names = kind.dtype.names
        if "quat" in names:
            a["quat"] = (1.0, 0.0, 0.0, 0.0)
        for f in names:
            if f in ("t_us", "t_ns", "t_host_ns"):
                a[f] = np.arange(n) * 8_333_333 + 10**18 if f != "t_us" else np.arange(n) * 8333
        if not hostile:
            return a
        f = r.choice(names)
        sub = a[f]
        if sub.dtype.kind == "f" or (sub.dtype.subdtype and sub.dtype.base.kind == "f"):
            a[f] = r.choice([np.nan, np.inf, -np.inf, 1e308, 0.0, -0.0, 5e-324])
        elif sub.dtype.kind == "i" or (sub.dtype.subdtype and sub.dtype.base.kind == "i"):
            a[f] = r.choice([-1, 0, 2**63 - 1, -(2**63), 2**53 + 1])
        else:
            info = np.iinfo(sub.dtype.base if sub.dtype.subdtype else sub.dtype)
            a[f] = r.choice([info.max, info.min])
        return a

    def _bundle(self, stage: str, *, hostile: bool, owners=FUZZ_OWNERS) -> bytes:
        from schemas import batches
        from schemas.bundles import BundleWriter
        from schemas.joints import SEGMENTS

        r = self.rng
        w = BundleWriter()
        for _ in range(r.choice((1, 1, 2, 5))):
            owner = r.choice(owners)
            if stage == "raw":
                kind = r.choice((batches.IMU, batches.DEVICE_QUAT, batches.DEVICE_EULER))
                name = str(r.randrange(16))
            elif stage == "orientation":
                kind, name = batches.ORIENTATION, str(r.randrange(16))
            elif stage == "segment":
                kind, name = batches.SEGMENT, r.choice(SEGMENTS)
            else:
                kind, name = batches.JOINT, r.choice(("right_elbow", "left_knee", "fz"))
            w.add(kind, owner, name, self._samples(kind, r.choice((1, 3, 40)), hostile=hostile))
        return w.finish()

    def _mutate(self, b: bytes) -> bytes:
        r = self.rng
        d = bytearray(b)
        op = r.randrange(6)
        if op == 0:
            return bytes(d[: r.randrange(len(d))])
        if op == 1:
            for _ in range(r.randint(1, 4)):
                i = r.randrange(len(d))
                d[i] ^= 1 << r.randrange(8)
        elif op == 2 and len(d) >= 8:  # the stream count
            d[4:8] = r.choice([0, 1, 2, 65_536, 65_537, 2**32 - 1]).to_bytes(4, "little")
        elif op == 3 and len(d) >= 15:  # the first stream's header: count, kind, lengths
            i = r.choice((8, 12, 13, 14))
            d[i] = r.choice((0, 1, 4, 5, 6, 15, 16, 64, 65, 255))
        elif op == 4:
            d += r.randbytes(r.choice((1, 7, 100)))
        else:
            d[0:4] = r.randbytes(4)
        return bytes(d)

    def _bundle_effects(self, stage: str, payload: bytes) -> None:
        """What a bundle on `data/<stage>/*` costs fusion (raw), kinematics (segment) and the
        recorder: the decoder says whether it is taken at all, the documented rules the rest."""
        from schemas import batches
        from schemas.bundles import iter_raw
        from schemas.errors import KinestreamError
        from schemas.joints import SEGMENTS

        try:
            streams = list(iter_raw(payload))
        except KinestreamError:
            self.expect["recorder:decode"] += 1
            if stage == "raw":
                self.expect["fusion:decode"] += 1
            elif stage == "segment":
                self.expect["kinematics:bundle"] += 1
            return
        for s in streams:
            if stage == "raw":
                raw = s.kind in (batches.IMU, batches.DEVICE_QUAT, batches.DEVICE_EULER)
                canonical = s.name.isdigit() and str(int(s.name)) == s.name
                if not raw or not canonical:
                    self.expect["fusion:decode"] += 1
                else:
                    self.expect["fusion:unassigned"] += s.n  # no fuzz owner is assigned
            elif stage == "segment":
                if s.kind is not batches.SEGMENT:
                    self.expect["kinematics:kind"] += 1
                elif s.name not in SEGMENTS:
                    self.expect["kinematics:segment"] += 1
                else:
                    q = np.frombuffer(s.records, dtype=s.kind.dtype)["quat"]
                    with np.errstate(invalid="ignore", over="ignore"):
                        n2 = np.einsum("ij,ij->i", q, q)
                    bad = int((~((n2 > 0.81) & (n2 < 1.21))).sum())
                    if bad:
                        self.expect["kinematics:invalid"] += bad

    def _junk_json(self, model) -> bytes:
        """A payload that `model` refuses (checked with the decoder itself)."""
        from schemas.errors import KinestreamError
        from schemas.messages import from_bytes

        r = self.rng
        while True:
            pick = r.randrange(8)
            if pick == 0:
                p = r.randbytes(r.choice((0, 1, 18, 300, 5000)))
            elif pick == 1:
                p = json.dumps(_random_json(r)).encode()
            elif pick == 2:
                p = r.choice([b"[" * 100_000, b"{" * 5000, b'{"a":' * 3000, b"1e999", b"-"])
            elif pick == 3:
                bad_id = r.choice(["../../x", "a" * 65, "a/b", "", "."])
                p = json.dumps({"action": r.choice(["start", "stop"]), "session_id": bad_id})
                p = p.encode()
            elif pick == 4:
                p = b'{"action":"start","session_id":"s1","x":1}'
            elif pick == 5:
                p = b'{"action":"start"' + b" " * r.randrange(5)  # truncated
            elif pick == 6:
                p = ('{"action":"st\u00e4rt"}').encode()
            else:
                p = json.dumps({"t_ns": r.choice([-1, 2**64, 10**30]), "site": SITE}).encode()
            try:
                from_bytes(model, p)
            except KinestreamError:
                return p
            except Exception as err:  # the decoder itself must never raise anything else
                raise AssertionError(f"{model.__name__} decoder: {err!r} on {p[:80]!r}") from err

    def _valid_json(self, leaf: str, bed: str) -> bytes:
        """A well-formed message for a fuzz bed, with boundary times."""
        from schemas.messages import Calibration, SessionCommand, SessionEvent

        r = self.rng
        t = r.choice([0, 1, 2**63 - 1, 2**64 - 1, 2**64, 10**30, -1, -(2**63)])
        if leaf == "command":
            return SessionCommand(action=r.choice(["start", "stop"])).to_bytes()
        if leaf == "calibration":
            return Calibration(site=SITE, bed=bed if bed in FUZZ_OWNERS else FUZZ_BED, t_ns=t,
                               ok=r.random() < 0.5).to_bytes()  # fmt: skip
        return SessionEvent(site=SITE, bed=FUZZ_BED, t_ns=t, kind="start").to_bytes()

    def _one(self) -> None:
        from schemas.messages import Calibration, SessionCommand

        r = self.rng
        family = r.choices(
            ["bundle", "bundle_mut", "bundle_junk", "good_bed_junk", "fuzz_bed", "bad_key",
             "health", "status", "other"],
            [20, 20, 10, 15, 10, 10, 5, 5, 5],
        )[0]  # fmt: skip
        self.sent[family] += 1
        root = f"kinestream/{SITE}"
        if family.startswith("bundle"):
            stage = r.choice(("raw", "orientation", "segment", "joint"))
            inst = r.choice(("fz", "0", "a.b", "Z" * 70))
            key = f"{root}/data/{stage}/{inst}"
            if family == "bundle":
                payload = self._bundle(stage, hostile=r.random() < 0.7)
            elif family == "bundle_mut":
                payload = self._mutate(self._bundle(stage, hostile=False))
            else:
                payload = r.randbytes(r.choice((0, 3, 8, 15, 100, 3000)))
            if stage == "segment" and r.random() < 0.2 and family == "bundle":
                # A good bed's name with samples that are no rotation: refused, counted.
                payload = self._bad_rotation_for_good_bed()
            self._bundle_effects(stage, payload)
        elif family == "good_bed_junk":
            bed = r.choice(self.beds)
            leaf = r.choice(("command", "calibration", "event", "summary", "analytics"))
            model = {"command": SessionCommand, "calibration": Calibration}.get(leaf, Calibration)
            payload = self._junk_json(
                model if leaf in ("command", "calibration") else SessionCommand
            )
            key = f"{root}/bed/{bed}/{leaf}"
            if leaf in ("command", "calibration"):
                self.expect[f"kinematics:{leaf}"] += 1
        elif family == "fuzz_bed":
            bed = r.choice(FUZZ_OWNERS)
            leaf = r.choice(("command", "calibration", "event"))
            key = f"{root}/bed/{bed}/{leaf}"
            payload = self._valid_json(leaf, bed)
        elif family == "bad_key":
            bed = r.choice(BAD_CHUNKS)
            leaf = r.choice(("command", "calibration", "segment/right_forearm", "event"))
            key = f"{root}/bed/{bed}/{leaf}"
            payload = b'{"action":"start"}'
            if leaf == "segment/right_forearm":
                payload = self._bundle("segment", hostile=False)
            if leaf in ("command", "calibration"):
                self.expect["kinematics:key"] += 1
        elif family == "health":
            svc = r.choice(("ingest", "fusion", "kinematics", "recorder", "zz"))
            key = f"{root}/health/{svc}/{r.choice(('fz', 'a.b'))}"
            payload = self._junk_json(SessionCommand) if r.random() < 0.5 else json.dumps(
                {"site": SITE, "instance": "fz", "t_ns": r.choice([-1, 2**64, 0])}
            ).encode()  # fmt: skip
        elif family == "status":
            unit = r.choice([*self.units, *FUZZ_OWNERS, *BAD_CHUNKS])
            key = f"{root}/unit/{unit}/status"
            payload = self._junk_json(SessionCommand)
        else:
            key = r.choice([f"{root}/zz/a", f"{root}/data/raw/a/b", f"{root}/control/zz",
                            f"{root}/unit/{self.units[0]}/0/imu", f"{root}/bed/{self.beds[0]}",
                            f"{root}/archive/offer", f"{root}/health"])  # fmt: skip
            payload = r.randbytes(r.choice((0, 10, 200)))
        self._put(key, payload)
        if r.random() < self.queries:
            self._query()

    def _bad_rotation_for_good_bed(self) -> bytes:
        from schemas import batches
        from schemas.bundles import BundleWriter

        r = self.rng
        a = self._samples(batches.SEGMENT, r.choice((1, 5)), hostile=False)
        a["quat"] = r.choice([(np.nan, 0, 0, 0), (0, 0, 0, 0), (2, 0, 0, 0), (np.inf, 0, 0, 0)])
        w = BundleWriter()
        w.add(
            batches.SEGMENT, r.choice(self.beds), r.choice(("right_forearm", "right_upper_arm")), a
        )
        return w.finish()

    def _put(self, key: str, payload: bytes) -> None:
        import zenoh

        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def _query(self) -> None:
        """One query with a hostile payload; its replies are counted as they come (the
        thread does not wait for them: a busy service answers late, not never)."""
        from schemas import keys

        r = self.rng
        if r.random() < 0.5:
            bed = r.choice(self.beds)
            payload = r.choice([
                b'{"duration_s": 0.2}', b'{"duration_s": 30.5}', b'{"duration_s": -1}',
                b'{"duration_s": 1e999}', b'{"timeout_s": 0}', b'{"timeout_s": 1e308}',
                b'{"x": 1}', b"[" * 50_000, r.randbytes(40), b"null",
            ])  # fmt: skip
            self.expect["calibrate:err"] += 1
            self._get(keys.bed_calibrate(SITE, bed), payload, self._on_calibrate_reply)
        else:
            payload = r.choice([
                r.randbytes(50), b"{}", b'{"site": "a.b"}', b'{"site": "capacity", "beds": 1}',
                json.dumps(_random_json(r)).encode(), b"[" * 50_000,
                b'{"site":"capacity","beds":[{"id":"../x"}]}',
            ])  # fmt: skip
            # Refused (ok false) or ignored (the assignment in force): never a new one; and the
            # operators' key (where the service has it): the same payloads, refused.
            self.expect["assign:replies"] += 1
            key = keys.assignment(SITE)
            self._get(key, payload, self._on_assign_reply)
            self._get(f"{key}/set", payload, self._on_assign_set_reply)

    def _get(self, key: str, payload: bytes, on_reply) -> None:
        import zenoh

        with self._lock:
            self._outstanding += 1

        def done() -> None:
            with self._lock:
                self._outstanding -= 1

        self.session.get(
            key, zenoh.handlers.Callback(on_reply, done), payload=payload, timeout=30.0
        )

    def _on_calibrate_reply(self, rep) -> None:
        with self._lock:
            self.replies["calibrate:err" if rep.ok is None else "calibrate:ok"] += 1

    def _on_assign_reply(self, rep) -> None:
        from schemas.messages import AssignmentReply

        with self._lock:
            self.replies["assign:replies"] += 1
            if rep.ok is None:
                self.replies["assign:error"] += 1
                return
            msg = AssignmentReply.model_validate_json(rep.ok.payload.to_bytes())
            unchanged = msg.config is not None and self._same_assignment(msg.config)
            self.replies["assign:refused" if not msg.ok else "assign:unchanged"] += 1
            if msg.ok and not unchanged:
                self.replies["assign:CHANGED"] += 1

    def _on_assign_set_reply(self, rep) -> None:
        from schemas.messages import AssignmentReply

        if rep.ok is None:
            return
        msg = AssignmentReply.model_validate_json(rep.ok.payload.to_bytes())
        if msg.ok:
            with self._lock:
                self.replies["assign:CHANGED"] += 1

    def _same_assignment(self, config) -> bool:
        return sorted(b.id for b in config.beds) == sorted(self.beds)

    # --- the thread ------------------------------------------------------------------------------
    def start(self, *, after_s: float = 0.0) -> None:
        self._thread = threading.Thread(target=self._run, args=(after_s,), daemon=True, name="bus")
        self._thread.start()

    def _run(self, after_s: float) -> None:
        try:
            if self._stop.wait(after_s):
                return
            t0 = time.perf_counter()
            for i in range(self.count):
                if self._stop.is_set():
                    return
                ahead = i / self.rate_hz - (time.perf_counter() - t0)
                if ahead > 0:
                    time.sleep(ahead)
                self._one()
            self.seconds = time.perf_counter() - t0
        except BaseException as err:
            self.error = err
            raise

    def join(self, timeout_s: float) -> None:
        """Wait for the payloads to be sent and every query's replies to be in."""
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._thread.join(timeout_s)
        while self._outstanding and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.error is not None:
            raise self.error

    def stop(self) -> None:
        self._stop.set()

    def summary(self) -> dict:
        return {"sent": dict(self.sent), "payloads": sum(self.sent.values()),
                "expect": dict(self.expect), "replies": dict(self.replies),
                "seconds": getattr(self, "seconds", 0.0)}  # fmt: skip


# --- the benchmark ---------------------------------------------------------------------------
def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--datagrams", type=int, default=1_000_000, help="hostile datagrams (1e6)")
    p.add_argument("--bus", type=int, default=200_000, help="hostile bus payloads (200,000)")
    p.add_argument("--bus-rate", type=float, default=1500.0, help="bus payloads/s (1500)")
    p.add_argument("--beds", type=int, default=4, help="simulated patients (4)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--min-seconds", type=float, default=20.0, help="good stream at least (20)")
    p.add_argument("--keep", type=Path, help="keep the run's files here")
    p.add_argument(
        "--victim",
        action="store_true",
        help="the last bed's unit also gets spoofed valid records (its counts too)",
    )
    a = p.parse_args()
    from services.ingest.protocol import REASONS

    root = a.keep or Path(tempfile.mkdtemp(prefix="kinestream-fuzz-"))
    t0 = time.monotonic()
    res = fuzz_run(root, beds=a.beds, seed=a.seed, min_seconds=a.min_seconds,
                   hostile=a.datagrams, bus=a.bus, bus_rate=a.bus_rate, victim=a.victim,
                   progress_s=10.0)  # fmt: skip
    wall = time.monotonic() - t0
    s, h = res.sent, res.health["ingest"]
    fusion, kin, rec = (res.health[k] for k in ("fusion", "kinematics", "recorder"))
    hostile = sum(v for k, v in s.hostile.items() if k != "preamble")
    by_reason = {r: h.rejected.get(r, 0) for r in sorted(h.rejected)}
    expected = {r: s.expected[r] + s.oracle[r] for r in REASONS if s.expected[r] + s.oracle[r]}
    reasons_ok = all(h.rejected.get(r, 0) == expected.get(r, 0) for r in REASONS)
    # The victim's counts are the spoofer's too, and what its bed makes of spoofed valid
    # records is its own (as in tests/integration/test_fuzz_wire.py): the others are checked.
    victim_unit, victim_bed = (
        (capacity.unit_id(a.beds - 1), capacity.bed_id(a.beds - 1)) if a.victim else ("", "")
    )
    dups_ok = all(
        c.duplicate == s.duplicates[(c.unit, c.sensor)]
        and (c.received, c.lost) == (len(s.good.rows[(c.unit, c.sensor)]), 0)
        for c in h.sensors
        if (c.unit, c.sensor) in s.good.rows and c.unit != victim_unit
    )
    joints_ok = all(n == u == f > 0 for b, (n, u, f) in res.joints.items() if b != victim_bed)
    others = [b for b in res.calibrated if b != victim_bed]
    print(f"\n== wire: {hostile:,} hostile datagrams ({dict(s.hostile)}) in "
          f"{s.hostile_seconds:.1f} s = {hostile / max(s.hostile_seconds, 1e-9):,.0f} "
          f"datagrams/s, between {s.good_datagrams:,} good ones of {a.beds} patients")  # fmt: skip
    print(f"   ingest counted {h.datagrams:,} of {s.datagrams:,} datagrams; records rejected + "
          f"valid = {sum(h.rejected.values()) + h.records:,} of {s.records:,} sent; host drops "
          f"{h.rx_dropped}")  # fmt: skip
    print("   rejected by reason (ingest health | written-down + oracle):")
    for r in sorted(set(by_reason) | set(expected)):
        print(f"     {r:<20} {by_reason.get(r, 0):>10,} | {expected.get(r, 0):>10,}")
    print(f"   per reason as expected: {reasons_ok}; good sensors' duplicates as sent, none lost:"
          f" {dups_ok}")  # fmt: skip
    print(f"== good samples: {res.good['exact']:,} recorded exactly of {s.good.count:,} sent "
          f"(missing {res.good['missing']}, extra {res.good['extra']}, mismatched "
          f"{res.good['mismatched']}); joints every frame once: {joints_ok}; "
          f"calibrated beds {sum(res.calibrated[b] for b in others)}/{len(others)}"
          + (f" (besides the victim's {victim_bed}: joints {res.joints.get(victim_bed)}, "
             f"calibrated {res.calibrated.get(victim_bed)})" if a.victim else ""))  # fmt: skip
    if res.bus:
        b = res.bus
        print(f"== bus: {b['payloads']:,} payloads in {b['seconds']:.1f} s ({b['sent']})")
        print(f"   expected {b['expect']}")
        print(f"   replies {b['replies']}")
        print(f"   fusion decode_errors {fusion.decode_errors} unassigned {fusion.unassigned} "
              f"queue_dropped {fusion.queue_dropped}; kinematics rejected {kin.rejected} "
              f"queue_dropped {kin.queue_dropped}; recorder decode_errors {rec.decode_errors} "
              f"unrouted {rec.unrouted} write_errors {rec.write_errors} queue_dropped "
              f"{rec.queue_dropped}")  # fmt: skip
    errors = Counter(res.handler_errors())
    print(f"== crashes: {len(res.crashes)} {res.crashes}; exceptions a service's guard caught "
          f"(it went on): {dict(errors)}; wall {wall:.0f} s; files in {root}")  # fmt: skip
    figures = {
        "hostile_datagrams": hostile, "hostile_seconds": s.hostile_seconds,
        "datagrams_per_s": hostile / max(s.hostile_seconds, 1e-9), "good_sent": s.good.count,
        "good_exact": res.good["exact"], "rejected": by_reason, "expected": expected,
        "reasons_ok": reasons_ok, "dups_ok": dups_ok, "joints_ok": joints_ok,
        "crashes": res.crashes, "handler_errors": dict(errors), "bus": res.bus,
        "fusion": fusion.model_dump(exclude={"unassigned_units"}),
        "kinematics": kin.model_dump(), "recorder": rec.model_dump(),
    }  # fmt: skip
    print(json.dumps(figures, default=str))
    ok = (not res.crashes and reasons_ok and dups_ok and joints_ok
          and res.good["exact"] == s.good.count)  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
