"""End-to-end validation: the simulator's Motive-style truth file against a simulated session.

The RMSE `kinestream validate` prints (IMU vs the optical file, after its own calibration,
alignment and resampling) must match the RMSE computed directly from the simulator's truth
within 0.1°.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from recording.format import META_ASSIGNMENT, META_SESSION
from services.validate.metrics import rmse
from tests.conftest import cli
from tests.integration.pipeline_support import record_simulated_session, true_seconds
from tests.unit.test_report import _png_checks, write_recording

pytestmark = pytest.mark.integration
T0 = 1_765_520_000_000_000_000


def _printed_rmse(out: str) -> dict[str, float]:
    """Motion -> RMSE from the Table 5-like table `validate` prints."""
    found = {}
    for motion in ("Elbow flexion-extension", "Forearm pronation-supination"):
        m = re.search(rf"^{motion}\s+(\d+\.\d+)\s", out, flags=re.M)
        assert m, out
        found[motion] = float(m.group(1))
    return found


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> tuple[Path, Path, dict]:
    d = tmp_path_factory.mktemp("sim")
    truth, take = d / "truth.npz", d / "take.csv"
    res = cli(
        "simulate", "--dry-run", "--units", "2", "--seed", "4",
        "--truth", str(truth), "--motive", str(take),
    )  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    z = np.load(truth)
    return truth, take, {k: z[k] for k in z.files}


@pytest.mark.parametrize("unit", ["imocap-sim00", "imocap-sim01"])
def test_validate_rmse_matches_the_truth(simulated, tmp_path, unit):
    _, take, z = simulated
    arm = str(z[f"{unit}/arm"])
    t_s = z[f"{unit}/t_s"]
    cols = [f"{arm}_elbow_flexion_deg", f"{arm}_forearm_pronation_deg"]
    # A simulated session as kinestream would record it: the truth with IMU-like errors (gain,
    # slow drift, noise), only after the 5 s static calibration, on a host clock running 70 ppm
    # fast from an arbitrary epoch.
    rng = np.random.default_rng(7)
    imu = {}
    for k, c in enumerate(cols):
        slow = 2.0 * np.sin(2 * np.pi * t_s / (17.0 + 9 * k)) + 0.5
        x = z[f"{unit}/{c}"] * (1.0 + 0.025 * (k + 1)) + slow + rng.normal(0.0, 1.2, len(t_s))
        imu[c] = np.where(t_s >= 5.0, x, np.nan)
    t_ns = T0 + np.round(t_s * (1 + 70e-6) * 1e9).astype(np.int64)
    sensors = [
        {"unit": unit, "sensor": i, "segment": f"{arm}_{seg}", "mount_deg": [0, 0, 0]}
        for i, seg in enumerate(("upper_arm", "forearm"))
    ]
    rec = write_recording(
        tmp_path / "20261212T071755Z-0a0b0c.mcap",
        t_ns=t_ns,
        angles=imu,
        joint=f"{arm}_elbow",
        metadata={
            META_SESSION: {"site": "clinic-a", "bed": "bed-1", "start_ns": str(T0)},
            META_ASSIGNMENT: {"sensors": json.dumps(sensors)},
        },
    )
    out_dir = tmp_path / "validation"
    res = cli("validate", str(rec), "--reference", str(take), "--out", str(out_dir))
    assert res.returncode == 0, res.stdout + res.stderr
    # The unit's own rigid bodies were picked out of the two patients' take.
    assert f"arm '{unit}:upper_arm', forearm '{unit}:forearm'" in res.stdout
    printed = _printed_rmse(res.stdout)
    truth = {
        "Elbow flexion-extension": rmse(imu[cols[0]], z[f"{unit}/{cols[0]}"]),
        "Forearm pronation-supination": rmse(imu[cols[1]], z[f"{unit}/{cols[1]}"]),
    }
    for motion, value in truth.items():
        assert printed[motion] == pytest.approx(value, abs=0.1), (motion, res.stdout)
    summary = json.loads((out_dir / f"{rec.stem}.validation.json").read_text())
    assert summary["side"] == arm
    # Motive time = t_s + motive_t0_s and the host clock ran 70 ppm fast.
    assert summary["alignment"]["offset_s"] == pytest.approx(
        float(z[f"{unit}/motive_t0_s"]), abs=0.01
    )
    for name in ("overlay", "bland-altman"):
        _png_checks(
            (out_dir / f"{rec.stem}.validation-{name}.png").read_bytes(), min_hw=(600, 1200)
        )


def test_validate_reports_a_bad_reference_cleanly(simulated, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("Frame,Time\n0,0\n")
    rec = write_recording(
        tmp_path / "s.mcap",
        t_ns=T0 + np.arange(100) * 16_666_667,
        angles={
            "right_elbow_flexion_deg": np.zeros(100),
            "right_forearm_pronation_deg": np.zeros(100),
        },
        joint="right_elbow",
    )
    res = cli("validate", str(rec), "--reference", str(bad))
    assert res.returncode == 2
    assert "bad.csv:1: not a Motive CSV export" in res.stderr


@pytest.mark.timeout(120)
def test_validate_a_recorded_pipeline_session(tmp_path):
    """`kinestream run` records a simulated right arm; validate it against the Motive file.

    The truth RMSE maps each recorded joint sample to the simulator's truth through the
    recorded orientation batches (unit clock t_us -> session clock t_ns)."""
    from recording.reader import open_recording

    recs, truth, take = record_simulated_session(
        tmp_path, site="clinic-e2e", seed=5, duration_s=32, timeout_s=90
    )
    assert recs, f"no recording under {tmp_path / 'data'}"
    session = open_recording(recs[-1])
    z = np.load(truth)
    t_s = z["imocap-sim00/t_s"]
    t_ns, angles = session.joint_angles()
    ts = true_seconds(session, t_ns, z)
    res = cli("validate", str(recs[-1]), "--reference", str(take), "--out", str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    printed = _printed_rmse(res.stdout)
    pairs = (
        ("Elbow flexion-extension", "right_elbow_flexion_deg"),
        ("Forearm pronation-supination", "right_forearm_pronation_deg"),
    )
    cal = min(c.t_ns for c in session.calibrations() if c.ok)
    assert "earlier samples left out" in res.stdout
    for motion, col in pairs:
        calibrated = np.where(t_ns > cal, angles[col], np.nan)
        direct = rmse(calibrated, np.interp(ts, t_s, z[f"imocap-sim00/{col}"]))
        assert printed[motion] == pytest.approx(direct, abs=0.1), (motion, res.stdout)
