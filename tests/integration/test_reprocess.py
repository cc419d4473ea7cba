"""`kinestream reprocess` on a session the real pipeline recorded (`kinestream run` + the
simulator): its angles against the simulator's truth are at least as good as the live ones, the
original file is untouched, and report, export and validate read the new file."""

from __future__ import annotations

import hashlib
import json
import re

import numpy as np
import pytest

from recording.format import META_REPROCESSED, reprocessed_path
from recording.reader import open_recording
from tests.conftest import cli
from tests.integration.pipeline_support import record_simulated_session
from tests.integration.truth_support import COLS, live_calibrated_from_s, truth_rmse

pytestmark = pytest.mark.integration


@pytest.mark.timeout(240)
def test_reprocess_a_recorded_session_is_at_least_as_accurate_as_live(tmp_path):
    recs, truth, take = record_simulated_session(
        tmp_path, site="clinic-rp", seed=0, duration_s=45, timeout_s=150,
        extra=("--misalign-deg", "6"),
    )  # fmt: skip
    assert len(recs) == 1, recs
    live = recs[0]
    digest = hashlib.sha256(live.read_bytes()).hexdigest()
    res = cli("reprocess", str(live))
    assert res.returncode == 0, res.stdout + res.stderr
    new = reprocessed_path(live)
    assert new.is_file() and f"-> {new}" in res.stdout
    assert hashlib.sha256(live.read_bytes()).hexdigest() == digest  # never changed
    assert "right_elbow: " in res.stdout and "functional calibration applied" in res.stdout

    z = np.load(truth)
    start = live_calibrated_from_s(live, z)  # the same samples for both
    lf, lp = truth_rmse(live, z, from_true_s=start)
    rf, rp = truth_rmse(new, z, from_true_s=start)
    print(f"live flexion {lf:.3f} pronation {lp:.3f}; reprocessed {rf:.3f} {rp:.3f}")
    assert rf <= lf and rp <= lp, (lf, lp, rf, rp)
    assert rf < 0.3 and rp < 0.6
    # Before the live calibration the live angles used the nominal mounts; reprocessed ones are
    # calibrated from the first sample: the whole session, those first seconds included, is
    # within 0.6° (its flexion beats the live angles' calibrated part; live pronation, corrected
    # from the first curl's rise, is as close: 0.40 against 0.42 here).
    af, ap = truth_rmse(new, z, from_true_s=0.0)
    print(f"reprocessed, the whole session: {af:.3f} {ap:.3f}")
    assert af <= lf and ap < 0.6, (af, ap)

    # Viewer channels: IMU and magnetometer (raw data) copied, segments and joints redrawn.
    def viewer(path) -> dict[str, int]:
        out: dict[str, int] = {}
        for r in open_recording(path).records(topic=lambda t: t.startswith("/viewer/")):
            out[r.topic] = out.get(r.topic, 0) + 1
        return out

    v_live, v_new = viewer(live), viewer(new)
    raw_view = {t: n for t, n in v_live.items() if t.startswith(("/viewer/imu/", "/viewer/mag/"))}
    assert raw_view and all(v_new[t] == n for t, n in raw_view.items()), (v_live, v_new)
    assert v_new["/viewer/joint/right_elbow"] > 0.9 * v_live["/viewer/joint/right_elbow"]

    meta = open_recording(new).metadata[META_REPROCESSED]
    assert meta["source_sha256"] == digest and meta["source"] == live.name
    q = json.loads(meta["calibration_quality"])["right_elbow"]
    assert q["functional"] == "applied" and q["uncertainty_deg"] < 1.0

    # The readers take it like any other recording.
    out = tmp_path / "out"
    res = cli("report", str(new), "--out", str(out))
    assert res.returncode == 0, res.stderr
    html = (out / f"{new.stem}.report.html").read_text(encoding="utf-8")
    assert "Calibration quality, right_elbow" in html and "Reprocessed offline" in html
    res = cli("export", str(new), "--csv", str(out / "angles.csv"))
    assert res.returncode == 0, res.stderr
    rows = (out / "angles.csv").read_text(encoding="utf-8").splitlines()
    assert rows[0].split(",")[1:] == list(COLS) and len(rows) > 2000
    res = cli("validate", str(new), "--reference", str(take), "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    m = re.search(r"^Forearm pronation-supination\s+(\d+\.\d+)\s", res.stdout, flags=re.M)
    assert m, res.stdout
    assert float(m.group(1)) < 1.0
