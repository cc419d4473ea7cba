"""Viewer channel encoders: byte-for-byte ROS 2 CDR, protobuf FrameTransform, body layout,
and what rerun 0.41 makes of a recorded file."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from scipy.spatial.transform import Rotation

from recording.format import BATCH_ENCODING
from schemas import keys
from schemas.batches import IMU, JOINT, SEGMENT, decode, encode
from schemas.config import parse_clinic_config
from schemas.quat import from_rotation
from services.recorder import viewer_channels as vc
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings
from tests.conftest import rerun_cli

RNG = np.random.default_rng(7)
T0 = 1_765_000_000_000_000_000


def _times(n: int) -> np.ndarray:
    # odd nanoseconds on purpose: the stamp split must keep every digit
    return T0 + np.arange(n, dtype=np.int64) * 8_333_333 + RNG.integers(0, 999, n)


def _stamp(t: int) -> dict:
    return {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}


def test_joint_state_cdr_is_byte_identical_to_mcap_ros2_and_decodes_back():
    names = ["right_elbow_flexion_deg", "right_forearm_pronation_deg"]
    t = _times(6)
    pos = RNG.normal(size=(6, 2))
    out = vc.joint_state_cdr(t_ns=t, positions_rad=pos, names=names)
    assert out.shape[0] == 6 and out.dtype == np.uint8
    enc = serialize_dynamic(vc.JOINT_STATE, vc.JOINT_STATE_MSGDEF)[vc.JOINT_STATE]
    dec = generate_dynamic(vc.JOINT_STATE, vc.JOINT_STATE_MSGDEF)[vc.JOINT_STATE]
    for i, row in enumerate(vc.rows(out)):
        ref = enc(
            {
                "header": {"stamp": _stamp(int(t[i])), "frame_id": ""},
                "name": names,
                "position": pos[i].tolist(),
                "velocity": [],
                "effort": [],
            }
        )
        assert row == bytes(ref)
        msg = dec(row)
        assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t[i]
        assert list(msg.name) == names
        np.testing.assert_array_equal(msg.position, pos[i])
        assert list(msg.velocity) == [] and list(msg.effort) == []


def test_joint_state_three_motions():
    names = ["right_shoulder_flexion_deg", "right_shoulder_abduction_deg", "x"]
    t = _times(3)
    pos = RNG.normal(size=(3, 3))
    dec = generate_dynamic(vc.JOINT_STATE, vc.JOINT_STATE_MSGDEF)[vc.JOINT_STATE]
    for i, row in enumerate(vc.rows(vc.joint_state_cdr(t_ns=t, positions_rad=pos, names=names))):
        msg = dec(row)
        assert list(msg.name) == names
        np.testing.assert_array_equal(msg.position, pos[i])


@pytest.mark.parametrize("frame_id", ["u/0", "imocap-sim00/12", "abc"])
def test_imu_cdr_is_byte_identical_to_mcap_ros2(frame_id: str):
    t = _times(5)
    acc, gyr = RNG.normal(size=(5, 3)), RNG.normal(size=(5, 3))
    out = vc.imu_cdr(t_ns=t, acc=acc, gyr=gyr, frame_id=frame_id)
    enc = serialize_dynamic(vc.IMU, vc.IMU_MSGDEF)[vc.IMU]
    dec = generate_dynamic(vc.IMU, vc.IMU_MSGDEF)[vc.IMU]
    for i, row in enumerate(vc.rows(out)):
        ref = enc(
            {
                "header": {"stamp": _stamp(int(t[i])), "frame_id": frame_id},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                "orientation_covariance": [-1.0] + [0.0] * 8,
                "angular_velocity": dict(zip("xyz", gyr[i].tolist(), strict=True)),
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": dict(zip("xyz", acc[i].tolist(), strict=True)),
                "linear_acceleration_covariance": [0.0] * 9,
            }
        )
        assert row == bytes(ref)
        msg = dec(row)
        assert msg.header.frame_id == frame_id
        got_acc = [msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z]
        got_gyr = [msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z]
        np.testing.assert_array_equal(got_acc, acc[i])
        np.testing.assert_array_equal(got_gyr, gyr[i])
        assert msg.orientation_covariance[0] == -1.0


def test_magnetic_field_cdr_in_tesla():
    t = _times(4)
    mag = RNG.normal(scale=30.0, size=(4, 3))  # µT
    out = vc.magnetic_field_cdr(t_ns=t, mag_ut=mag, frame_id="u/3")
    enc = serialize_dynamic(vc.MAGNETIC_FIELD, vc.MAGNETIC_FIELD_MSGDEF)[vc.MAGNETIC_FIELD]
    dec = generate_dynamic(vc.MAGNETIC_FIELD, vc.MAGNETIC_FIELD_MSGDEF)[vc.MAGNETIC_FIELD]
    for i, row in enumerate(vc.rows(out)):
        ref = enc(
            {
                "header": {"stamp": _stamp(int(t[i])), "frame_id": "u/3"},
                "magnetic_field": dict(zip("xyz", (mag[i] * 1e-6).tolist(), strict=True)),
                "magnetic_field_covariance": [0.0] * 9,
            }
        )
        assert row == bytes(ref)
        f = dec(row).magnetic_field
        np.testing.assert_allclose([f.x, f.y, f.z], mag[i] * 1e-6, rtol=1e-15)


def test_frame_transform_protobuf_round_trip():
    t = _times(5)
    q = from_rotation(Rotation.random(5, random_state=3))
    tr = RNG.normal(size=(5, 3))
    packed = vc.frame_transforms_packed(
        t_ns=t, quat_wxyz=q, translation_m=tr, parent="world", child="seg"
    )
    out = vc.split_packed(*packed)
    assert len(out) == 5
    for i, data in enumerate(out):
        m = FrameTransform.FromString(data)
        assert m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos == t[i]
        assert (m.parent_frame_id, m.child_frame_id) == ("world", "seg")
        np.testing.assert_array_equal(
            [m.rotation.w, m.rotation.x, m.rotation.y, m.rotation.z], q[i]
        )
        np.testing.assert_array_equal([m.translation.x, m.translation.y, m.translation.z], tr[i])


def test_layout_hangs_the_forearm_at_the_end_of_the_upper_arm():
    # Calibration pose facing east: segment X -> east, Y (proximal) -> up, Z (right) -> south.
    cal = Rotation.from_euler("x", 90, degrees=True)
    flexed = cal * Rotation.from_euler("z", 90, degrees=True)  # shoulder flexed 90° (segment Z)
    lay = vc.SegmentLayout()
    shoulder = np.array([0.0, -0.18, 1.40])  # no thorax: the nominal right shoulder
    np.testing.assert_allclose(lay.origin("right_upper_arm"), shoulder)
    t_ua = np.array([0, 10, 20]) * 1_000_000
    q_ua = from_rotation(Rotation.concatenate([cal, flexed, flexed]))
    t_fa = np.array([5, 15, 25]) * 1_000_000  # each forearm sample uses the upper arm before it
    q_fa = from_rotation(Rotation.concatenate([cal, cal, cal]))
    org = lay.origins({"right_forearm": (t_fa, q_fa), "right_upper_arm": (t_ua, q_ua)})
    np.testing.assert_allclose(org["right_upper_arm"], np.tile(shoulder, (3, 1)))
    want = shoulder + np.array([[0, 0, -0.30], [0.30, 0, 0], [0.30, 0, 0]])  # hanging, in front
    np.testing.assert_allclose(org["right_forearm"], want, atol=1e-12)
    # the next call: a forearm sample before any new upper-arm sample uses the last one
    org = lay.origins({"right_forearm": (np.array([30_000_000]), q_fa[:1])})
    np.testing.assert_allclose(org["right_forearm"], want[-1:], atol=1e-12)
    np.testing.assert_allclose(lay.origin("right_forearm"), want[-1], atol=1e-12)
    # with a thorax the shoulders hang from it: right at +Z (south), left at -Z
    turned = Rotation.from_euler("z", 90, degrees=True) * cal  # patient facing north
    t_th = np.array([0, 100]) * 1_000_000
    org = lay.origins(
        {
            "thorax": (t_th, from_rotation(Rotation.concatenate([cal, turned]))),
            "right_upper_arm": (np.array([50, 150]) * 1_000_000, q_ua[:2]),
            "left_upper_arm": (np.array([50, 150]) * 1_000_000, q_ua[:2]),
        }
    )
    np.testing.assert_allclose(
        org["right_upper_arm"], [[0, -0.18, 1.40], [0.18, 0, 1.40]], atol=1e-12
    )
    np.testing.assert_allclose(
        org["left_upper_arm"], [[0, 0.18, 1.40], [-0.18, 0, 1.40]], atol=1e-12
    )


def test_decimation_keeps_phase_across_batches():
    seen, kept = 0, []
    for n in (3, 5, 1, 7):
        m = vc.decimate_mask(n, start=seen, every=4)
        kept += list(np.arange(seen, seen + n)[m])
        seen += n
    assert kept == [0, 4, 8, 12]
    assert vc.decimate_mask(5, start=9, every=1).all()


# --- a recorder-made file through the mcap decoders and through rerun -----------------------------
def _record(tmp_path, *, viewer_rate_hz: float = 0.0) -> str:
    cfg = parse_clinic_config(
        {
            "site": "clinic-a",
            "beds": [
                {
                    "id": "bed-1",
                    "patient": "p-001",
                    "sensors": [
                        {"unit": "u1", "sensor": 0, "segment": "right_upper_arm"},
                        {"unit": "u1", "sensor": 1, "segment": "right_forearm"},
                    ],
                }
            ],
        }
    )
    st = RecorderSettings(site="clinic-a", data_dir=tmp_path, viewer_rate_hz=viewer_rate_hz)
    rec = Recorder(st, config=cfg)
    n = 20
    t = T0 + np.arange(n, dtype=np.int64) * 16_666_667
    imu = IMU.empty(n)
    imu["t_host_ns"], imu["seq"] = t, np.arange(n)
    imu["acc"], imu["gyr"], imu["mag"] = [0.1, 0.2, 9.8], [0.01, 0.02, 0.03], [20, 0, -40]
    seg = SEGMENT.empty(n)
    seg["t_ns"] = t
    seg["quat"] = from_rotation(
        Rotation.from_euler("z", np.linspace(0, 90, n)[:, None], degrees=True)
    )
    jnt = JOINT.empty(n)
    jnt["t_ns"] = t
    jnt["angles"][:, 0] = np.radians(np.linspace(0, 90, n))
    jnt["angles"][:, 1] = np.radians(np.linspace(0, -45, n))
    jnt["angles"][:, 2] = np.nan
    for i in range(0, n, 5):
        sl = slice(i, i + 5)
        rec.handle(keys.unit_imu("clinic-a", "u1", 0), encode(IMU, imu[sl]), int(t[i]))
        for segname in ("right_upper_arm", "right_forearm"):
            key = keys.bed_segment("clinic-a", "bed-1", segname)
            rec.handle(key, encode(SEGMENT, seg[sl]), int(t[i]))
        rec.handle(keys.bed_joint("clinic-a", "bed-1", "right_elbow"), encode(JOINT, jnt[sl]), 0)
    rec.close()
    assert not rec.errors
    (path, _, _) = rec.closed_files[0]
    return str(path)


def test_recorded_viewer_channels_decode_with_the_mcap_decoders(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as PbFactory
    from mcap_ros2.decoder import DecoderFactory as RosFactory

    path = _record(tmp_path)
    got: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[RosFactory(), PbFactory()])
        topics = ["/viewer/joint/right_elbow", "/viewer/imu/u1/0", "/viewer/mag/u1/0"]
        topics += ["/viewer/segment/right_forearm"]
        for _, ch, _, msg in reader.iter_decoded_messages(topics=topics):
            got.setdefault(ch.topic, []).append(msg)
    assert {k: len(v) for k, v in got.items()} == dict.fromkeys(topics, 20)
    js = got["/viewer/joint/right_elbow"]
    assert list(js[0].name) == ["right_elbow_flexion", "right_forearm_pronation"]
    np.testing.assert_allclose(js[-1].position, np.radians([90.0, -45.0]))
    assert got["/viewer/imu/u1/0"][3].linear_acceleration.z == 9.8
    assert got["/viewer/mag/u1/0"][0].magnetic_field.z == pytest.approx(-40e-6)
    ft = got["/viewer/segment/right_forearm"][-1]
    assert ft.child_frame_id == "right_forearm" and ft.parent_frame_id == "world"
    assert ft.rotation.w == pytest.approx(np.cos(np.radians(45)))
    # the forearm hangs from the (rotated) upper arm, not at the origin
    assert np.hypot(ft.translation.x, ft.translation.y) > 0.1


RERUN = rerun_cli()


@pytest.mark.skipif(RERUN is None, reason="rerun CLI not installed")
def test_rerun_checks_and_converts_the_viewer_channels(tmp_path):
    import rerun.chunk as rc

    path = _record(tmp_path)
    chk = subprocess.run([RERUN, "mcap", "check", path], capture_output=True, text=True, timeout=60)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    rrd = tmp_path / "out.rrd"
    conv = subprocess.run(
        [RERUN, "mcap", "convert", path, "-o", str(rrd)], capture_output=True, text=True, timeout=60
    )
    assert conv.returncode == 0, conv.stderr
    comps: dict[str, set[str]] = {}
    rows: dict[str, int] = {}
    for ch in rc.RrdReader(rrd).stream():
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        comps.setdefault(ch.entity_path, set()).update(n for n in rb.schema.names if ":" in n)
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + rb.num_rows
        if ch.entity_path == "/viewer/joint/right_elbow/position":
            last = rb.slice(rb.num_rows - 1, 1)
            scal = last.column("Scalars:scalars").to_pylist()[0]
            np.testing.assert_allclose(scal, np.radians([90.0, -45.0]))
            assert last.column("SeriesLines:names").to_pylist()[0] == [
                "right_elbow_flexion",
                "right_forearm_pronation",
            ]
    # FrameTransform -> transforms with frame names
    seg = comps["/viewer/segment/right_forearm"]
    assert {"Transform3D:quaternion", "Transform3D:translation", "Transform3D:child_frame"} <= seg
    assert rows["/viewer/segment/right_forearm"] == 20
    # JointState -> scalar series per sample; Imu -> scalars (gyr, acc); MagneticField -> arrows
    assert "Scalars:scalars" in comps["/viewer/joint/right_elbow/position"]
    assert rows["/viewer/joint/right_elbow/position"] == 20
    assert "Scalars:scalars" in comps["/viewer/imu/u1/0"]
    assert "Arrows3D:vectors" in comps["/viewer/mag/u1/0"]
    # the lossless batch channels stay raw blobs (rerun does not know the encoding)
    assert comps["/kinestream/clinic-a/bed/bed-1/joint/right_elbow"] == {"McapMessage:data"}


def test_viewer_channels_keep_their_rate_and_the_lossless_channels_every_sample(tmp_path):
    from mcap.reader import make_reader

    path = _record(tmp_path, viewer_rate_hz=20.0)  # 20 samples at 60 Hz: 1/3 of a second
    counts: dict[str, int] = {}
    samples: dict[str, int] = {}
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if ch.message_encoding == BATCH_ENCODING:
                samples[ch.topic] = samples.get(ch.topic, 0) + len(decode(msg.data)[1])
    # One message per 50 ms bucket of the session clock: the buckets 0..6 that 20 samples
    # 16.7 ms apart span (T0 is on a bucket boundary), for every viewer channel alike.
    viewer = {k: v for k, v in counts.items() if k.startswith("/viewer/")}
    assert viewer and set(viewer.values()) == {7}, viewer
    assert set(samples.values()) == {20}, samples  # the lossless channels lose nothing


def test_rate_masks_of_many_streams_are_each_streams_rate_mask():
    rng = np.random.default_rng(3)
    for _ in range(200):
        counts = rng.integers(1, 30, rng.integers(1, 8)).tolist()
        period = int(rng.choice([1_000_000, 33_333_333, 1_000_000_000]))
        ts = [T0 + rng.integers(-(10**9), 10**10, c) for c in counts]  # unsorted too
        ts = [np.sort(t) if rng.random() < 0.7 else t for t in ts]
        lasts = [int(rng.choice([-1, T0 // period + int(rng.integers(-5, 300))])) for _ in ts]
        keep, newest = vc.rate_masks(np.concatenate(ts), counts, period_ns=period,
                                     last_buckets=lasts)  # fmt: skip
        want = [
            vc.rate_mask(t, period_ns=period, last_bucket=b) for t, b in zip(ts, lasts, strict=True)
        ]
        assert keep.tolist() == np.concatenate([w[0] for w in want]).tolist()
        assert newest == [w[1] for w in want]


def test_viewer_messages_of_many_streams_are_each_streams_own():
    """The bulk encoders (every bed's streams in one pass) give each stream exactly the bytes
    the one-stream encoders give it: frame ids of other lengths, other joints and children."""
    counts = [3, 1, 5, 2]
    n = sum(counts)
    t = _times(n)
    acc, gyr, mag = RNG.normal(size=(n, 3)), RNG.normal(size=(n, 3)), RNG.normal(size=(n, 3))
    angles = RNG.normal(size=(n, 3))
    q = Rotation.random(n, random_state=5).as_quat()[:, [3, 0, 1, 2]]
    tr = RNG.normal(size=(n, 3))
    frames = ["u1/0", "unit-22/1", "u1/0", "a-very-long-unit-name/12"]
    names = [("a_flexion", "a_pronation"), ("b_x",), ("a_flexion", "a_pronation"), ("b_x",)]
    children = ["right_upper_arm", "right_forearm", "right_upper_arm", "head"]
    imu = vc.imu_cdr_streams(t_ns=t, acc=acc, gyr=gyr, frame_ids=frames, counts=counts)
    mf = vc.magnetic_field_cdr_streams(t_ns=t, mag_ut=mag, frame_ids=frames, counts=counts)
    js = vc.joint_state_cdr_streams(t_ns=t, angles=angles, names=names, counts=counts)
    ft = vc.frame_transforms_streams(t_ns=t, quat_wxyz=q, translation_m=tr, parent="world",
                                     children=children, counts=counts)  # fmt: skip
    ends = np.cumsum(counts)
    for i, (a, b) in enumerate(zip(ends - counts, ends, strict=True)):
        one = slice(a, b)
        want = vc.imu_cdr(t_ns=t[one], acc=acc[one], gyr=gyr[one], frame_id=frames[i])
        assert imu[i].tobytes() == want.tobytes() and imu[i].shape == want.shape
        want = vc.magnetic_field_cdr(t_ns=t[one], mag_ut=mag[one], frame_id=frames[i])
        assert mf[i].tobytes() == want.tobytes() and mf[i].shape == want.shape
        k = len(names[i])
        want = vc.joint_state_cdr(t_ns=t[one], positions_rad=angles[one, :k], names=names[i])
        assert js[i].tobytes() == want.tobytes() and js[i].shape == want.shape
        rows, keep = vc.frame_transforms_rows(t_ns=t[one], quat_wxyz=q[one],
                                              translation_m=tr[one], parent="world",
                                              child=children[i])  # fmt: skip
        assert ft[i][0][ft[i][1]].tobytes() == rows[keep].tobytes()
