"""OptiTrack Motive CSV import: the real 1.21 sample, a 1.23-style layout, malformed files."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.errors import KinestreamError
from schemas.quat import to_rotation, wxyz
from services.validate.errors import MotiveFormatError
from services.validate.motive import parse_motive, read_motive

SAMPLE = "data/optitrack/sample_optitrack_take.csv"


@pytest.fixture
def sample(shared):
    return read_motive(shared / SAMPLE)


def test_real_sample_metadata_and_rigid_body(sample):
    assert sample.format_version == "1.21"
    assert sample.n == 250
    assert sample.frame_rate_hz == 120.0
    assert sample.rotation_type == "Quaternion"
    assert list(sample.rigid_bodies) == ["Rigid Body 1"]  # markers are not rigid bodies
    np.testing.assert_array_equal(sample.frame, np.arange(250))
    assert sample.t_s[1] == pytest.approx(1 / 120, abs=1e-6)
    assert sample.t_s[-1] == pytest.approx(249 / 120, abs=1e-5)
    rb = sample.rigid_body("Rigid Body 1")
    assert rb.asset_id == "CF5107FCB3ED11E565670A50E6808782"
    assert rb.tracked().all()
    norms = np.linalg.norm(rb.quat, axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-5)
    # First row: X,Y,Z,W = 0.000035,0.000016,-0.000030,-1 -> stored w,x,y,z; position in m.
    np.testing.assert_allclose(rb.quat[0], [-1.0, 0.000035, 0.000016, -0.000030])
    np.testing.assert_allclose(rb.position[0], [0.060002, 0.019150, 0.076611])
    assert rb.mean_error is not None and rb.mean_error[0] == pytest.approx(0.000004)


def test_rigid_body_lookup_lists_names(sample):
    with pytest.raises(MotiveFormatError, match=r"'Rigid Body 1'"):
        sample.rigid_body("Forearm")


def _write_123(
    path,
    *,
    t_s: np.ndarray,
    bodies: dict[str, tuple[np.ndarray, np.ndarray]],
    rng: np.random.Generator,
    rotation_type: str = "Quaternion",
    units: str = "Meters",
    euler: dict[str, np.ndarray] | None = None,
) -> None:
    """A Motive 1.23-style export: labelled Type/Name/ID/Parent rows, a marker asset, columns
    of every asset shuffled (axes within a quantity too)."""
    cols: list[tuple[str, str, str, str, str, str, np.ndarray]] = []
    for k, (name, (quat_wxyz, pos)) in enumerate(bodies.items()):
        if rotation_type == "Quaternion":
            rot = {"X": quat_wxyz[:, 1], "Y": quat_wxyz[:, 2], "Z": quat_wxyz[:, 3]}
            rot["W"] = quat_wxyz[:, 0]
        else:
            e = euler[name]
            rot = {"X": e[:, 0], "Y": e[:, 1], "Z": e[:, 2]}
        for ax, v in rot.items():
            cols.append(("Rigid Body", name, str(k + 1), "", "Rotation", ax, v))
        for i, ax in enumerate("XYZ"):
            cols.append(("Rigid Body", name, str(k + 1), "", "Position", ax, pos[:, i]))
        err = np.full(len(t_s), 0.0002)
        cols.append(("Rigid Body", name, str(k + 1), "", "Mean Marker Error", "", err))
        for i, ax in enumerate("XYZ"):
            cols.append(("Marker", f"{name}:Marker1", "7", name, "Position", ax, pos[:, i] + 0.01))
    order = rng.permutation(len(cols))
    cols = [cols[i] for i in order]
    meta = (
        "Format Version,1.23,Take Name,T1,Take Notes,,Capture Frame Rate,120.000000,"
        "Export Frame Rate,120.000000,Capture Start Time,2023-06-02 12.09.45.344 PM,"
        f"Capture Start Frame,0,Total Frames in Take,{len(t_s)},Total Exported Frames,"
        f"{len(t_s)},Rotation Type,{rotation_type},Length Units,{units},Coordinate Space,Global"
    )
    lines = [meta, ""]
    for label, idx in (("Type", 0), ("Name", 1), ("ID", 2), ("Parent", 3)):
        lines.append("," + label + "," + ",".join(c[idx] for c in cols))
    lines.append(",," + ",".join(c[4] for c in cols))
    lines.append("Frame,Time (Seconds)," + ",".join(c[5] for c in cols))
    for i, t in enumerate(t_s):
        vals = ["" if not np.isfinite(c[6][i]) else f"{c[6][i]:.6f}" for c in cols]
        lines.append(f"{i},{t:.6f}," + ",".join(vals))
    path.write_text("\r\n".join(lines) + "\r\n", encoding="utf-8")


def test_motive_123_with_parent_rows_and_shuffled_columns_parses_the_same(sample, tmp_path):
    rb = sample.rigid_body("Rigid Body 1")
    rng = np.random.default_rng(4)
    other_q = wxyz(Rotation.random(sample.n, random_state=3).as_quat())
    other_p = rng.normal(0.0, 1.0, (sample.n, 3))
    other_q[10] = np.nan  # an occluded frame: empty fields
    other_p[10] = np.nan
    bodies = {"Rigid Body 1": (rb.quat, rb.position), "Forearm": (other_q, other_p)}
    _write_123(tmp_path / "t123.csv", t_s=sample.t_s, bodies=bodies, rng=rng)
    take = read_motive(tmp_path / "t123.csv")
    assert take.format_version == "1.23"
    assert sorted(take.rigid_bodies) == ["Forearm", "Rigid Body 1"]
    got = take.rigid_body("Rigid Body 1")
    np.testing.assert_allclose(got.quat, rb.quat, atol=1e-6)
    np.testing.assert_allclose(got.position, rb.position, atol=1e-6)
    np.testing.assert_allclose(take.t_s, sample.t_s, atol=1e-6)
    fa = take.rigid_body("Forearm")
    assert fa.asset_id == "2"
    assert np.isnan(fa.quat[10]).all() and np.isnan(fa.position[10]).all()
    assert fa.tracked().sum() == sample.n - 1
    np.testing.assert_allclose(fa.quat[11], np.round(other_q[11], 6), atol=1e-6)


def test_euler_rotation_type_and_millimetres(tmp_path):
    rng = np.random.default_rng(1)
    t = np.arange(20) / 120.0
    r = Rotation.from_euler("XYZ", rng.uniform(-60, 60, (20, 3)), degrees=True)
    pos_mm = rng.uniform(-1000, 1000, (20, 3))
    euler = {"RB": np.round(r.as_euler("XYZ", degrees=True), 6)}
    _write_123(
        tmp_path / "e.csv",
        t_s=t,
        bodies={"RB": (np.zeros((20, 4)), pos_mm)},
        rng=rng,
        rotation_type="XYZ",
        units="Millimeters",
        euler=euler,
    )
    take = read_motive(tmp_path / "e.csv")
    rb = take.rigid_body("RB")
    got = to_rotation(rb.quat)
    assert np.degrees((got.inv() * r).magnitude()).max() < 1e-3
    np.testing.assert_allclose(rb.position, np.round(pos_mm, 6) / 1000.0, atol=1e-9)


GOOD_HEAD = (
    "Format Version,1.21,Take Name,x,Export Frame Rate,120.000000,Rotation Type,Quaternion\n"
    "\n"
    ",,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body\n"
    ",,RB,RB,RB,RB,RB,RB,RB\n"
    ",,1,1,1,1,1,1,1\n"
    ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position\n"
    "Frame,Time,X,Y,Z,W,X,Y,Z\n"
)
ROW0 = "0,0.000000,0,0,0,1,0.1,0.2,0.3\n"
ROW1 = "1,0.008333,0,0,0,1,0.1,0.2,0.3\n"


def test_minimal_file_parses():
    take = parse_motive(GOOD_HEAD + ROW0 + ROW1, source="m.csv")
    np.testing.assert_allclose(take.rigid_body("RB").quat, [[1, 0, 0, 0], [1, 0, 0, 0]])


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("", r"m\.csv: empty file"),
        ("Frame,Time,X\n0,0,1\n", r"m\.csv:1: not a Motive CSV export"),
        (GOOD_HEAD.replace("1.21", "1.10", 1) + ROW0, r"m\.csv:1: .*1\.10 is not supported"),
        (GOOD_HEAD.replace("Quaternion", "Matrix", 1) + ROW0, r"m\.csv:1: unknown Rotation Type"),
        (GOOD_HEAD + ROW0 + "1,0.008333,0,0,zero,1,0.1,0.2,0.3\n", r"m\.csv:9: .*RB rotation Z"),
        (GOOD_HEAD + ROW0 + "0,0.000000,0,0,0,1,0.1,0.2,0.3\n", r"m\.csv:9: Time does not"),
        (GOOD_HEAD + ROW0 + ",0.01,0,0,0,1,0.1,0.2,0.3\n", r"m\.csv:9: empty Frame"),
        (GOOD_HEAD + ROW0 + "1,0.01,0,0,0,1,0.1,0.2,0.3,7\n", r"m\.csv:9: 10 fields"),
        (GOOD_HEAD.replace(",X,Y,Z,W,", ",X,Y,Z,Q,"), r"m\.csv:7: .*lacks rotation column\(s\) W"),
        (GOOD_HEAD.replace(",X,Y,Z,W,", ",X,X,Z,W,"), r"m\.csv:7: .*two rotation X columns"),
        (GOOD_HEAD.split("Frame,")[0] + ROW0, r"m\.csv:7: data before the"),
        (GOOD_HEAD.split("Frame,")[0], r"m\.csv: no 'Frame,Time,...' axis row"),
        (GOOD_HEAD, r"m\.csv: no data rows after line 7"),
        (GOOD_HEAD.replace("Frame,Time,", "Frame,Stamp,") + ROW0, r"m\.csv:7: no Time column"),
    ],
)
def test_malformed_files_raise_clear_errors(text, pattern):
    with pytest.raises(MotiveFormatError, match=pattern) as info:
        parse_motive(text, source="m.csv")
    assert isinstance(info.value, KinestreamError)


def test_missing_file_is_a_motive_error(tmp_path):
    with pytest.raises(MotiveFormatError, match="cannot read Motive export"):
        read_motive(tmp_path / "absent.csv")


def test_blank_and_short_rows_are_missing_values():
    text = GOOD_HEAD + ROW0 + "1,0.008333, ,,,,0.1\n"  # spaces, empties, a truncated row
    rb = parse_motive(text, source="m.csv").rigid_body("RB")
    assert np.isnan(rb.quat[1]).all()
    assert rb.position[1, 0] == pytest.approx(0.1) and np.isnan(rb.position[1, 1:]).all()
    assert rb.tracked().tolist() == [True, False]
