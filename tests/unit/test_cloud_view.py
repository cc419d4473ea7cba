"""The cloud's view across sites: beds of several sites in one scene, each as `<site>/<bed>`
(bed ids repeat across clinics), from the same bundles and messages a clinic's viewer reads."""

from __future__ import annotations

import numpy as np

from schemas import keys
from schemas.batches import JOINT
from schemas.messages import Analytics, MotionAnalytics
from tests.bundles_support import bundle
from tests.unit.test_viewer import rrd_stats

T0 = 1_600_000_000_000_000_000


def _joint(deg: float, n: int = 20) -> np.ndarray:
    arr = JOINT.empty(n)
    arr["t_ns"] = T0 + np.arange(n, dtype=np.int64) * 20_000_000
    arr["angles"][:] = np.nan
    arr["angles"][:, 0] = np.radians(np.linspace(0.0, deg, n))
    return arr


def test_two_sites_with_the_same_bed_ids_are_two_beds_in_one_view(tmp_path):
    import rerun as rr

    from services.viewer.feed import process
    from services.viewer.scene import Scene

    path = tmp_path / "cloud.rrd"
    rec = rr.RecordingStream("kinestream-cloud-test", send_properties=False)
    rec.set_sinks(rr.FileSink(str(path)))
    scene = Scene(rec, patients={}, single=False)
    items = []
    for site, deg in (("clinic-a", 90.0), ("clinic-b", 60.0)):
        items.append((keys.data(site, "joint", "0"), bundle([(JOINT, "bed-1", "right_elbow",
                                                              _joint(deg))])))  # fmt: skip
        a = Analytics(site=site, bed="bed-1", t_ns=T0, joint="right_elbow", motions=[
            MotionAnalytics(column="right_elbow_flexion_deg", min_deg=0.0, max_deg=deg,
                            peak_velocity_deg_s=100.0, counts={"flexion_90": 2})])  # fmt: skip
        items.append((keys.bed_analytics(site, "bed-1"), a.to_bytes()))
    assert process(scene, items, sites=True) == {"shown": 4, "ignored": 0, "errors": 0}
    assert list(scene.beds) == ["clinic-a/bed-1", "clinic-b/bed-1"]
    assert scene.beds["clinic-b/bed-1"].analytics["right_elbow"].motions[0].max_deg == 60.0
    rec.flush()
    rec.disconnect()
    ents = rrd_stats(path)
    for site in ("clinic-a", "clinic-b"):
        assert ents.get(f"/clinic/{site}/bed-1/angles/right_elbow_flexion_deg", 0) >= 1, ents
        assert ents.get(f"/clinic/{site}/bed-1/analytics", 0) >= 1

    # One site, as in a clinic: beds by their own ids, as before.
    one = Scene(rr.RecordingStream("kinestream-clinic-test", send_properties=False), single=False)
    process(one, items[:2])
    assert list(one.beds) == ["bed-1"]
