"""The archive's pure parts: which clinic files are closed and whole, serving and confirming
them, retention, and the cloud's resumable, verified, exactly-once transfer (no Zenoh: the
cloud fetches straight from the clinic object)."""

from __future__ import annotations

import fcntl
import hashlib
import json

import pytest

from benchmarks.cloud import write_session
from schemas import keys
from schemas.archive import (
    ArchiveError,
    Offer,
    parse_file_key,
)
from services.archive.clinic import ClinicArchive, sidecar
from services.catalogue.archive import CloudArchive
from services.catalogue.db import Catalogue
from services.catalogue.query import parse_time_ns
from tests.conftest import wait_for

T0 = parse_time_ns("2026-12-01T08:00")
DAY_NS = 86_400 * 10**9


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_keys():
    assert (
        keys.archive_file("clinic-a", "bed-1", "s1") == "kinestream/clinic-a/archive/file/bed-1/s1"
    )
    assert parse_file_key(keys.archive_confirm("clinic-a", "bed-1", "s1")) == (
        "clinic-a",
        "bed-1",
        "s1",
    )
    assert keys.any_site(keys.archive_offer) == "kinestream/*/archive/offer"
    with pytest.raises(ArchiveError):
        parse_file_key("kinestream/clinic-a/archive/file/bed-1/..")
    with pytest.raises(ValueError):
        keys.archive_file("clinic-a", "bed/1", "s1")


@pytest.fixture
def clinic(tmp_path):
    data = tmp_path / "clinic"
    files = [
        write_session(data, site="clinic-a", bed=f"bed-{i}", patient=f"p-{i}", start_ns=T0, seed=i)
        for i in (1, 2)
    ]
    now = [T0 + 3600 * 10**9]
    c = ClinicArchive(data, site="clinic-a", settle_s=10.0, wall_ns=lambda: now[0])
    return c, files, now


def test_closed_whole_files_are_offered_once(clinic):
    c, files, _ = clinic
    new = c.scan()
    assert [(o.bed, o.session_id, o.size, o.sha256) for o in new] == [
        (f.parent.name, f.stem, f.stat().st_size, _sha(f)) for f in files
    ]
    assert c.scan() == []  # unchanged: not judged again
    assert c.pending() == new


def test_a_live_file_is_not_offered(clinic):
    c, files, _ = clinic
    with open(files[0], "rb") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the recorder holds it
        assert [o.bed for o in c.scan()] == ["bed-2"]
    assert [o.bed for o in c.scan()] == ["bed-1"]  # closed now


def test_a_torn_file_is_recovered_first_then_offered(clinic, tmp_path):
    c, _, now = clinic
    torn = write_session(
        tmp_path / "clinic", site="clinic-a", bed="bed-3", patient="p-3", start_ns=T0, seed=3,
        torn=True,
    )  # fmt: skip
    original = torn.read_bytes()
    mtime_s = torn.stat().st_mtime
    now[0] = int((mtime_s + 5) * 1e9)  # changed 5 s ago: maybe still being written
    assert [o.bed for o in c.scan()] == ["bed-1", "bed-2"]
    assert c.recovered == []
    now[0] = int((mtime_s + 11) * 1e9)
    [o] = c.scan()  # kinestream recover, as a process
    assert c.recovered == [torn]
    kept = torn.with_name(torn.name + ".torn")
    assert kept.read_bytes() == original  # the damaged original is kept, and never offered
    assert (o.bed, o.sha256, o.size) == ("bed-3", _sha(torn), torn.stat().st_size)
    assert torn.read_bytes() != original


def test_a_file_of_another_site_or_not_mcap_is_not_offered(clinic, tmp_path):
    c, _, _ = clinic
    other = write_session(tmp_path / "x", site="clinic-b", bed="bed-9", patient="p", start_ns=T0)
    moved = tmp_path / "clinic" / "clinic-a" / "bed-9" / other.name
    moved.parent.mkdir()
    other.rename(moved)
    junk = tmp_path / "clinic" / "clinic-a" / "bed-1" / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    assert sorted(o.bed for o in c.scan()) == ["bed-1", "bed-2"]


def test_a_reprocessed_copy_is_not_offered_nor_refused(clinic):
    from recording.format import reprocessed_path

    c, files, _ = clinic
    copy = reprocessed_path(files[0])
    copy.write_bytes(files[0].read_bytes())  # what kinestream reprocess writes: a whole MCAP
    assert [o.session_id for o in c.scan()] == [f.stem for f in files]
    assert c.refused == 0


def test_read_serves_ranges_of_the_offered_bytes_only(clinic):
    c, files, _ = clinic
    [o1, _] = c.scan()
    data = files[0].read_bytes()
    assert c.read("bed-1", o1.session_id, offset=100, size=50, sha256=o1.sha256) == data[100:150]
    assert (
        c.read("bed-1", o1.session_id, offset=o1.size - 10, size=999, sha256=o1.sha256)
        == (data[-10:])
    )
    with pytest.raises(ArchiveError, match="changed"):
        c.read("bed-1", o1.session_id, offset=0, size=10, sha256="0" * 64)
    with pytest.raises(ArchiveError, match="not offered"):
        c.read("bed-1", "20261201T080000Z-ffffff", offset=0, size=10, sha256=o1.sha256)


def _cloud(tmp_path, name="cloud"):
    cat = Catalogue(f"sqlite:///{tmp_path / name / 'catalogue.sqlite'}")
    return CloudArchive(tmp_path / name, cat, wall_ns=lambda: T0 + 7200 * 10**9)


def test_transfer_verifies_catalogues_and_is_exactly_once(clinic, tmp_path):
    c, files, _ = clinic
    cloud = _cloud(tmp_path)
    calls = []

    def fetch(o: Offer, offset: int, size: int) -> bytes:
        calls.append(offset)
        return c.read(o.bed, o.session_id, offset=offset, size=size, sha256=o.sha256)

    offers = c.scan()
    receipts = [cloud.transfer(o, fetch, chunk_bytes=4096) for o in offers]
    for f, o, r in zip(files, offers, receipts, strict=True):
        dest = tmp_path / "cloud" / "clinic-a" / f.parent.name / f.name
        assert dest.read_bytes() == f.read_bytes()
        assert r.archive_path == f"clinic-a/{f.parent.name}/{f.name}"
        assert (r.sha256, r.size) == (o.sha256, o.size)
    assert len(calls) == sum(-(-o.size // 4096) for o in offers)
    assert cloud.catalogue.count() == 2 and cloud.archived == 2
    # a clinic that never heard the confirmation offers again: same receipt, nothing fetched
    calls.clear()
    assert cloud.transfer(offers[0], fetch) == receipts[0]
    assert calls == [] and cloud.repeated == 1 and cloud.catalogue.count() == 2
    # confirming marks the file archived: never offered again
    ok, why = c.confirm(receipts[0])
    assert ok, why
    doc = json.loads(sidecar(files[0]).read_text())
    assert doc["sha256"] == offers[0].sha256 and doc["catalogue_id"] == receipts[0].catalogue_id
    assert [o.bed for o in c.pending()] == ["bed-2"]
    assert c.scan() == [] and [o.bed for o in c.pending()] == ["bed-2"]
    assert c.confirm(receipts[0]) == (True, "")  # idempotent
    bad = receipts[1].model_copy(update={"sha256": "1" * 64})
    assert c.confirm(bad)[0] is False and not sidecar(files[1]).exists()


def test_a_cut_transfer_resumes_where_it_stopped_even_after_a_cloud_restart(clinic, tmp_path):
    c, files, _ = clinic
    [o, _] = c.scan()
    calls: list[int] = []
    budget = [3]

    def flaky(o: Offer, offset: int, size: int) -> bytes:
        if budget[0] == 0:
            raise ArchiveError("link down")
        budget[0] -= 1
        calls.append(offset)
        return c.read(o.bed, o.session_id, offset=offset, size=size, sha256=o.sha256)

    cloud = _cloud(tmp_path)
    with pytest.raises(ArchiveError, match="link down"):
        cloud.transfer(o, flaky, chunk_bytes=1000)
    part = cloud.part_path(o)
    assert part.stat().st_size == 3000 and calls == [0, 1000, 2000]
    cloud.catalogue.close()
    restarted = _cloud(tmp_path)  # a new process on the same archive
    budget[0] = 10**6
    r = restarted.transfer(o, flaky, chunk_bytes=1000)
    assert calls[3] == 3000 and restarted.resumed == 1  # not from the start
    assert (tmp_path / "cloud" / r.archive_path).read_bytes() == files[0].read_bytes()
    assert not part.exists() and restarted.catalogue.count() == 1


def test_corrupt_bytes_are_refused_and_fetched_anew(clinic, tmp_path):
    c, files, _ = clinic
    [o, _] = c.scan()
    flip = [True]

    def fetch(o: Offer, offset: int, size: int) -> bytes:
        data = bytearray(c.read(o.bed, o.session_id, offset=offset, size=size, sha256=o.sha256))
        if flip[0] and offset == 0:
            data[20] ^= 0xFF
        return bytes(data)

    cloud = _cloud(tmp_path)
    with pytest.raises(ArchiveError, match="does not match"):
        cloud.transfer(o, fetch, chunk_bytes=8192)
    assert not cloud.part_path(o).exists() and cloud.catalogue.count() == 0
    assert not cloud.final_path(o).exists()
    flip[0] = False
    cloud.transfer(o, fetch, chunk_bytes=8192)
    assert cloud.final_path(o).read_bytes() == files[0].read_bytes()


def test_other_bytes_under_the_same_session_id_never_overwrite(clinic, tmp_path):
    c, files, _ = clinic
    [o, _] = c.scan()
    cloud = _cloud(tmp_path)
    final = cloud.final_path(o)
    final.parent.mkdir(parents=True)
    final.write_bytes(b"something else")
    r = cloud.transfer(
        o, lambda o, off, n: c.read(o.bed, o.session_id, offset=off, size=n, sha256=o.sha256)
    )
    assert final.read_bytes() == b"something else"
    assert r.archive_path.endswith(f"{o.session_id}.{o.sha256[:12]}.mcap")
    assert (tmp_path / "cloud" / r.archive_path).read_bytes() == files[0].read_bytes()


def test_retention_is_off_by_default_and_keeps_the_sidecar(clinic, tmp_path):
    c, files, now = clinic
    cloud = _cloud(tmp_path)
    for o in c.scan():
        r = cloud.transfer(
            o, lambda o, off, n: c.read(o.bed, o.session_id, offset=off, size=n, sha256=o.sha256)
        )
        assert c.confirm(r)[0]
    assert c.expire(retention_days=0) == []
    now[0] += 29 * DAY_NS
    assert c.expire(retention_days=30) == []
    now[0] += 2 * DAY_NS
    assert c.expire(retention_days=30) == files
    assert not any(f.exists() for f in files)
    assert all(sidecar(f).exists() for f in files)
    assert c.scan() == []


def test_the_cloud_takes_offers_only_under_the_key_of_their_own_site(zsession, tmp_path):
    from schemas.archive import OfferList
    from services.catalogue.receiver import Receiver
    from services.catalogue.settings import CloudSettings

    settings = CloudSettings(archive_dir=tmp_path / "cloud", workers=1, query_timeout_s=0.2)
    rx = Receiver(zsession, _cloud(tmp_path), settings)
    try:
        offer = Offer(
            site="clinic-b", bed="bed-1", session_id="s1", sha256="a" * 64, size=1, closed_ns=0
        )
        forged = OfferList(site="clinic-b", instance="0", t_ns=0, offers=[offer]).to_bytes()
        rx._take(keys.archive_pending("clinic-a"), forged)  # clinic-a speaking for clinic-b
        assert rx.known_sites == set() and rx.idle()
        rx._take(keys.archive_pending("clinic-b"), forged)
        assert rx.known_sites == {"clinic-b"}
    finally:
        rx.close()


def test_the_archive_and_the_cloud_side_import_no_other_service():
    """Services never import each other: the clinic's sender (services/archive) and the cloud
    side (services/catalogue: receiver and catalogue) share only schemas.archive, runtime and
    recording."""
    import ast

    from tests.conftest import ROOT

    for service in ("archive", "catalogue"):
        for path in sorted((ROOT / "services" / service).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module]
                for name in names:
                    parts = name.split(".")
                    if parts[0] == "services" and len(parts) > 1:
                        assert parts[1] == service, f"{path.relative_to(ROOT)} imports {name}"


def test_status_shows_the_archive_and_the_cloud_and_sites_across_the_wan():
    """`kinestream status`: the clinic's sender and the cloud's receiver are optional services
    with their own lines and warnings; the cloud's own site needs no clinic service; several
    sites at once, each its own status."""
    from schemas.archive import ArchiveHealth, CloudHealth, CloudSite
    from services.status.core import decode_health, health_selectors, site_status, sites_status

    now = T0 + 10 * 3600 * 10**9
    arch = ArchiveHealth(
        site="clinic-a", instance="0", t_ns=now, pending_files=3, pending_bytes=2_500_000,
        oldest_pending_ns=now - 2 * 3600 * 10**9, confirmed=7, served_bytes=9_000_000,
        last_served_ns=now - 30 * 10**9, errors=1, last_error="disk",
    )  # fmt: skip
    [(site, service, instance, h)] = [
        decode_health(keys.health("clinic-a", "archive", "0"), arch.to_bytes())
    ]
    assert (site, service, instance, h) == ("clinic-a", "archive", "0", arch)
    assert decode_health(keys.health("clinic-a", "nobody", "0"), b"{}") is None
    st = site_status({("archive", "0"): arch})
    assert [line.split()[0] for line in st.lines] == [
        "ingest", "fusion", "kinematics", "recorder", "archive",
    ]  # fmt: skip
    assert (
        "3 files waiting for the cloud (2.5 MB, oldest closed 2.0 h ago), 7 confirmed"
        in (st.lines[-1])
    )
    assert "last transfer 30 s ago" in st.lines[-1]
    assert st.warnings == [
        "archive 0: 3 files waiting for the cloud for 120 min (is the link or the cloud down?)",
        "archive 0: 1 failed scans (disk)",
    ]
    stuck = arch.model_copy(update={"oldest_pending_ns": now - 25 * 3600 * 10**9, "errors": 0})
    assert (
        site_status({("archive", "0"): stuck})
        .problems[-1]
        .startswith("archive 0: 3 files waiting for the cloud for 25 h")
    )
    cloud = CloudHealth(
        site="cloud", instance="cloud", t_ns=now, archived=12, repeated=1, resumed=2,
        bytes_fetched=4_000_000, failures=1, partial_files=1, catalogue_sessions=40,
        sites=[CloudSite(site="clinic-a", archived=5, failures=1, last_error="link down",
                         last_offer_ns=now - 5 * 10**9),
               CloudSite(site="clinic-b", queued=2, busy=1, archived=7)],
    )  # fmt: skip
    st = site_status({("cloud", "cloud"): cloud})
    assert st.problems == []  # the cloud's site runs no clinic service
    assert st.lines[0].split()[:4] == ["cloud", "cloud", "12", "archived,"]
    assert "40 catalogued, 2 sites" in st.lines[0]
    assert st.lines[1].split() == [
        "clinic-a", "0", "queued,", "0", "busy,", "5", "archived,", "last", "offer", "5", "s",
        "ago,", "last", "archived", "never",
    ]  # fmt: skip
    assert st.warnings == ["cloud cloud: clinic-a: 1 transfers given up for now (link down)"]

    assert health_selectors(["clinic-a", "clinic-b"], all_sites=False) == [
        "kinestream/clinic-a/health/**", "kinestream/clinic-b/health/**",
    ]  # fmt: skip
    assert health_selectors([], all_sites=True) == ["kinestream/*/health/**"]
    heard = {"clinic-a": {("archive", "0"): arch}, "cloud": {("cloud", "cloud"): cloud}}
    named = sites_status(heard, sites=["clinic-a", "clinic-c"], all_sites=False)
    assert [s for s, _ in named] == ["clinic-a", "clinic-c"]
    assert "no ingest is running (no health report)" in named[1][1].problems
    every = sites_status(heard, sites=[], all_sites=True)
    assert [s for s, _ in every] == ["clinic-a", "cloud"] and every[1][1].problems == []
    assert sites_status({}, sites=[], all_sites=True)[0][1].problems == [
        "no site reports health (is the link to the sites up?)"
    ]


def test_the_sender_and_the_receiver_report_their_health(clinic, zsession, tmp_path):
    """The figures `kinestream status` shows: files and bytes waiting, the oldest, confirmed,
    served bytes; the cloud's archived files and bytes per site."""
    from schemas.archive import OfferList
    from services.archive.sender import Sender
    from services.archive.settings import ArchiveSettings
    from services.catalogue.receiver import Receiver
    from services.catalogue.settings import CloudSettings

    c, files, _ = clinic
    offers = c.scan()
    tx = Sender(zsession, c, ArchiveSettings(site="clinic-a", data_dir=tmp_path / "clinic"))
    try:
        h = tx.health()
        assert (h.site, h.pending_files, h.pending_bytes) == (
            "clinic-a", 2, sum(f.stat().st_size for f in files),
        )  # fmt: skip
        assert h.oldest_pending_ns == min(f.stat().st_mtime_ns for f in files)
        assert (h.confirmed, h.served_bytes, h.last_served_ns) == (0, 0, None)
        cloud = _cloud(tmp_path)
        settings = CloudSettings(archive_dir=tmp_path / "cloud", workers=1)
        rx = Receiver(zsession, cloud, settings)
        try:
            rx._take(keys.archive_pending("clinic-a"), OfferList(
                site="clinic-a", instance="0", t_ns=0, offers=offers).to_bytes())  # fmt: skip
            assert wait_for(lambda: rx.confirmed == 2, timeout=30)
            ch = rx.health(catalogue_sessions=cloud.catalogue.count())
        finally:
            rx.close()
        assert (ch.site, ch.archived, ch.catalogue_sessions, ch.partial_files) == (
            "cloud", 2, 2, 0,
        )  # fmt: skip
        assert ch.bytes_fetched == sum(f.stat().st_size for f in files)
        [s] = ch.sites
        assert (s.site, s.archived, s.queued, s.busy, s.failures) == ("clinic-a", 2, 0, 0, 0)
        h = tx.health()
        assert (h.pending_files, h.confirmed, h.served_bytes) == (0, 2, ch.bytes_fetched)
        assert h.last_served_ns is not None and h.last_confirmed_ns is not None
    finally:
        tx.close()
