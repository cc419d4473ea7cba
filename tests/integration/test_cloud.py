"""Two clinics, one cloud, real processes: each clinic's router reaches the cloud's router
through a WAN link the test controls (a TCP proxy on loopback). The link of clinic-a is cut in
the middle of a transfer, clinic-a's sender restarts, then the cloud (router and receiver) is
killed in the middle of a transfer and restarted. Every session must be archived once, byte for
byte, catalogued, and confirmed to its clinic; a torn file is recovered before it is sent."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from benchmarks.cloud import Link, no_shm_config, write_session
from tests.conftest import cli, free_port, wait_for
from tests.integration.cloud_support import (
    SITES,
    T0,
    Proc,
    catalogued,
    confirmed,
    parts,
    resumed,
    resumes,
    sha256_of,
    stop_all,
)

pytestmark = pytest.mark.integration


def test_two_clinics_a_cut_link_and_a_cloud_restart(tmp_path):
    archive = tmp_path / "archive"
    data = {s: tmp_path / s for s in SITES}
    files: dict[str, list[Path]] = {s: [] for s in SITES}
    for si, site in enumerate(SITES):
        for b in range(3):
            files[site].append(
                write_session(
                    data[site], site=site, bed=f"bed-{b + 1}", patient=f"p-{b}",
                    start_ns=T0 + (si * 3 + b) * 3600 * 10**9, seconds=40, rom_deg=60 + 10 * b,
                    seed=si * 10 + b,
                )
            )  # fmt: skip
    torn = write_session(
        data["clinic-b"], site="clinic-b", bed="bed-9", patient="p-9", start_ns=T0, seconds=40,
        seed=99, torn=True,
    )  # fmt: skip
    os.utime(torn, (torn.stat().st_atime, torn.stat().st_mtime - 60))  # a crash a minute ago

    cloud_port = free_port()
    logs = tmp_path / "logs"
    logs.mkdir()
    hosts: list[Proc] = []
    links: dict[str, Link] = {}
    no_shm = no_shm_config(tmp_path)

    def router(name: str, port: int, connect: list[str]) -> Proc:
        args = ["router", "--mode", "router", "--listen", f"tcp/127.0.0.1:{port}"]
        args += ["--zenoh-config", str(no_shm)]  # the routers' link is the WAN: the proxy
        for c in connect:
            args += ["--connect", c]
        h = Proc(logs / f"{name}.log", args)
        hosts.append(h)
        assert wait_for(lambda: "listening on" in h.log(), timeout=30), h.log()
        return h

    cloud_args = [
        "cloud", "--archive", str(archive), "--mode", "client",
        "--connect", f"tcp/127.0.0.1:{cloud_port}", "--listen", "tcp/127.0.0.1:0",
        "--poll-every", "0.5", "--chunk-bytes", "8192", "--query-timeout", "2", "--workers", "2",
    ]  # fmt: skip
    try:
        cloud_router = router("cloud-router", cloud_port, [])
        senders = {}
        for site in SITES:
            # 60 kB/s each way: a file takes seconds, so a cut lands in the middle of one.
            links[site] = Link(target_port=cloud_port, rate_bytes_s=60_000, delay_s=0.005)
            port = free_port()
            router(f"{site}-router", port, [links[site].endpoint])
            senders[site] = Proc(
                logs / f"{site}-archive.log",
                [
                    "archive", "--site", site, "--data-dir", str(data[site]), "--mode", "client",
                    "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                    "--scan-every", "0.5", "--settle", "5", "--offer-every", "2",
                ],
            )  # fmt: skip
            hosts.append(senders[site])
        cloud = Proc(logs / "cloud.log", cloud_args)
        hosts.append(cloud)

        # 1. clinic-a's link goes down in the middle of one of its transfers
        assert wait_for(lambda: parts(archive, "clinic-a"), timeout=90), cloud.log()
        links["clinic-a"].cut()
        # ... and clinic-a's sender restarts while it is down
        senders["clinic-a"].stop()
        senders["clinic-a"].start()
        # clinic-b goes on meanwhile: all of it arrives, the torn file recovered first
        b_files = [*files["clinic-b"], torn]
        assert wait_for(lambda: confirmed(b_files), timeout=120), cloud.log()
        assert torn.with_name(torn.name + ".torn").exists()
        assert not any(Path(f"{f}.archived").exists() for f in files["clinic-a"])
        cut_at = parts(archive, "clinic-a")
        size_of = {f.stem: f.stat().st_size for f in files["clinic-a"]}
        assert any(0 < n < size_of[p.name.split(".")[0]] for p, n in cut_at.items()), cut_at

        # 2. the link comes back; the cloud is killed in the middle of a transfer, restarted
        links["clinic-a"].restore()
        assert wait_for(
            lambda: any(n > cut_at.get(p, 0) for p, n in parts(archive, "clinic-a").items()),
            timeout=60,
        ), cloud.log()
        cloud.kill()
        cloud_router.kill()
        left = parts(archive, "clinic-a")
        assert left, "the cloud was to be killed in the middle of a transfer"
        cloud_router.start()
        cloud.start()
        every = [f for s in SITES for f in files[s]] + [torn]
        assert wait_for(lambda: confirmed(every), timeout=180), cloud.log()
    finally:
        stop_all(hosts)
        for link in links.values():
            link.close()

    log = cloud.log()
    # resumed, not started over: after the cut and after the restart, at the part's length
    lines = resumes(log)
    for p, n in left.items():
        assert resumed(lines, p, n), (p, n, lines)
    assert any(resumed(lines, p, n) for p, n in cut_at.items()), (cut_at, lines)
    # every session once, byte for byte, catalogued, confirmed with its checksum
    stored = catalogued(archive, with_motions=True)
    assert len(stored) == len(every) == 7
    assert len({s.row.key for s in stored}) == 7
    by_id = {s.row.session_id: s for s in stored}
    for f in every:
        s = by_id[f.stem]
        site, bed = f.parent.parent.name, f.parent.name
        assert s.archive_path == f"{site}/{bed}/{f.name}"
        assert (archive / s.archive_path).read_bytes() == f.read_bytes()
        assert s.row.sha256 == sha256_of(f) and s.row.file_size == f.stat().st_size
        assert json.loads(Path(f"{f}.archived").read_text())["sha256"] == s.row.sha256
    assert sorted(p.name for p in (archive / "clinic-b" / "bed-9").iterdir()) == [torn.name]
    assert not list((archive / ".partial").rglob("*.part"))
    flex = {
        s.row.session_id: next(m.rom_deg for m in s.row.motions if m.column.endswith("flexion_deg"))
        for s in stored
        if s.row.bed != "bed-9"
    }
    assert sorted(flex.values()) == [60.0, 60.0, 70.0, 70.0, 80.0, 80.0]
    assert by_id[torn.stem].row.end_reason == ""  # recovered: it never closed cleanly
    out = cli("sessions", "--archive", str(archive), "--site", "clinic-a", "--format", "json")
    assert out.returncode == 0, out.stderr
    assert sorted(r["session_id"] for r in json.loads(out.stdout)) == sorted(
        f.stem for f in files["clinic-a"]
    )
