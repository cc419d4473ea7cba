"""The session catalogue: rows read from real recordings, one schema and migrations on SQLite
and on a real PostgreSQL server, exactly-once adds, filters, listings and the progress plot."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import hashlib
import io
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from benchmarks.cloud import write_session
from schemas.messages import Analytics, Calibration, MotionAnalytics, Repetition, SessionSummary
from services.catalogue import progress
from services.catalogue.db import SCHEMA_REVISION, Catalogue, metadata
from services.catalogue.query import parse_time_ns, render
from services.catalogue.read import read_row
from services.catalogue.rows import CatalogueError, session_row
from tests.conftest import cli, free_port

DAY = 86_400 * 10**9
T0 = parse_time_ns("2026-12-01T08:00")


# --- rows (pure) -------------------------------------------------------------------------------
def _analytics(t_ns: int, max_deg: float, reps: int) -> Analytics:
    return Analytics(
        site="clinic-a",
        bed="bed-1",
        t_ns=t_ns,
        joint="right_elbow",
        motions=[
            MotionAnalytics(
                column="right_elbow_flexion_deg",
                min_deg=5.0,
                max_deg=max_deg,
                peak_velocity_deg_s=120.0,
                repetitions=[
                    Repetition(
                        index=i,
                        exercise="flexion_max",
                        t_start_ns=t_ns,
                        t_end_ns=t_ns + 1,
                        min_deg=5.0,
                        max_deg=max_deg,
                        peak_velocity_deg_s=100.0,
                    )
                    for i in range(reps)
                ],
            )
        ],
    )


META = {
    "kinestream.session": {
        "site": "clinic-a",
        "bed": "bed-1",
        "patient": "p-007",
        "session_id": "20261201T080000Z-abcdef",
        "start_ns": str(T0),
        "software_version": "0.1.0",
    },
    "kinestream.session_end": {
        "end_ns": str(T0 + 90 * 10**9),
        "reason": "stop",
        "summary_source": "kinematics",
        "samples": json.dumps(
            {
                "kinestream/clinic-a/unit/u1/0/imu": 900,
                "kinestream/clinic-a/unit/u1/1/imu": 890,
                "kinestream/clinic-a/bed/bed-1/joint/right_elbow": 800,
            }
        ),
        "dropped": "0",
    },
}


def test_row_from_messages_without_summary_takes_the_last_analytics_per_joint():
    cal_refused = Calibration(site="clinic-a", bed="bed-1", t_ns=T0, ok=False, reason="moving")
    row = session_row(
        metadata=META,
        summary=None,
        analytics=[_analytics(T0 + 2, 140.0, 4), _analytics(T0 + 1, 100.0, 2)],
        calibrations=[cal_refused],
        sha256="ab" * 32,
        file_size=1234,
    )
    assert row.key == ("clinic-a", "bed-1", "20261201T080000Z-abcdef", "ab" * 32)
    assert row.patient == "p-007"
    assert row.duration_s == pytest.approx(90.0)
    assert row.protocol == "flexion_max"
    assert (row.calibration_method, row.calibration_ok) == ("static", False)
    assert row.calibration_correction_deg is None  # a refused calibration has no sensors
    [m] = row.motions
    assert (m.min_deg, m.max_deg, m.rom_deg, m.repetitions) == (5.0, 140.0, 135.0, 4)
    assert m.counts == {"flexion_max": 4}
    assert row.samples == 900 + 890 + 800
    assert (row.lost, row.loss_ratio) == (0, 0.0)


def test_row_keeps_the_recorders_session_end_loss_figures():
    end = dict(META["kinestream.session_end"])
    end["loss"] = json.dumps(
        {"lost_records/u1/0": 7, "queue_dropped/fusion-0": 3, "host_dropped_datagrams/ingest-0": 2}
    )
    row = session_row(
        metadata={**META, "kinestream.session_end": end},
        summary=None,
        analytics=[],
        calibrations=[],
        sha256="ef" * 32,
        file_size=1,
    )
    assert row.loss_detail == {
        "lost_records/u1/0": 7, "queue_dropped/fusion-0": 3, "host_dropped_datagrams/ingest-0": 2
    }  # fmt: skip
    assert row.lost == 7  # the sensors' own gaps; the services' drops stay in the detail
    assert row.loss_ratio == pytest.approx(7 / (7 + 900 + 890))


def test_row_prefers_the_summary_and_counts_its_loss():
    summary = SessionSummary(
        site="clinic-a",
        bed="bed-1",
        patient="p-007",
        session_id="20261201T080000Z-abcdef",
        t_start_ns=T0,
        t_end_ns=T0 + 90 * 10**9,
        samples={},
        loss={"u1/0": 10, "u1/1": 0},
        analytics=[_analytics(T0, 120.0, 3)],
    )
    row = session_row(
        metadata=META,
        summary=summary,
        analytics=[_analytics(T0 + 5, 150.0, 9)],
        calibrations=[],
        sha256="cd" * 32,
        file_size=1,
    )
    assert [m.max_deg for m in row.motions] == [120.0]
    assert row.lost == 10
    assert row.loss_ratio == pytest.approx(10 / (10 + 900 + 890))
    assert row.calibration_method is None


def test_a_file_without_session_metadata_is_refused():
    with pytest.raises(CatalogueError, match=r"kinestream\.session"):
        session_row(
            metadata={}, summary=None, analytics=[], calibrations=[], sha256="", file_size=0
        )


def test_read_row_of_a_real_recording(tmp_path):
    path = write_session(
        tmp_path, site="clinic-a", bed="bed-2", patient="p-042", start_ns=T0, rom_deg=75.0,
        reps=4, lost=6, seed=7,
    )  # fmt: skip
    row = read_row(path)
    assert row.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert row.file_size == path.stat().st_size
    assert (row.site, row.bed, row.patient, row.session_id) == (
        "clinic-a", "bed-2", "p-042", path.stem,
    )  # fmt: skip
    assert row.start_ns == T0
    assert row.duration_s == pytest.approx(4.0, abs=0.05)
    assert row.protocol == "flexion_90"
    assert (row.calibration_method, row.calibration_ok) == ("static", True)
    assert row.calibration_correction_deg == pytest.approx(3.5)
    flex = next(m for m in row.motions if m.column == "right_elbow_flexion_deg")
    assert (flex.rom_deg, flex.repetitions) == (75.0, 4)
    assert row.lost == 12  # 6 on each of the bed's two sensors
    assert row.loss_detail == {"lost_records/u-bed-2/0": 6, "lost_records/u-bed-2/1": 6}
    assert row.loss_ratio == pytest.approx(12 / (12 + 400))  # 2 sensors x 200 raw samples
    assert (row.end_reason, row.summary_source) == ("stop", "recorder")


def test_read_row_refuses_a_torn_recording(tmp_path):
    path = write_session(
        tmp_path, site="clinic-a", bed="bed-1", patient="p-1", start_ns=T0, torn=True
    )
    with pytest.raises(CatalogueError, match="torn"):
        read_row(path)


# --- the database: SQLite and a real PostgreSQL ------------------------------------------------
def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


@contextlib.contextmanager
def postgres_server():
    """A throw-away PostgreSQL server on a free loopback port; yields its URL."""
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries not installed (Debian package postgresql)")
    as_user: list[str] = []
    if os.geteuid() == 0:  # initdb refuses root
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser: cannot start PostgreSQL")
        as_user = ["runuser", "-u", "postgres", "--"]
    d = Path(tempfile.mkdtemp(prefix="kinestream-pg-"))
    port = free_port()
    try:
        if as_user:
            shutil.chown(d, "postgres")
        run = lambda *a: subprocess.run(  # noqa: E731
            [*as_user, *a], check=True, capture_output=True, text=True, timeout=120
        )
        run(str(bindir / "initdb"), "-D", str(d / "db"), "-A", "trust", "-U", "kin")
        run(
            str(bindir / "pg_ctl"), "-D", str(d / "db"), "-l", str(d / "log"), "-w", "-t", "60",
            "-o", f"-h 127.0.0.1 -p {port} -k {d}", "start",
        )  # fmt: skip
        try:
            yield f"postgresql://kin@127.0.0.1:{port}/postgres"
        finally:
            run(str(bindir / "pg_ctl"), "-D", str(d / "db"), "-m", "fast", "-w", "stop")
    finally:
        shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def pg_url():
    with postgres_server() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def catalogue(request, tmp_path):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    else:
        url = request.getfixturevalue("pg_url")
    cat = Catalogue(url)
    try:
        yield cat
    finally:
        if request.param == "postgresql":  # one server for the module: start each test empty
            with cat.engine.begin() as conn:
                for t in reversed(metadata.sorted_tables):
                    conn.execute(t.delete())
        cat.close()


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Six real recordings: patient p-1 at two sites over three days, p-2 at one."""
    d = tmp_path_factory.mktemp("data")
    plan = [
        ("clinic-a", "bed-1", "p-1", 0, 60.0),
        ("clinic-a", "bed-2", "p-2", 0, 80.0),
        ("clinic-b", "bed-1", "p-1", 1, 75.0),
        ("clinic-a", "bed-1", "p-1", 2, 90.0),
        ("clinic-b", "bed-3", "p-2", 2, 85.0),
        ("clinic-b", "bed-1", "p-1", 3, 100.0),
    ]
    return [
        read_row(
            write_session(
                d, site=site, bed=bed, patient=pat, start_ns=T0 + day * DAY, rom_deg=rom,
                seed=i,
            )
        )
        for i, (site, bed, pat, day, rom) in enumerate(plan)
    ]  # fmt: skip


def test_the_migrated_schema_is_the_declared_one(catalogue):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext
    from alembic.script import ScriptDirectory

    from services.catalogue.db import MIGRATIONS

    with catalogue.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), metadata)
        rev = MigrationContext.configure(conn).get_current_revision()
    assert diff == []
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    assert rev == SCHEMA_REVISION == ScriptDirectory.from_config(cfg).get_current_head()


def test_a_catalogue_of_the_first_schema_is_migrated_with_its_rows(tmp_path):
    """0001 -> head keeps every row (SQLite here; PostgreSQL runs the same scripts in the tests
    that open a fresh catalogue there)."""
    import sqlalchemy as sa

    from services.catalogue.db import _engine, migrate

    url = f"sqlite:///{tmp_path / 'old.sqlite'}"
    eng = _engine(url)
    migrate(eng, revision="0001")
    with eng.begin() as conn:
        conn.execute(sa.text(
            "INSERT INTO sessions (site, bed, session_id, sha256, patient, start_ns, end_ns,"
            " duration_s, protocol, samples, lost, loss_ratio, dropped, file_size, end_reason,"
            " summary_source, software_version, archive_path, archived_ns) VALUES ('clinic-a',"
            " 'bed-1', 's1', :sha, 'p-1', 1, 2, 1.0, '', 10, 0, 0.0, 0, 5, 'stop', 'recorder',"
            " '0.1.0', 'clinic-a/bed-1/s1.mcap', 3)"
        ), {"sha": "a" * 64})  # fmt: skip
    eng.dispose()
    with Catalogue(url) as cat:  # opening migrates to the newest revision
        [s] = cat.query()
    assert (s.row.session_id, s.row.loss_detail, s.archive_path) == (
        "s1", {}, "clinic-a/bed-1/s1.mcap",
    )  # fmt: skip


def test_add_is_exactly_once_and_round_trips(catalogue, recordings):
    row = recordings[0]
    sid, added = catalogue.add(row, archive_path="clinic-a/bed-1/x.mcap", archived_ns=T0 + 5)
    assert added
    again, added2 = catalogue.add(row, archive_path="elsewhere", archived_ns=T0 + 9)
    assert (again, added2) == (sid, False)
    assert catalogue.count() == 1
    [stored] = catalogue.query(with_motions=True)
    assert stored.row == row  # every field and every motion, through the database
    assert (stored.archive_path, stored.archived_ns) == ("clinic-a/bed-1/x.mcap", T0 + 5)
    # the same session with other bytes is another archived file, not a duplicate
    other = dataclasses.replace(row, sha256="0" * 64)
    assert catalogue.add(other, archive_path="y", archived_ns=T0)[1]
    assert catalogue.count() == 2
    assert catalogue.has(row.key) and catalogue.has(other.key)


def test_filters(catalogue, recordings):
    for i, r in enumerate(recordings):
        catalogue.add(r, archive_path=f"f{i}", archived_ns=T0)

    def ids(**kw):
        return [
            (s.row.site, s.row.patient, (s.row.start_ns - T0) // DAY) for s in catalogue.query(**kw)
        ]

    assert ids(patient="p-1") == [
        ("clinic-a", "p-1", 0), ("clinic-b", "p-1", 1),
        ("clinic-a", "p-1", 2), ("clinic-b", "p-1", 3),
    ]  # fmt: skip
    assert ids(site="clinic-b") == [
        ("clinic-b", "p-1", 1),
        ("clinic-b", "p-2", 2),
        ("clinic-b", "p-1", 3),
    ]
    assert ids(since_ns=T0 + 2 * DAY, until_ns=T0 + 3 * DAY) == [
        ("clinic-a", "p-1", 2), ("clinic-b", "p-2", 2)
    ]  # fmt: skip
    assert ids(site="clinic-a", patient="p-2") == [("clinic-a", "p-2", 0)]
    assert ids(limit=2) == [("clinic-b", "p-2", 2), ("clinic-b", "p-1", 3)]  # the newest two
    assert ids(patient="nobody") == []


def test_render_csv_and_json(recordings, tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}")
    for r in recordings[:2]:
        cat.add(r, archive_path=f"{r.site}/{r.bed}/{r.session_id}.mcap", archived_ns=T0)
    stored = cat.query(with_motions=True)
    rows = list(csv.DictReader(io.StringIO(render(stored, "csv"))))
    assert [(r["site"], r["bed"], r["patient"]) for r in rows] == [
        ("clinic-a", "bed-1", "p-1"), ("clinic-a", "bed-2", "p-2")
    ]  # fmt: skip
    assert rows[0]["start"] == "2026-12-01T08:00:00Z"
    assert rows[0]["reps"] == "3" and rows[0]["sha256"] == recordings[0].sha256
    assert rows[0]["calibration"] == "static 3.5°"
    doc = json.loads(render(stored, "json"))
    assert doc[1]["archive_path"] == f"clinic-a/bed-2/{recordings[1].session_id}.mcap"
    assert [m["rom_deg"] for m in doc[1]["motions"]] == [80.0, 20.0]
    table = render(stored, "table").splitlines()
    assert table[0].split()[:3] == ["site", "bed", "session_id"] and len(table) == 3


def test_sessions_and_progress_commands(recordings, tmp_path):
    archive = tmp_path / "archive"
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        for r in recordings:
            cat.add(r, archive_path="x", archived_ns=T0)
    out = cli("sessions", "--archive", str(archive), "--patient", "p-1", "--since",
              "2026-12-02", "--format", "csv")  # fmt: skip
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(io.StringIO(out.stdout)))
    assert [(r["site"], r["start"][:10]) for r in rows] == [
        ("clinic-b", "2026-12-02"), ("clinic-a", "2026-12-03"), ("clinic-b", "2026-12-04")
    ]  # fmt: skip
    out = cli("progress", "--archive", str(archive), "--patient", "p-1", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    assert "4 session(s) at 2 site(s) (clinic-a, clinic-b)" in out.stdout
    png = (tmp_path / "progress-p-1.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    page = (tmp_path / "progress-p-1.html").read_text()
    assert page.count("<tr>") == 2 * (1 + 4)  # two motions, a header and four sessions each
    for rom in ("60.0°", "75.0°", "90.0°", "100.0°"):
        assert rom in page
    missing = cli("sessions", "--archive", str(tmp_path / "none"))
    assert missing.returncode == 2 and "no catalogue" in missing.stderr


def test_progress_series_is_per_motion_and_in_time_order(recordings, tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}")
    for r in reversed(recordings):
        cat.add(r, archive_path="x", archived_ns=T0)
    data = progress.series(cat.query(patient="p-1", with_motions=True))
    assert list(data) == ["right_elbow_flexion_deg", "right_forearm_pronation_deg"]
    flex = data["right_elbow_flexion_deg"]
    assert [(p.site, p.rom_deg) for p in flex] == [
        ("clinic-a", 60.0), ("clinic-b", 75.0), ("clinic-a", 90.0), ("clinic-b", 100.0)
    ]  # fmt: skip
    assert [p.repetitions for p in flex] == [3, 3, 3, 3]
