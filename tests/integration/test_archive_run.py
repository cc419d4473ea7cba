"""`kinestream run --archive`: the clinic's pipeline starts the archive's sender too; a session
recorded by it reaches a cloud receiver on loopback, and `kinestream status` shows both sides'
health (files waiting, confirmed, last transfer; the cloud's archived files per site)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from runtime.transport import ZenohSettings
from runtime.transport import open_session as open_zenoh
from schemas import keys
from schemas.archive import ArchiveHealth
from schemas.messages import from_bytes
from services.catalogue.db import Catalogue
from tests.conftest import ROOT, free_port, kinestream, stop, wait_for
from tests.integration.pipeline_support import Clinic, Tap
from tests.integration.test_run import children_of

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def test_run_archive_sends_the_recorded_session_and_status_shows_both_sides(tmp_path) -> None:
    fast = {"KINESTREAM_ARCHIVE_SCAN_EVERY_S": "0.5", "KINESTREAM_RECORDER_IDLE_TIMEOUT_S": "3"}
    clinic = Clinic(tmp_path, site="arch-run", units=1, env=fast)
    anchor = f"tcp/127.0.0.1:{free_port()}"
    archive = tmp_path / "archive"
    host = open_zenoh(ZenohSettings(listen=[anchor], connect=[]))
    watch = open_zenoh(ZenohSettings(connect=[anchor]))
    cloud = sim = None
    try:
        health = Tap(watch, keys.health_any(clinic.site))
        run = clinic.start(anchor, "--archive", "--no-console")
        clinic.wait_ready(health)
        assert wait_for(lambda: "archive" in health.services(), timeout=30)
        names = sorted(
            c.split("services.cli ")[1].split()[0] for c in children_of(run.pid).values()
        )
        assert names == ["archive", "fusion", "ingest", "kinematics", "recorder"]
        sim = subprocess.run(
            [sys.executable, "-m", "services.cli", *clinic.sim_args("--duration", "10")],
            cwd=ROOT, capture_output=True, timeout=120,
        )  # fmt: skip
        assert sim.returncode == 0

        def reports() -> list[ArchiveHealth]:
            mine = keys.health(clinic.site, "archive", "0")
            return [from_bytes(ArchiveHealth, p) for k, p in health.snapshot() if k == mine]

        # The session closes when its data stops (idle timeout); with no cloud yet it waits.
        def waiting() -> bool:
            files = clinic.recordings()
            r = reports()[-1]
            return len(files) == 1 and (r.pending_files, r.pending_bytes) == (
                1, files[0].stat().st_size,
            )  # fmt: skip

        assert wait_for(waiting, timeout=90), reports()[-1]
        cloud = kinestream(["cloud", "--archive", str(archive), "--connect", anchor,
                            "--poll-every", "0.5", "--site", clinic.site])  # fmt: skip
        assert wait_for(lambda: list(clinic.data.rglob("*.mcap.archived")), timeout=90), stop(cloud)
        st = subprocess.run(
            [sys.executable, "-m", "services.cli", "status", "--site", clinic.site,
             "--site", "cloud", "--connect", anchor, "--wait", "2.5"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        last = reports()[-1]
    finally:
        if cloud is not None:
            stop(cloud, timeout=60)
        if clinic.run is not None:
            stop(clinic.run, timeout=90)
        watch.close()
        host.close()
    assert st.returncode == 0, st.stdout + st.stderr
    lines = [ln.split() for ln in st.stdout.splitlines() if ln.startswith("  ")]
    assert [ln[0] for ln in lines] == [
        "ingest", "fusion", "kinematics", "recorder", "archive", "cloud", clinic.site,
    ], st.stdout  # fmt: skip
    assert "0 files waiting for the cloud (0.0 MB), 1 confirmed, last transfer" in st.stdout
    assert " 1 archived, 0 repeated" in st.stdout and "1 catalogued, 1 sites" in st.stdout
    [side] = list(clinic.data.rglob("*.mcap.archived"))
    f = side.with_name(side.name.removesuffix(".archived"))
    assert (last.pending_files, last.confirmed, last.served_bytes) == (0, 1, f.stat().st_size)
    receipt = json.loads(side.read_text())
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        [s] = cat.query(with_motions=True)
    assert (s.row.site, s.row.session_id, s.id) == (clinic.site, f.stem, receipt["catalogue_id"])
    assert (archive / s.archive_path).read_bytes() == f.read_bytes()
    assert s.row.duration_s > 5 and s.row.samples > 0


@pytest.mark.timeout(420)
def test_demo_cloud_archives_and_catalogues_both_patients_sessions(tmp_path) -> None:
    """`kinestream demo --cloud`: the whole chain on loopback, no database server: the clinic's
    sender under `run`, `kinestream cloud`, its SQLite catalogue, and the listing at the end."""
    out = tmp_path / "demo"
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--cloud", "--out", str(out),
         "--duration", "20"],
        cwd=ROOT, capture_output=True, text=True, timeout=400,
    )  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "2 session(s) archived, confirmed to the clinic" in res.stdout, res.stdout[-3000:]
    files = sorted((out / "data").rglob("*.mcap"))
    assert [f.parent.name for f in files] == ["bed-1", "bed-2"]
    with Catalogue(f"sqlite:///{out / 'cloud' / 'catalogue.sqlite'}") as cat:
        stored = {s.row.session_id: s for s in cat.query(with_motions=True)}
    assert sorted(stored) == sorted(f.stem for f in files)
    for f in files:
        s = stored[f.stem]
        assert (out / "cloud" / s.archive_path).read_bytes() == f.read_bytes()
        assert s.row.patient in ("p-001", "p-002") and s.row.motions
        assert s.row.session_id in res.stdout  # the `kinestream sessions` table at the end
