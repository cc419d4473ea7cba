"""Live view: stick-figure geometry from segment orientations, and a valid .rrd recording."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.messages import Analytics, CalibrationQuality, MotionAnalytics
from schemas.quat import from_rotation, to_rotation
from services.simulator.core import SimSession, simulate_session
from services.viewer.core import SEGMENT_LENGTH_M, BedPose, bed_origin, body_turn, heading_from
from tests.conftest import rerun_cli

T0 = 1_600_000_000_000_000_000  # 2020-09-13: far from the wall clock of any test run
T0_DATE = "2020-09-13"
L_UP, L_FORE = SEGMENT_LENGTH_M["upper_arm"], SEGMENT_LENGTH_M["forearm"]


@pytest.fixture(scope="module")
def sims() -> dict[str, SimSession]:
    return {
        "bed-1": simulate_session(arm="right", seed=31, duration_s=20.0),
        "bed-2": simulate_session(arm="left", seed=32, duration_s=20.0),
    }


def _t_ns(s: SimSession) -> np.ndarray:
    return T0 + np.round(s.t_s * 1e9).astype(np.int64)


def _pose(s: SimSession) -> np.ndarray:
    bp = BedPose(origin=np.zeros(3))
    up, fore = s.segments
    bp.update(up, _t_ns(s), s.segment_quat[up])
    return bp.update(fore, _t_ns(s), s.segment_quat[fore]).chains[f"{s.arm}_arm"]


@pytest.mark.parametrize("arm", ["right", "left"])
def test_arm_geometry_follows_the_segments(sims, arm):
    s = sims["bed-1"] if arm == "right" else sims["bed-2"]
    pts = _pose(s)  # (N, 3, 3): shoulder, elbow, wrist
    assert pts.shape == (s.n, 3, 3)
    upper, fore = pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 1]
    np.testing.assert_allclose(np.linalg.norm(upper, axis=1), L_UP, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(fore, axis=1), L_FORE, atol=1e-9)
    # Calibration pose: the arm hangs straight down from its shoulder.
    np.testing.assert_allclose(upper[0] / L_UP, [0, 0, -1], atol=0.02)
    np.testing.assert_allclose(fore[0] / L_FORE, [0, 0, -1], atol=0.02)
    # Patient faces the camera (-Y): the right shoulder is on the display's -X side.
    assert np.sign(pts[0, 0, 0]) == (-1 if arm == "right" else 1)
    # The elbow angle between the segments is the flexion (no carrying angle simulated).
    cos = np.sum(upper * fore, axis=1) / (L_UP * L_FORE)
    elbow = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    flex = s.angles[f"{arm}_elbow_flexion_deg"]
    assert np.abs(elbow - np.abs(flex)).max() < 1.0
    # At the top of a flexion the forearm points forward, towards the camera (-Y).
    k = int(np.argmax(flex))
    assert flex[k] > 80 and fore[k, 1] < -0.7 * L_FORE * np.sin(np.radians(min(flex[k], 90)))


def test_display_does_not_depend_on_the_compass_heading(sims):
    s = sims["bed-1"]
    turn = Rotation.from_euler("z", 123.0, degrees=True)  # same motion, patient facing elsewhere
    turned = {k: from_rotation(turn * to_rotation(q)) for k, q in
              s.segment_quat.items()}  # fmt: skip
    a = _pose(s)
    s2 = SimSession(**{**s.__dict__, "segment_quat": turned})
    b = _pose(s2)
    np.testing.assert_allclose(a, b, atol=1e-9)
    h1 = heading_from(s.segment_quat[s.segments[0]][0])
    h2 = heading_from(turned[s.segments[0]][0])
    assert np.degrees((h2 - h1) % (2 * np.pi)) == pytest.approx(123.0, abs=1e-6)


def test_segments_are_held_until_the_next_sample():
    bp = BedPose(origin=bed_origin(2))
    assert bed_origin(2)[0] == pytest.approx(2.4)
    r_eb = body_turn(0.3)  # calibration pose of a patient facing 0.3 rad north of east
    q_down = from_rotation(r_eb)[None]
    bp.update("right_upper_arm", np.array([100]), q_down)
    # Forearm flexed 90° about the mediolateral axis, at later times: the upper arm is held.
    q_flex = from_rotation(r_eb * Rotation.from_euler("Z", 90, degrees=True))[None]
    pose = bp.update("right_forearm", np.array([200, 300]), np.repeat(q_flex, 2, axis=0))
    pts = pose.chains["right_arm"]
    assert pts.shape == (2, 3, 3)
    np.testing.assert_allclose(pts[:, 1] - pts[:, 0], [[0, 0, -L_UP]] * 2, atol=1e-12)
    np.testing.assert_allclose(pts[:, 2] - pts[:, 1], [[0, -L_FORE, 0]] * 2, atol=1e-12)
    np.testing.assert_allclose(pose.origin, pts[:, 1])  # the forearm frame sits at the elbow
    # No left-side segments: no left chain.
    assert set(pose.chains) == {"right_arm"}


def _entities(stats: str) -> dict[str, int]:
    """`rerun rrd stats` "Num chunks per entity" section -> entity -> chunks."""
    sect = stats.split("Num chunks per entity", 1)[1].split("\n\n", 1)[0]
    return {m[0]: int(m[1]) for m in re.findall(r"^(/\S+): (\d+)$", sect, flags=re.M)}


def rrd_stats(path: Path) -> dict[str, int]:
    """Run the rerun CLI on an .rrd file; asserts it is valid; returns entity -> chunks."""
    rerun = rerun_cli()
    assert rerun, "the rerun CLI is installed with rerun-sdk"
    for cmd in (["rrd", "verify"], ["rrd", "stats"]):
        out = subprocess.run(
            [rerun, *cmd, str(path)], capture_output=True, text=True, timeout=60, check=False
        )
        assert out.returncode == 0, out.stderr[-2000:]
    return _entities(out.stdout)


def test_scene_writes_a_valid_rrd_on_the_session_clock(sims, tmp_path):
    import rerun as rr

    from schemas.batches import JOINT
    from services.viewer.scene import Scene, analytics_markdown

    path = tmp_path / "clinic.rrd"
    rec = rr.RecordingStream("kinestream-test", send_properties=False)
    rec.set_sinks(rr.FileSink(str(path)))
    scene = Scene(rec, patients={"bed-1": "p-001", "bed-2": "p-002"}, single=False)
    for bed, s in sims.items():
        t = _t_ns(s)
        for k in range(0, s.n, 60):
            for seg in s.segments:
                scene.on_segment(bed, seg, t[k : k + 60], s.segment_quat[seg][k : k + 60])
            ang = JOINT.empty(len(t[k : k + 60]))["angles"]
            ang[:] = np.nan
            for i, c in enumerate(s.angles.values()):
                ang[:, i] = np.radians(c[k : k + 60])
            scene.on_joint(bed, f"{s.arm}_elbow", t[k : k + 60], ang)
        col = f"{s.arm}_elbow_flexion_deg"
        a = Analytics(
            site="s",
            bed=bed,
            t_ns=int(t[-1]),
            joint=f"{s.arm}_elbow",
            motions=[
                MotionAnalytics(
                    column=col, min_deg=1.0, max_deg=93.0, peak_velocity_deg_s=150.0,
                    counts={"flexion_90": 3},
                )
            ],
            calibration_quality=POOR.model_copy(update={"joint": f"{s.arm}_elbow"}),
        )  # fmt: skip
        scene.on_analytics(bed, a)
        scene.on_analytics(bed, a.model_copy(update={"t_ns": int(t[-1]) + 10**9}))
        md = analytics_markdown(bed, "p-001", {a.joint: a})
        assert "92°" in md and "Elbow flexion to 90°: 3" in md
        assert md.endswith(f"**Calibration quality, {s.arm} elbow: poor**, ±3.46° — recalibrate")
    rec.flush()
    rec.disconnect()
    ents = rrd_stats(path)
    for bed, s in sims.items():
        side = s.arm
        for e in (
            f"/clinic/{bed}/limbs/{side}_arm",
            f"/clinic/{bed}/segments/{side}_upper_arm",
            f"/clinic/{bed}/segments/{side}_forearm",
            f"/clinic/{bed}/angles/{side}_elbow_flexion_deg",
            f"/clinic/{bed}/angles/{side}_forearm_pronation_deg",
            f"/clinic/{bed}/analytics",
            f"/clinic/{bed}/calibration_quality/{side}_elbow",
            f"/clinic/{bed}/events",
            f"/clinic/{bed}/torso",
            f"/clinic/{bed}/label",
        ):
            assert ents.get(e, 0) >= 1, (e, sorted(ents))
    assert not any("/right_" in e for e in ents if e.startswith("/clinic/bed-2/limbs"))
    # Data times are the session clock (2020 here), not the wall clock.
    rerun = rerun_cli()
    dump = subprocess.run(
        [rerun, "rrd", "print", "-vvv", str(path)], capture_output=True, text=True, timeout=60
    ).stdout
    chunks = [b for b in dump.split("Chunk(") if "angles/right_elbow_flexion_deg -" in b]
    timed = [b for b in chunks if "Scalars:scalars" in b]
    assert len(timed) >= 5
    assert all(T0_DATE in b and "session_time" in b for b in timed)
    # The ± figure per joint: a scalar series on the analytics' session time, 3.46° twice.
    quality = [
        b for b in dump.split("Chunk(")
        if "calibration_quality/right_elbow -" in b and "Scalars:scalars" in b
    ]  # fmt: skip
    assert quality and all(T0_DATE in b and "session_time" in b for b in quality)
    assert sum(b.count("3.46") for b in quality) == 2, quality
    # The grade logged once (not at every analytics tick), as a warning for a poor one.
    events = [b for b in dump.split("Chunk(") if "/clinic/bed-1/events -" in b]
    assert sum(b.count("calibration quality right elbow: poor") for b in events) == 1, events


POOR = CalibrationQuality(
    joint="right_elbow", grade="poor", uncertainty_deg=3.46, stillness_deg=3.2,
    stillness_margin=0.9, gravity_deg=1.3, calibration_t_ns=T0,
)  # fmt: skip


def test_calibration_quality_log_line_and_level():
    from services.viewer.scene import quality_text

    text, level = quality_text("right_elbow", POOR)
    assert level == "WARN"
    assert text == (
        "calibration quality right elbow: poor, ±3.46° (stillness 3.20°, gravity 1.30°, "
        "long axes not checked): recalibrate before recording"
    )
    good = POOR.model_copy(
        update={"grade": "good", "uncertainty_deg": 0.42, "stillness_deg": 0.3,
                "gravity_deg": 0.2, "functional_deg": 0.19, "functional": "applied"}
    )  # fmt: skip
    assert quality_text("right_elbow", good) == (
        "calibration quality right elbow: good, ±0.42° (stillness 0.30°, gravity 0.20°, "
        "long axes 0.19°)",
        "INFO",
    )


def test_every_rerun_the_viewer_starts_has_analytics_off():
    from services.viewer.app import rerun_environment

    env = rerun_environment({"PATH": "/bin", "FORCE_RERUN_ANALYTICS": "1"})
    assert env == {"PATH": "/bin", "CI": "1"}  # rerun 0.41: no analytics where CI is set
    assert rerun_environment({"CI": "true"}) == {"CI": "true"}
