"""`kinestream view --save`: a real viewer process fed by a Zenoh publication on loopback."""

from __future__ import annotations

import shutil
import subprocess
import urllib.request

import numpy as np
import pytest
import zenoh

from schemas import keys
from schemas.batches import JOINT, SEGMENT
from schemas.messages import Analytics, MotionAnalytics
from services.simulator.core import simulate_session
from tests.bundles_support import bundle
from tests.conftest import free_port, kinestream, service_env, stop, wait_for
from tests.unit.test_viewer import rrd_stats

# A burst of puts on a busy machine: wait for room rather than drop (the counts are exact).
BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK}

pytestmark = pytest.mark.integration
SITE = "clinic-v"
T0 = 1_600_000_000_000_000_000


@pytest.mark.parametrize("only", [None, "bed-1"])
def test_view_save_records_every_bed(anchor, zsession, tmp_path, only):
    rrd = tmp_path / "live.rrd"
    args = ["view", "--site", SITE, "--save", str(rrd), "--duration", "45"]
    proc = kinestream([*args, *(["--bed", only] if only else [])], env=service_env(anchor))
    try:
        beds = {
            "bed-1": simulate_session(arm="right", seed=41, duration_s=8.0),
            "bed-2": simulate_session(arm="left", seed=42, duration_s=8.0),
        }
        # As the services publish them: one segment bundle per fusion pass, one joint bundle
        # per kinematics pass, each with every bed's streams; JSON per bed.
        pubs = {
            "segment": zsession.declare_publisher(keys.data(SITE, "segment", "0"), **BLOCK),
            "joint": zsession.declare_publisher(keys.data(SITE, "joint", "0"), **BLOCK),
        }
        for bed in beds:
            pubs[(bed, "analytics")] = zsession.declare_publisher(
                keys.bed_analytics(SITE, bed), **BLOCK
            )
        # The viewer's subscribers are up once every publisher sees them.
        watched = [p for k, p in pubs.items() if only is None or isinstance(k, str) or k[0] == only]
        assert wait_for(lambda: all(p.matching_status.matching for p in watched), 30)
        sent = 0
        n = min(s.n for s in beds.values())
        times = {bed: T0 + np.round(s.t_s * 1e9).astype(np.int64) for bed, s in beds.items()}
        for k in range(0, n, 30):
            sl = slice(k, k + 30)
            segs, joints = [], []
            for bed, s in beds.items():
                t = times[bed]
                for seg in s.segments:
                    arr = SEGMENT.empty(len(t[sl]))
                    arr["t_ns"], arr["quat"] = t[sl], s.segment_quat[seg][sl]
                    segs.append((SEGMENT, bed, seg, arr))
                arr = JOINT.empty(len(t[sl]))
                arr["t_ns"] = t[sl]
                arr["angles"][:] = np.nan
                for i, v in enumerate(s.angles.values()):
                    arr["angles"][:, i] = np.radians(v[sl])
                joints.append((JOINT, bed, f"{s.arm}_elbow", arr))
            pubs["segment"].put(bundle(segs))
            pubs["joint"].put(bundle(joints))
            sent += 2
        for bed, s in beds.items():
            col = f"{s.arm}_elbow_flexion_deg"
            a = Analytics(
                site=SITE,
                bed=bed,
                t_ns=int(times[bed][-1]),
                joint=f"{s.arm}_elbow",
                motions=[
                    MotionAnalytics(
                        column=col,
                        min_deg=float(s.angles[col].min()),
                        max_deg=float(s.angles[col].max()),
                        peak_velocity_deg_s=120.0,
                        counts={"flexion_90": 1},
                    )
                ],
            )
            pubs[(bed, "analytics")].put(a.to_bytes())
            sent += only is None or bed == only  # another bed's JSON is not even subscribed
        # Reliable loopback delivery: wait until the viewer has had time to drain, then stop.
        wait_for(lambda: proc.poll() is not None, 2.0)
    finally:
        out = stop(proc, timeout=30)
    assert proc.returncode == 0, out
    assert f"view: {sent} samples shown ({sent} received, 0 undecodable)" in out, out
    assert ("beds: bed-1, bed-2" if only is None else "beds: bed-1\n") in out, out
    ents = rrd_stats(rrd)
    for bed, side in (("bed-1", "right"), ("bed-2", "left")):
        if only is not None and bed != only:  # nothing of another bed, though bundled with it
            assert not [e for e in ents if e.startswith(f"/clinic/{bed}/")], sorted(ents)
            continue
        assert ents.get(f"/clinic/{bed}/limbs/{side}_arm", 0) >= 1, sorted(ents)
        assert ents.get(f"/clinic/{bed}/angles/{side}_elbow_flexion_deg", 0) >= 1
        assert ents.get(f"/clinic/{bed}/analytics", 0) >= 1


def _listeners(port: int) -> list[str]:
    """Local addresses with a TCP socket listening on `port` (from `ss`)."""
    out = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, timeout=10).stdout
    return [
        f.rsplit(":", 1)[0]
        for line in out.splitlines()
        for f in line.split()[3:4]
        if f.rsplit(":", 1)[-1] == str(port)
    ]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("bind", [None, "0.0.0.0"])
def test_view_web_serves_on_loopback_unless_told_and_sends_no_analytics(anchor, tmp_path, bind):
    if shutil.which("ss") is None:
        pytest.skip("ss (iproute2) is needed to see where the viewer listens")
    web, grpc = free_port(), free_port()
    home = tmp_path / "home"
    env = service_env(anchor, HOME=str(home), FORCE_RERUN_ANALYTICS="1")
    env["XDG_CONFIG_HOME"], env["XDG_DATA_HOME"] = str(home / ".config"), str(home / ".local")
    env.pop("CI", None)  # rerun's analytics would be on: it is the viewer that turns them off
    args = ["view", "--site", SITE, "--web", "--web-port", str(web), "--grpc-port", str(grpc)]
    proc = kinestream([*args, *(["--bind", bind] if bind else []), "--duration", "60"], env=env)
    try:

        def page() -> bool:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as r:
                    return r.status == 200
            except OSError:
                return False

        assert wait_for(page, timeout=60, interval=0.25)
        assert wait_for(lambda: _listeners(grpc), timeout=30)
        want = {"127.0.0.1"} if bind is None else {"0.0.0.0"}
        assert set(_listeners(web)) == want and set(_listeners(grpc)) == want
    finally:
        out = stop(proc, timeout=40)
    assert proc.returncode == 0, out
    assert "Welcome to Rerun" not in out
    # rerun keeps an analytics id and pending events under the user's directories when its
    # analytics are on; with them off it writes nothing there.
    assert [p for p in home.rglob("*") if "rerun" in p.parts] == []
    assert wait_for(lambda: not _listeners(web), timeout=10)  # its rerun process stopped too
