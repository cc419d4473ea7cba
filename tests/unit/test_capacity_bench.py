"""The pure helpers of benchmarks/capacity.py: the sender's pre-encoded wire and the counting.

The wire must be what a unit sends (ingest accepts every record, datagrams <= 1472 bytes) and a
replayed cycle must carry exactly the next seq and t_us, or the benchmark would count its own
artefacts as loss.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))

import capacity

from schemas import batches, keys
from services.ingest.protocol import MAX_DATAGRAM, parse_datagrams


def test_put_digits_writes_fixed_width_decimals_in_place():
    buf = np.frombuffer(b"a=0000000000,b=0000000000", dtype=np.uint8).copy()
    capacity.put_digits(buf, np.array([2, 15]), np.array([1234567890, 42]), 10)
    assert buf.tobytes() == b"a=1234567890,b=0000000042"


def test_pack_splits_a_frame_into_datagrams_of_at_most_the_limit():
    recs = [b"x" * 130] * 15
    groups = capacity.pack(recs, limit=1472)
    assert [len(g) for g in groups] == [11, 4]  # 11 * 130 + 10 newlines = 1440
    assert [i for g in groups for i in g] == list(range(15))
    assert capacity.pack([b"y" * 10] * 2, limit=21) == [[0, 1]]
    assert capacity.pack([b"y" * 10] * 2, limit=20) == [[0], [1]]


def _parse(wire: capacity.Wire):
    d = wire.datagrams()
    return d, parse_datagrams(d, t_host_ns=[0] * len(d))


@pytest.mark.parametrize(("shape", "records", "per_frame"), [("arm", 2, 1), ("body", 15, 2)])
def test_wire_is_accepted_whole_and_a_replayed_cycle_continues_seq_and_t_us(
    shape, records, per_frame
):
    wire = capacity.build_wire(capacity.make_shape(shape), 2, cycle_s=8, n_patterns=1, seed=3)
    frames = 8 * capacity.RATE_HZ
    assert wire.frames == frames and wire.cycle_us == 8_000_000
    d, first = _parse(wire)
    assert len(d) == 2 * frames * per_frame
    assert max(map(len, d)) <= MAX_DATAGRAM
    assert not first.rejected and first.accepted == 2 * frames * records
    assert np.all(np.diff(wire.due) >= 0)  # send order
    wire.patch(2)  # the third cycle
    _, third = _parse(wire)
    assert not third.rejected
    for key, a in first.batches.items():
        b = third.batches[key]
        assert np.array_equal(np.diff(a["seq"].astype(np.int64)), np.ones(frames - 1))
        assert np.array_equal(b["seq"].astype(np.int64) - a["seq"], np.full(frames, 2 * frames))
        assert np.array_equal(b["t_us"] - a["t_us"], np.full(frames, 16_000_000))
        assert np.array_equal(b["acc"], a["acc"])  # the same motion, replayed
    # Frame k of unit u at t_us0[u] + round(k * 1e6 / rate), as the benchmark maps them.
    t = first.batches[(capacity.unit_id(1), 0, "R")]["t_us"]
    k_us = np.round(np.arange(frames) * 1e6 / capacity.RATE_HZ).astype(np.int64)
    assert np.array_equal(t, wire.t_us0[1] + k_us)


def test_clinic_file_assigns_every_sensor_of_the_unit_to_its_bed():
    import tomllib

    from schemas.config import parse_clinic_config

    shape = capacity.make_shape("body")
    cfg = parse_clinic_config(tomllib.loads(capacity.clinic_toml(shape, 3, port=7701)))
    assert cfg.ingest == {"host": "127.0.0.1", "port": 7701} and cfg.auto_calibrate
    assert [b.id for b in cfg.beds] == ["bed-1", "bed-2", "bed-3"]
    assert {(s.unit, s.sensor) for s in cfg.beds[2].sensors} == {
        (capacity.unit_id(2), i) for i in range(15)
    }
    fore = next(s for s in cfg.beds[0].sensors if s.segment == "right_forearm")
    assert fore.mount_deg == (180.0, 0.0, 90.0)  # carries forearm signals: the reference


def test_frames_after_maps_unit_time_through_the_recorded_clock():
    t_us = np.arange(10) * 1000
    clock = (np.array([0, 9000]), np.array([5_000_000, 14_000_000]))  # 1 µs -> 1000 ns
    assert capacity.frames_after(t_us, clock, 9_000_000) == 6  # t_us 4000 .. 9000
    assert capacity.frames_after(t_us, clock, None) == 10  # uncalibrated: every frame
    assert capacity.frames_after(t_us, None, 9_000_000) == 0
    # Session times as fusion's (~1.8e18 ns: float64 steps of 256 ns there): a calibration
    # 103 ns after frame 4 counts frames 5.. only (once counted 4 too: one joint "missing").
    t0 = 1_797_617_074_747_435_529
    big = (clock[0], clock[1] - 5_000_000 + t0)  # frame k at t0 + k µs
    assert capacity.frames_after(t_us, big, t0 + 4_000_103) == 5
    assert capacity.frames_after(t_us, big, t0 + 4_000_000) == 6


def test_joint_streams_decodes_every_joint_stream_of_a_bundle():
    from schemas.bundles import BundleWriter

    w = BundleWriter()
    for bed, jid, t in (("bed-7", "right_elbow", [10, 20, 30]), ("bed-8", "left_knee", [15])):
        j = batches.JOINT.empty(len(t))
        j["t_ns"] = t
        w.add(batches.JOINT, bed, jid, j)
    key = keys.data("capacity", "joint", "0")
    assert capacity.joint_selector("capacity") == keys.data_any("capacity", "joint")
    got = [(b, j, t.tolist()) for b, j, t in capacity.joint_streams(key, w.finish())]
    assert got == [("bed-7", "right_elbow", [10, 20, 30]), ("bed-8", "left_knee", [15])]


def test_percentiles():
    p = capacity.percentiles(np.arange(101))
    assert (p["p50"], p["p90"], p["p99"], p["max"]) == (50.0, 90.0, 99.0, 100.0)
    assert np.isnan(capacity.percentiles(np.zeros(0))["p50"])
