"""Replay planning: selection, site retargeting, timing schedule, progress bar."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import keys
from services.recorder.replay_core import parse_speed, progress_bar, retarget, schedule, selects

S = "clinic-a"


def test_selects_raw_and_orientation_streams():
    raw = [keys.unit_imu(S, "u1", 0), keys.unit_device_quat(S, "u1", 1)]
    raw += [keys.unit_device_euler(S, "u2", 3), keys.unit_status(S, "u1")]
    orient = [keys.bed_segment(S, "bed-1", "right_forearm")]
    other = [keys.unit_orientation(S, "u1", 0), keys.bed_joint(S, "bed-1", "right_elbow")]
    other += [keys.bed_calibration(S, "bed-1"), keys.health(S, "ingest", "0")]
    other += ["/viewer/imu/u1/0", "/viewer/segment/right_forearm"]
    assert [selects(k, "raw") for k in raw + orient + other] == [True] * 4 + [False] * 7
    assert [selects(k, "orientation") for k in raw + orient + other] == [False] * 4 + [True] + [
        False
    ] * 6
    with pytest.raises(ValueError, match="unknown replay source"):
        selects(raw[0], "joints")


@pytest.mark.parametrize(
    "build",
    [
        lambda s: keys.unit_imu(s, "u1", 0),
        lambda s: keys.unit_device_quat(s, "u1", 2),
        lambda s: keys.unit_device_euler(s, "u1", 2),
        lambda s: keys.unit_orientation(s, "u1", 2),
        lambda s: keys.unit_status(s, "u7"),
        lambda s: keys.bed_segment(s, "bed-3", "thorax"),
        lambda s: keys.bed_joint(s, "bed-3", "left_knee"),
        lambda s: keys.bed_calibration(s, "bed-3"),
        lambda s: keys.bed_analytics(s, "bed-3"),
        lambda s: keys.bed_summary(s, "bed-3"),
        lambda s: keys.session_command(s, "bed-3"),
        lambda s: keys.health(s, "fusion", "1"),
    ],
)
def test_retarget_rebuilds_the_key_for_another_site(build):
    assert retarget(build(S), "replay-lab") == build("replay-lab")
    assert retarget(build(S), None) == build(S)
    assert retarget(build(S), S) == build(S)


def test_retarget_refuses_a_bad_site():
    with pytest.raises(ValueError):
        retarget(keys.unit_imu(S, "u1", 0), "bad/site")


def test_schedule_scales_with_speed_and_never_goes_back():
    t = np.array([0, 10, 5, 30, 40], dtype=np.int64) * 1_000_000 + 1_765_000_000_000_000_000
    np.testing.assert_allclose(schedule(t, speed=1.0), [0, 0.01, 0.01, 0.03, 0.04])
    np.testing.assert_allclose(schedule(t, speed=4.0), np.array([0, 0.01, 0.01, 0.03, 0.04]) / 4)
    np.testing.assert_array_equal(schedule(t, speed=None), np.zeros(5))
    assert len(schedule(np.zeros(0, np.int64), speed=2.0)) == 0


def test_parse_speed():
    assert parse_speed("1") == 1.0 and parse_speed("2.5") == 2.5 and parse_speed("MAX") is None
    for bad in ("0", "-1", "fast", "nan", "inf"):
        with pytest.raises(ValueError, match="speed must be"):
            parse_speed(bad)


def test_progress_bar():
    bar = progress_bar(50, 200, elapsed_s=1.25, span_s=5.0, width=20)
    assert bar.startswith("[#####...............]  25%")
    assert "1.2/5.0 s" in bar and "50/200 msgs" in bar
    assert progress_bar(0, 0, elapsed_s=0, span_s=0).startswith("[" + "#" * 30 + "] 100%")


def test_a_recorded_batch_goes_back_as_bundles_on_its_data_key():
    from schemas import bundles
    from schemas.batches import DEVICE_EULER, DEVICE_QUAT, IMU, JOINT, SEGMENT, encode
    from schemas.errors import BatchDecodeError
    from services.recorder.replay_core import to_wire_all

    rng = np.random.default_rng(1)
    cases = [
        (keys.unit_imu(S, "u1", 0), IMU, "raw", "u1", "0", "t_host_ns"),
        (keys.unit_device_quat(S, "u1", 2), DEVICE_QUAT, "raw", "u1", "2", "t_host_ns"),
        (keys.unit_device_euler(S, "u2", 3), DEVICE_EULER, "raw", "u2", "3", "t_host_ns"),
        (
            keys.bed_segment(S, "bed-1", "right_forearm"),
            SEGMENT,
            "segment",
            "bed-1",
            "right_forearm",
            "t_ns",
        ),
    ]
    for topic, kind, stage, owner, name, arrival in cases:
        x = kind.empty(5)
        x.view(np.uint8)[:] = rng.integers(0, 256, size=x.nbytes, dtype=np.uint8)
        x[arrival] = [100, 100, 100, 250, 250]  # two arrivals: two bundles, at those times
        wire = to_wire_all([topic], [encode(kind, x)], [100])
        assert [(m.key, m.time_ns) for m in wire] == [(keys.data(S, stage, "replay"), t)
                                                      for t in (100, 250)]  # fmt: skip
        got = [bundles.decode_streams(m.payload) for m in wire]
        assert [[(s.kind, s.owner, s.name) for s in g] for g in got] == [[(kind, owner, name)]] * 2
        assert b"".join(g[0].samples.tobytes() for g in got) == x.tobytes()
    # JSON goes back as recorded, on its own key; so does what nobody replays as a bundle.
    status = b'{"site": "clinic-a"}'
    joint = encode(JOINT, JOINT.empty(2))
    k = keys.bed_joint(S, "bed-1", "right_elbow")
    wire = to_wire_all([keys.unit_status(S, "u1"), k], [status, joint], [5, 6])
    assert [(m.key, m.payload, m.time_ns) for m in wire] == [
        (keys.unit_status(S, "u1"), status, 5),
        (k, joint, 6),
    ]
    with pytest.raises(BatchDecodeError):
        to_wire_all([keys.unit_imu(S, "u1", 0)], [encode(IMU, IMU.empty(2))[:-1]], [0])


def test_samples_that_arrived_together_are_replayed_as_one_bundle():
    """A unit's sensors came in one datagram; the recorder wrote each sensor's chunk as one
    message: they go back split by arrival and together (else kinematics waits for one
    segment's partner), in time order."""
    from schemas import bundles
    from schemas.batches import IMU, encode
    from services.recorder.replay_core import to_wire_all

    def imu(arrivals):
        x = IMU.empty(len(arrivals))
        x["t_host_ns"] = arrivals
        x["seq"] = np.arange(len(arrivals))
        return encode(IMU, x)

    t0, t1 = keys.unit_imu(S, "u1", 0), keys.unit_imu(S, "u1", 1)
    status = keys.unit_status(S, "u1")
    wire = to_wire_all(
        [t0, t1, status], [imu([10, 20, 30]), imu([10, 20]), b"{}"], [10, 10, 15]
    )  # fmt: skip
    raw = keys.data(S, "raw", "replay")
    assert [(m.key, m.time_ns) for m in wire] == [
        (raw, 10), (status, 15), (raw, 20), (raw, 30)
    ]  # fmt: skip
    per = [
        [(s.name, len(s.samples)) for s in bundles.decode_streams(m.payload)]
        for m in wire
        if m.key == raw
    ]
    assert per == [[("0", 1), ("1", 1)], [("0", 1), ("1", 1)], [("0", 1)]]
