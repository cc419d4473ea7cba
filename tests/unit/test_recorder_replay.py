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


def test_to_wire_sends_a_recorded_batch_as_a_one_stream_bundle_on_its_data_key():
    from schemas import bundles
    from schemas.batches import DEVICE_EULER, DEVICE_QUAT, IMU, JOINT, SEGMENT, encode
    from schemas.errors import BatchDecodeError
    from services.recorder.replay_core import to_wire

    rng = np.random.default_rng(1)
    cases = [
        (keys.unit_imu(S, "u1", 0), IMU, "raw", "u1", "0"),
        (keys.unit_device_quat(S, "u1", 2), DEVICE_QUAT, "raw", "u1", "2"),
        (keys.unit_device_euler(S, "u2", 3), DEVICE_EULER, "raw", "u2", "3"),
        (
            keys.bed_segment(S, "bed-1", "right_forearm"),
            SEGMENT,
            "segment",
            "bed-1",
            "right_forearm",
        ),
    ]
    for topic, kind, stage, owner, name in cases:
        x = kind.empty(5)
        x.view(np.uint8)[:] = rng.integers(0, 256, size=x.nbytes, dtype=np.uint8)
        key, payload = to_wire(topic, encode(kind, x))
        assert key == keys.data(S, stage, "replay")
        (s,) = bundles.decode(payload)
        assert (s.kind, s.owner, s.name) == (kind, owner, name)
        assert s.samples.tobytes() == x.tobytes()
    # JSON goes back as recorded, on its own key; so does what nobody replays as a bundle.
    status = b'{"site": "clinic-a"}'
    assert to_wire(keys.unit_status(S, "u1"), status) == (keys.unit_status(S, "u1"), status)
    joint = encode(JOINT, JOINT.empty(2))
    k = keys.bed_joint(S, "bed-1", "right_elbow")
    assert to_wire(k, joint) == (k, joint)
    with pytest.raises(BatchDecodeError):
        to_wire(keys.unit_imu(S, "u1", 0), encode(IMU, IMU.empty(2))[:-1])


def test_batches_received_together_are_replayed_as_one_bundle():
    """A unit's sensors came in one bundle; the recorder wrote them with that receive time: they
    go back together (else kinematics waits for one segment's partner), the order kept."""
    from schemas import bundles
    from schemas.batches import IMU, encode
    from services.recorder.replay_core import to_wire_all

    a, b, c = (encode(IMU, IMU.empty(n)) for n in (2, 3, 4))
    t0, t1 = keys.unit_imu(S, "u1", 0), keys.unit_imu(S, "u1", 1)
    status = keys.unit_status(S, "u1")
    wire = to_wire_all([t0, t1, status, t0, t1], [a, b, b"{}", c, a], [10, 10, 10, 20, 30])
    assert [(m.key, m.time_ns) for m in wire] == [
        (keys.data(S, "raw", "replay"), 10),
        (status, 10),
        (keys.data(S, "raw", "replay"), 20),
        (keys.data(S, "raw", "replay"), 30),
    ]
    first = bundles.decode(wire[0].payload)
    assert [(s.name, len(s.samples)) for s in first] == [("0", 2), ("1", 3)]
    assert [len(bundles.decode(m.payload)) for m in (wire[2], wire[3])] == [1, 1]
