"""The bed's `heading` setting through `kinestream run` (real processes on loopback): fusion
copies it into its static calibration, kinematics applies the joint-constraint heading live,
the recording keeps both, and `kinestream reprocess` takes the recorded bed's setting. A
simulated right arm with the simulator's magnetic disturbance and 6° mounting error, once with
`heading = "magnetometer"` and once with `"joint"`."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from recording.format import META_REPROCESSED, reprocessed_path
from recording.reader import open_recording
from tests.conftest import cli, free_port, kinestream, stop
from tests.integration.truth_support import live_calibrated_from_s, truth_rmse

pytestmark = pytest.mark.integration


def _record(tmp, heading: str):
    """One session through `kinestream run` with bed-1's `heading`: (recording, truth)."""
    site = "clinic-hd"
    port = free_port(kind=2)  # SOCK_DGRAM
    cfg, truth, data = tmp / "clinic.toml", tmp / "t.npz", tmp / "data"
    res = cli(
        "simulate", "--dry-run", "--units", "1", "--arms", "right", "--port", str(port),
        "--write-config", str(cfg), "--site", site,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    text, n = re.subn(r"^(patient = .*)$", rf'\1\nheading = "{heading}"', cfg.read_text(),
                      count=1, flags=re.M)  # fmt: skip
    assert n == 1, text
    cfg.write_text(text)
    anchor = f"tcp/127.0.0.1:{free_port()}"
    run = kinestream(["run", "--config", str(cfg), "--data", str(data), "--connect", anchor])
    try:
        sim = cli(
            "simulate", "--units", "1", "--arms", "right", "--port", str(port), "--seed", "0",
            "--duration", "45", "--truth", str(truth), "--misalign-deg", "6",
            "--mag-disturbance", timeout=150,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
    finally:
        stop(run, timeout=60)
    recs = sorted(data.glob(f"{site}/bed-1/*.mcap"))
    assert len(recs) == 1, recs
    return recs[0], np.load(truth)


@pytest.mark.timeout(420)
def test_joint_heading_live_through_kinestream_run(tmp_path):
    figures = {}
    for heading in ("magnetometer", "joint"):
        (tmp_path / heading).mkdir()
        live, z = _record(tmp_path / heading, heading)
        rec = open_recording(live)
        static = [c for c in rec.calibrations() if c.ok and c.method == "static"]
        assert static and all(c.heading == heading for c in static)
        assert json.loads(rec.metadata["kinestream.assignment"]["bed"])["heading"] == heading
        start = live_calibrated_from_s(live, z)
        figures[heading] = truth_rmse(live, z, from_true_s=start)
        print(f"live, heading {heading}: flexion, pronation {figures[heading]}")
    (fm, pm), (fj, pj) = figures["magnetometer"], figures["joint"]
    # The joint heading must not cost flexion; it may help it (a heading error between the two
    # segments leaks into flexion). Live runs of one session move by a few hundredths of a degree
    # (the auto-calibration and the heading estimate run on the wall clock), hence the margin.
    assert fj < fm + 0.1 and fj < 0.4, figures
    assert pj < pm - 0.3, figures
    # Reprocessing takes the recorded bed's setting.
    res = cli("reprocess", str(live))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "heading from the joint constraint" in res.stdout
    meta = open_recording(reprocessed_path(live)).metadata[META_REPROCESSED]
    method = json.loads(meta["method"])
    assert method["heading"] == "joint"
    assert method["heading_from_joint_constraint"] == ["right_elbow"]
    rf, rp = truth_rmse(reprocessed_path(live), z, from_true_s=start)
    print(f"reprocessed, heading joint: flexion {rf:.3f} pronation {rp:.3f}")
    assert rp < 0.4
