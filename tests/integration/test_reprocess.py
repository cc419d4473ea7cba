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
from schemas.batches import ORIENTATION
from tests.conftest import cli, free_port, kinestream, stop

pytestmark = pytest.mark.integration
UNIT = "imocap-sim00"
COLS = ("right_elbow_flexion_deg", "right_forearm_pronation_deg")


def truth_rmse(path, z, *, from_true_s: float) -> tuple[float, float]:
    """RMSE (deg) of flexion and pronation against the truth, over the joint samples after
    `from_true_s` (true session seconds): each recorded sample's session time goes back to the
    unit clock through the file's own orientation batches (t_ns -> t_us), then to true time."""
    rec = open_recording(path)
    o = np.concatenate(list(rec.batch_arrays(ORIENTATION).values()))
    order = np.argsort(o["t_ns"], kind="stable")
    t_ns, angles = rec.joint_angles()
    us = np.interp(t_ns, o["t_ns"][order], o["t_us"][order].astype(np.float64))
    ts = np.interp(us, z[f"{UNIT}/t_us"].astype(np.float64), z[f"{UNIT}/t_s"])
    keep = ts > from_true_s
    out = []
    for col in COLS:
        err = angles[col][keep] - np.interp(ts[keep], z[f"{UNIT}/t_s"], z[f"{UNIT}/{col}"])
        out.append(float(np.sqrt(np.nanmean(err**2))))
    return out[0], out[1]


def live_calibrated_from_s(path, z) -> float:
    """True session time (s) from which the live recording's angles are calibrated."""
    rec = open_recording(path)
    cal = min(c.t_ns for c in rec.calibrations() if c.ok and c.method == "static")
    o = np.concatenate(list(rec.batch_arrays(ORIENTATION).values()))
    order = np.argsort(o["t_ns"], kind="stable")
    us = np.interp(cal, o["t_ns"][order], o["t_us"][order].astype(np.float64))
    return float(np.interp(us, z[f"{UNIT}/t_us"].astype(np.float64), z[f"{UNIT}/t_s"]))


@pytest.mark.timeout(240)
def test_reprocess_a_recorded_session_is_at_least_as_accurate_as_live(tmp_path):
    port = free_port(kind=2)  # SOCK_DGRAM
    cfg, truth, take, data = (tmp_path / n for n in ("clinic.toml", "t.npz", "m.csv", "data"))
    res = cli(
        "simulate", "--dry-run", "--units", "1", "--arms", "right", "--port", str(port),
        "--write-config", str(cfg), "--site", "clinic-rp",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    anchor = f"tcp/127.0.0.1:{free_port()}"  # never the default 7447 of a real clinic
    run = kinestream(["run", "--config", str(cfg), "--data", str(data), "--connect", anchor])
    try:
        sim = cli(
            "simulate", "--units", "1", "--arms", "right", "--port", str(port), "--seed", "0",
            "--misalign-deg", "6", "--duration", "45", "--truth", str(truth),
            "--motive", str(take),
            timeout=150,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
    finally:
        stop(run, timeout=60)
    recs = sorted(p for p in data.glob("clinic-rp/bed-1/*.mcap"))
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
    # calibrated from the first sample: the whole session, those first seconds included, still
    # beats the live angles' calibrated part.
    af, ap = truth_rmse(new, z, from_true_s=0.0)
    print(f"reprocessed, the whole session: {af:.3f} {ap:.3f}")
    assert af <= lf and ap <= lp, (af, ap)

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
