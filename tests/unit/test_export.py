"""CSV and OpenSim export of a recorded session."""

from __future__ import annotations

import io

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from schemas import keys
from schemas.batches import JOINT, SEGMENT, encode
from schemas.config import parse_clinic_config
from schemas.joints import JOINTS
from schemas.quat import from_rotation, to_rotation
from services.cli import main as cli
from services.recorder.export_csv import column_order, joint_table, write_csv
from services.recorder.opensim import common_grid, imu_column, write_mot, write_sto
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings

SITE = "clinic-a"
T0 = 1_765_000_000_000_000_000
CFG = parse_clinic_config({"site": SITE, "beds": [{"id": "bed-1", "patient": "p-001"}]})


def read_csv(text: str) -> tuple[list[str], np.ndarray]:
    """Parse what write_csv wrote: header, (N, 1+M) with NaN for empty."""
    lines = text.strip("\n").split("\n")
    header = lines[0].split(",")
    rows = [[float(c) if c else np.nan for c in ln.split(",")] for ln in lines[1:]]
    return header, np.array(rows, dtype=np.float64).reshape(len(rows), len(header))


def _joint(t: np.ndarray, angles: np.ndarray) -> np.ndarray:
    a = JOINT.empty(len(t))
    a["t_ns"] = t
    a["angles"] = np.nan
    a["angles"][:, : angles.shape[1]] = angles
    return a


def _session(tmp_path):
    """bed-1 with right elbow at 60 Hz and left knee on other times; returns the file and what
    was published per joint."""
    rng = np.random.default_rng(1)
    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path / "data"), config=CFG)
    t_el = T0 + np.arange(30, dtype=np.int64) * 16_666_667
    t_kn = T0 + 5_000_000 + np.arange(20, dtype=np.int64) * 25_000_000
    el = _joint(t_el, np.radians(rng.uniform(-30, 140, (30, 2))))
    kn = _joint(t_kn, np.radians(rng.uniform(-10, 120, (20, 2))))
    q = from_rotation(Rotation.random(30, random_state=2))
    segs = {}
    for name, off in (("right_upper_arm", 0), ("right_forearm", 3_000_000)):
        s = SEGMENT.empty(30)
        s["t_ns"] = t_el + off
        s["quat"] = (
            q if name == "right_forearm" else from_rotation(Rotation.random(30, random_state=4))
        )
        segs[name] = s
    for i in range(0, 30, 10):
        rec.handle(keys.bed_joint(SITE, "bed-1", "right_elbow"), encode(JOINT, el[i : i + 10]), T0)
        for name, s in segs.items():
            rec.handle(keys.bed_segment(SITE, "bed-1", name), encode(SEGMENT, s[i : i + 10]), T0)
    for i in range(0, 20, 5):
        rec.handle(keys.bed_joint(SITE, "bed-1", "left_knee"), encode(JOINT, kn[i : i + 5]), T0)
    rec.close()
    return rec.closed_files[0][0], el, kn, segs


def test_column_order_follows_the_catalog():
    cols = ["left_knee_flexion_deg", "zzz_custom", "right_forearm_pronation_deg"]
    cols += ["right_elbow_flexion_deg"]
    assert column_order(cols) == [
        "right_elbow_flexion_deg",
        "right_forearm_pronation_deg",
        "left_knee_flexion_deg",
        "zzz_custom",
    ]


def test_csv_export_equals_the_joint_angle_batches(tmp_path):
    path, el, kn, _ = _session(tmp_path)
    out = tmp_path / "out.csv"
    assert cli(["export", str(path), "--csv", str(out)]) == 0
    header, table = read_csv(out.read_text())
    side_r, side_l = JOINTS["elbow"].columns("right"), JOINTS["knee"].columns("left")
    assert header == ["t_s", *side_r, *side_l]
    assert header[1:3] == ["right_elbow_flexion_deg", "right_forearm_pronation_deg"]
    # one row per distinct sample time, in time order
    t_all = np.unique(np.concatenate([el["t_ns"], kn["t_ns"]]))
    assert len(table) == len(t_all) == 50
    from recording.reader import open_recording

    start = open_recording(path).start_ns()
    assert start <= t_all[0]
    np.testing.assert_allclose(table[:, 0], (t_all - start) * 1e-9, atol=1e-6)
    assert table[0, 0] >= 0
    for arr, cols in ((el, side_r), (kn, side_l)):
        rows = np.searchsorted(t_all, arr["t_ns"])
        for i, c in enumerate(cols):
            got = table[rows, header.index(c)]
            np.testing.assert_allclose(got, np.degrees(arr["angles"][:, i]), atol=1e-6)
        others = np.setdiff1d(np.arange(len(t_all)), rows)
        assert np.isnan(table[others][:, [header.index(c) for c in cols]]).all()


def test_write_csv_format():
    header, table = joint_table(
        t_ns=np.array([T0, T0 + 500_000_000]),
        columns={"right_elbow_flexion_deg": np.array([1.5, np.nan])},
        t0_ns=T0,
    )
    buf = io.StringIO()
    assert write_csv(buf, header, table) == 2
    assert buf.getvalue() == "t_s,right_elbow_flexion_deg\n0.000000,1.500000\n0.500000,\n"


def test_mot_header_and_table():
    buf = io.StringIO()
    t = np.array([0.0, 0.01, 0.02])
    cols = {"right_elbow_flexion_deg": np.array([0.0, 10.0, 20.5]), "b": np.array([1, np.nan, 3])}
    write_mot(buf, name="s1", t_s=t, columns=cols)
    lines = buf.getvalue().splitlines()
    assert lines[:6] == ["s1", "version=1", "nRows=3", "nColumns=3", "inDegrees=yes", "endheader"]
    assert lines[6].split("\t") == ["time", "right_elbow_flexion_deg", "b"]
    assert lines[8].split("\t") == ["0.01000000", "10.00000000", "NaN"]
    assert len(lines) == 7 + 3


def test_sto_header_and_quaternion_cells():
    buf = io.StringIO()
    q = {"thorax": np.array([[1.0, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]]), "right_hand": np.eye(4)[:2]}
    write_sto(buf, t_s=np.array([0.0, 1 / 60]), quats=q, data_rate_hz=60.0)
    lines = buf.getvalue().splitlines()
    assert lines[:5] == [
        "DataRate=60.000000",
        "DataType=Quaternion",
        "version=3",
        "OpenSimVersion=4.1",
        "endheader",
    ]
    assert lines[5].split("\t") == ["time", "torso_imu", "hand_r_imu"]
    cells = lines[7].split("\t")
    assert cells[0] == "0.016667"
    assert [float(v) for v in cells[1].split(",")] == [0.5, 0.5, 0.5, 0.5]
    assert [float(v) for v in cells[2].split(",")] == [0.0, 1.0, 0.0, 0.0]


def test_imu_columns_use_opensim_body_names():
    assert imu_column("right_forearm") == "radius_r_imu"
    assert imu_column("left_upper_arm") == "humerus_l_imu"
    assert imu_column("thorax") == "torso_imu"
    assert imu_column("right_shank") == "tibia_r_imu"
    assert imu_column("left_foot") == "calcn_l_imu"


def test_common_grid_slerps_onto_the_densest_stream():
    t_a = T0 + np.arange(11, dtype=np.int64) * 10_000_000
    t_b = T0 + 3_000_000 + np.arange(6, dtype=np.int64) * 20_000_000
    ra = Rotation.random(11, random_state=5)
    rb = Rotation.random(6, random_state=6)
    grid, q = common_grid({"a": (t_a, from_rotation(ra)), "b": (t_b, from_rotation(rb))})
    # a's times inside b's span [3 ms, 103 ms]
    np.testing.assert_array_equal(grid, t_a[(t_a >= t_b[0]) & (t_a <= t_b[-1])])
    np.testing.assert_allclose(q["a"], from_rotation(ra[1:11]), atol=1e-12)
    ref = Slerp((t_b - t_b[0]) * 1e-9, rb)((grid - t_b[0]) * 1e-9)
    assert np.degrees((to_rotation(q["b"]).inv() * ref).magnitude()).max() < 1e-9


def test_opensim_export_files(tmp_path):
    path, _, _, segs = _session(tmp_path)
    out = tmp_path / "osim"
    assert cli(["export", str(path), "--opensim", str(out)]) == 0
    mot = next(out.glob("*.mot")).read_text().splitlines()
    sto = next(out.glob("*.sto")).read_text().splitlines()
    assert mot[1:6] == ["version=1", "nRows=50", "nColumns=5", "inDegrees=yes", "endheader"]
    assert mot[6].split("\t")[:3] == [
        "time",
        "right_elbow_flexion_deg",
        "right_forearm_pronation_deg",
    ]
    assert sto[0].startswith("DataRate=") and float(sto[0][9:]) == pytest.approx(60.0, rel=1e-5)
    assert sto[1:5] == ["DataType=Quaternion", "version=3", "OpenSimVersion=4.1", "endheader"]
    assert sto[5].split("\t") == ["time", "humerus_r_imu", "radius_r_imu"]
    # the axis is the upper arm's times within the overlap; the forearm (3 ms later) is SLERPed
    rows = [ln.split("\t") for ln in sto[6:]]
    assert len(rows) == 29  # the first upper-arm sample precedes every forearm sample
    q_cells = np.array([[float(v) for v in r[2].split(",")] for r in rows])
    assert np.allclose(np.linalg.norm(q_cells, axis=1), 1.0, atol=1e-6)
    t_grid = segs["right_upper_arm"]["t_ns"][1:]
    f = segs["right_forearm"]
    ref = Slerp((f["t_ns"] - f["t_ns"][0]) * 1e-9, to_rotation(f["quat"]))(
        (t_grid - f["t_ns"][0]) * 1e-9
    )
    err = np.degrees((to_rotation(q_cells).inv() * ref).magnitude())
    assert err.max() < 1e-4


def test_export_needs_an_output(tmp_path):
    path, *_ = _session(tmp_path)
    assert cli(["export", str(path)]) == 2


@pytest.mark.parametrize("bad", ["x.mcap"])
def test_export_missing_file_is_a_clear_error(tmp_path, bad, capsys):
    assert cli(["export", str(tmp_path / bad), "--csv", str(tmp_path / "o.csv")]) == 2
    assert "cannot open recording" in capsys.readouterr().err


def _with_session_id(src, dst, session_id: str):
    """A copy of a recording whose `kinestream.session` metadata names another session id (what
    a crafted file would carry)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        metadata = list(reader.iter_metadata())
        messages = list(reader.iter_messages())
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        schemas, channels = {}, {}
        for schema, channel, msg in messages:
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(channel.schema_id, 0),
                    dict(channel.metadata),
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
        for m in metadata:
            data = dict(m.metadata)
            if m.name == "kinestream.session":
                data["session_id"] = session_id
            w.add_metadata(m.name, data)
        w.finish()
    return dst


@pytest.mark.parametrize("session_id", ["../../x", "/tmp/x", "a/b", "..", "x" * 65])
def test_opensim_export_refuses_a_session_id_that_would_leave_the_output_dir(
    tmp_path, session_id, capsys
):
    path, *_ = _session(tmp_path)
    crafted = _with_session_id(path, tmp_path / "crafted.mcap", session_id)
    out = tmp_path / "a" / "b" / "osim"
    assert cli(["export", str(crafted), "--opensim", str(out)]) == 2
    assert "refusing to export" in capsys.readouterr().err
    # Nothing written anywhere under tmp_path but the two recordings (not even the out dir).
    written = sorted(p.name for p in tmp_path.rglob("*") if p.is_file() and p.suffix != ".mcap")
    assert written == [], written
    assert not out.exists()


def test_opensim_export_names_the_files_by_a_good_session_id(tmp_path):
    path, *_ = _session(tmp_path)
    crafted = _with_session_id(path, tmp_path / "renamed.mcap", "20261217T120000Z-abc123")
    out = tmp_path / "osim"
    assert cli(["export", str(crafted), "--opensim", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "20261217T120000Z-abc123.mot",
        "20261217T120000Z-abc123.sto",
    ]
