"""The archive between real separate hosts: the cloud and two clinics each in its own network
namespace, every clinic's router linked to the cloud's router by its own veth pair (the WAN,
shaped to 100 kB/s with tbf: this kernel has no netem; `cloud_support.hosts`). Each host runs
what a deployment runs, with the same command lines: its router on port 7447 and its service as
a client of it. Clinic-a's WAN link is taken down in the middle of a transfer and brought up
again."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

from benchmarks.cloud import no_shm_config, write_session
from tests.conftest import cli, wait_for
from tests.integration import cloud_support as cs
from tests.integration.cloud_support import SITES, T0, Proc, confirmed
from tests.integration.test_access_control import client_file

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
hosts = cs.hosts  # the namespaces fixture: cloud, clinic-a, clinic-b and their veth links


def _routers(procs: list[Proc], hosts, logs: Path, cloud: Path, clinics: dict[str, Path]) -> None:
    """The cloud's router (on every interface of its host) and the router of each site of
    `clinics` (on its host's loopback, linked to the cloud's over its WAN link), each with its
    Zenoh file, appended to `procs` (the cloud's first); returns once all listen."""
    start = len(procs)
    procs.append(Proc(logs / "cloud-router.log", ["router", "--listen", "tcp/0.0.0.0:7447",
                      "--zenoh-config", str(cloud)], ns=hosts["cloud"]))  # fmt: skip
    for site, cfg in clinics.items():
        procs.append(Proc(logs / f"{site}-router.log", [
            "router", "--listen", "tcp/127.0.0.1:7447", "--connect",
            f"tcp/{cs.cloud_addr(SITES.index(site) + 1)}:7447", "--zenoh-config", str(cfg),
        ], ns=hosts[site]))  # fmt: skip
    cs.wait_listening(procs[start:])


def test_clinics_and_cloud_on_separate_hosts_with_a_link_down(hosts, tmp_path):
    data = {s: tmp_path / s for s in SITES}
    files = [
        write_session(data[site], site=site, bed=f"bed-{b}", patient=f"p-{b}",
                      start_ns=T0 + (i * 3 + b) * 3600 * 10**9, seconds=40, seed=i * 10 + b)
        for i, site in enumerate(SITES) for b in (1, 2, 3)
    ]  # fmt: skip
    archive = tmp_path / "archive"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: list[Proc] = []
    # Zenoh moves payloads over 3 kB through shared memory when both ends are on one machine,
    # namespaces or not (/dev/shm is shared): separate hosts have none.
    no_shm = no_shm_config(tmp_path)
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447", "--zenoh-config", str(no_shm)]
    try:
        _routers(procs, hosts, logs, no_shm, {site: no_shm for site in SITES})
        for site in SITES:
            procs.append(Proc(logs / f"{site}-archive.log", [
                "archive", "--site", site, "--data-dir", str(data[site]), *zen,
                "--scan-every", "0.5", "--offer-every", "2",
            ], ns=hosts[site]))  # fmt: skip
        cloud = Proc(logs / "cloud.log", [
            "cloud", "--archive", str(archive), *zen, "--poll-every", "0.5",
            "--chunk-bytes", "8192", "--query-timeout", "3",
        ], ns=hosts["cloud"])  # fmt: skip
        procs.append(cloud)

        assert wait_for(lambda: cs.parts(archive, "clinic-a"), timeout=90), cloud.log()
        cs.set_wan(hosts, 1, "down")  # the WAN drops
        b_files = [f for f in files if f.parent.parent.name == "clinic-b"]
        a_files = [f for f in files if f.parent.parent.name == "clinic-a"]
        assert wait_for(lambda: confirmed(b_files), timeout=120), cloud.log()
        assert not confirmed(a_files)
        # down for longer than a chunk may take: the cloud gives that transfer up (the part stays)
        assert wait_for(lambda: "not yet: clinic-a" in cloud.log(), timeout=60), cloud.log()
        cs.set_wan(hosts, 1, "up")
        assert wait_for(lambda: confirmed(a_files), timeout=150), cloud.log()
    finally:
        cs.stop_all(procs)

    # the bytes crossed clinic-b's own WAN link (its end's egress), not some shortcut
    stats = subprocess.run(
        ["ip", "netns", "exec", hosts["clinic-b"], "tc", "-s", "qdisc", "show", "dev",
         f"{hosts['tag']}s2"],
        check=True, capture_output=True, text=True, timeout=30,
    ).stdout  # fmt: skip
    sent = int(stats.split("Sent ", 1)[1].split(" bytes", 1)[0])
    b_bytes = sum(f.stat().st_size for f in files if f.parent.parent.name == "clinic-b")
    assert sent > b_bytes, stats
    assert "resuming at" in cloud.log(), cloud.log()
    cs.assert_archived_whole(archive, files)


# --- the live mirror: what a clinic's router lets through to the cloud, and how often -------------
PUBLISH = """
import json, sys, time
import zenoh
from schemas import keys
from runtime.transport import ZenohSettings, open_session
from tests.conftest import wait_for
site, hz, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
joint = s.declare_publisher(keys.data(site, "joint", "0"))
raw = s.declare_publisher(keys.data(site, "raw", "0"))
local = []
sub = s.declare_subscriber(keys.data_any(site, "joint"), lambda x: local.append(1))
# Until the cloud's subscriptions have crossed the WAN: a subscriber outside this session (the
# local one matches at once) for the joint angles and for the analytics, the first one included.
far = [s.declare_publisher(k, allowed_destination=zenoh.Locality.REMOTE)
       for k in (keys.data(site, "joint", "0"), keys.bed_analytics(site, "bed-1"))]
wait_for(lambda: all(p.matching_status.matching for p in far), 60,
         what="the cloud's subscriptions at " + site)
n = int(hz * seconds)
t0 = time.monotonic()
for i in range(n):
    joint.put(b"J" * 400)
    raw.put(b"R" * 400)
    if i % int(hz) == 0:
        s.put(keys.bed_analytics(site, "bed-1"), json.dumps({"i": i}).encode())
    time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))  # the rate of a live bed
s.put(keys.bed_event(site, "bed-1"), b"end")  # after every put above, on the same link
print(json.dumps({"published": n, "analytics": (n + int(hz) - 1) // int(hz), "local": len(local)}),
      flush=True)
sys.stdin.readline()  # open until the cloud has had the end (a close may drop what is queued)
s.close()
"""
LISTEN = """
import json, sys, time, collections
from runtime.transport import ZenohSettings, open_session
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
got = collections.Counter()
subs = [s.declare_subscriber(k, lambda x: got.update([str(x.key_expr)]))
        for k in ("kinestream/*/data/joint/*", "kinestream/*/bed/*/analytics",
                  "kinestream/*/bed/*/event")]
print("ready", flush=True)
for line in sys.stdin:  # each line: the counts so far; "done": the last ones
    print(json.dumps(dict(got)), flush=True)
    if line.strip() == "done":
        break
s.close()
"""


def test_live_mirror_is_downsampled_on_the_wan_only(hosts, tmp_path):
    """Each clinic's router downsamples joint bundles to 5 Hz on its WAN interface only (Zenoh's
    downsampling interceptor): the cloud sees both sites' joint angles at 5 Hz and every
    analytics message; the clinic's own subscribers keep the full 50 Hz."""
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: list[Proc] = []
    listener = None
    pubs: list[subprocess.Popen] = []
    cfgs = {}
    try:
        for i, site in enumerate(SITES, 1):
            cfg = cfgs[site] = tmp_path / f"{site}-router.json5"
            cfg.write_text(json.dumps({
                "transport": {"shared_memory": {"enabled": False}},
                "downsampling": [{
                    "id": "wan", "interfaces": [f"{hosts['tag']}s{i}"], "flows": ["egress"],
                    "messages": ["put"],
                    "rules": [{"key_expr": "kinestream/*/data/joint/*", "freq": 5.0}],
                }],
            }))  # fmt: skip
        _routers(procs, hosts, logs, no_shm_config(tmp_path), cfgs)
        listener = cs.script_in(hosts["cloud"], LISTEN, stdin=True)
        assert listener.stdout.readline().strip() == "ready"
        pubs = [cs.script_in(hosts[site], PUBLISH, site, "50", "4", stdin=True) for site in SITES]
        lines = [p.stdout.readline() for p in pubs]
        assert all(lines), [p.communicate(timeout=60) for p in pubs]
        sent = [json.loads(line) for line in lines]

        def counts() -> dict[str, int]:
            listener.stdin.write("count\n")
            listener.stdin.flush()
            return json.loads(listener.stdout.readline())

        # Each site's end (put after all its data, on the same link) reached the cloud.
        ends = [f"kinestream/{site}/bed/bed-1/event" for site in SITES]
        assert wait_for(lambda: all(k in counts() for k in ends), 30), counts()
        for p in pubs:
            p.communicate("done\n", timeout=60)
        out, _ = listener.communicate("done\n", timeout=60)
        got = json.loads(out.strip().splitlines()[-1])
    finally:
        for p in [*pubs, listener]:
            if p is not None and p.poll() is None:
                p.kill()
        cs.stop_all(procs)
    for site, s in zip(SITES, sent, strict=True):
        assert s["published"] == 200 and s["local"] == 200  # the clinic keeps the full rate
        mirrored = got.get(f"kinestream/{site}/data/joint/0", 0)
        assert 10 <= mirrored <= 5 * 4 + 3, (site, mirrored)  # 5 Hz for 4 s, not 50 Hz
        assert got.get(f"kinestream/{site}/bed/bed-1/analytics", 0) == s["analytics"] == 4


# --- TLS on the WAN links -----------------------------------------------------------------------
def _tls_clinics(
    tmp_path: Path, hosts, *, live: bool = False
) -> tuple[dict[str, Path], dict[str, Path], list[str]]:
    """Each clinic's certificates and router file, and the cloud router's TLS endpoints towards
    them; `live`: the live mirror on each WAN interface, clinic-b's sending raw data too."""
    pkis, cfgs, connect = {}, {}, []
    for i, site in enumerate(SITES, 1):
        pki = pkis[site] = cs.clinic_pki(tmp_path, i, site)
        mirror = {"wan_dev": f"{hosts['tag']}s{i}", "raw": site == "clinic-b"} if live else {}
        cfgs[site] = cs.clinic_router_config(tmp_path, pki, site, **mirror)
        connect.append(cs.tls_endpoint(pki, f"{cs.clinic_addr(i)}:7447"))
    return pkis, cfgs, connect


def test_archive_over_tls_wan_links_between_routers(hosts, tmp_path):
    """Each clinic's router is the example one (mutual TLS, the per-role ACL) on its own host;
    the cloud's router links to every clinic's router over TLS with that clinic's `cloud`
    certificate (one per clinic CA, given per endpoint); the clinic's sender logs in with its
    `archive` certificate. Every file arrives whole, catalogued and confirmed."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    logs = tmp_path / "logs"
    logs.mkdir()
    archive = tmp_path / "archive"
    pkis, cfgs, connect = _tls_clinics(tmp_path, hosts)
    files = [
        write_session(tmp_path / site, site=site, bed=f"bed-{b}", patient=f"p-{b}",
                      start_ns=T0 + (i * 2 + b) * 10**12, seconds=20, seed=i * 10 + b)
        for i, site in enumerate(SITES, 1) for b in (1, 2)
    ]  # fmt: skip
    cloud_cfg = cs.cloud_router_config(tmp_path, connect)
    procs: list[Proc] = []
    try:
        cs.tls_routers(procs, hosts, logs, cfgs, cloud_cfg)
        for site in SITES:
            client = client_file(tmp_path, pkis[site], "archive")
            procs.append(cs.tls_sender(hosts, logs, site, tmp_path / site, client))
        cloud = Proc(logs / "cloud.log", [
            "cloud", "--archive", str(archive), "--mode", "client",
            "--connect", "tcp/127.0.0.1:7447", "--poll-every", "0.5",
            "--site", "clinic-a", "--site", "clinic-b",
        ], ns=hosts["cloud"])  # fmt: skip
        procs.append(cloud)
        ok = wait_for(lambda: confirmed(files), timeout=120)
        assert ok, "\n".join(p.log() for p in procs)
    finally:
        cs.stop_all(procs)
    stored = {s.row.session_id: s for s in cs.catalogued(archive)}
    assert sorted(stored) == sorted(f.stem for f in files)
    for f in files:
        assert (archive / stored[f.stem].archive_path).read_bytes() == f.read_bytes()


def test_a_whole_clinic_on_its_host_and_the_cloud_on_another(hosts, tmp_path):
    """The whole chain on separate hosts: clinic-a's host runs its router, `kinestream run`
    (all services, clients of the router), a simulated patient and `kinestream archive`; the
    cloud's host runs its router and `kinestream cloud`. From the cloud's host
    `kinestream status --site clinic-a` sees the clinic's services (health crosses the WAN), and
    the recorded session ends up archived and catalogued with its analytics."""
    site, udp = "clinic-a", "7700"
    cfg, data, archive = tmp_path / "clinic-a.toml", tmp_path / "data", tmp_path / "archive"
    sim = ["simulate", "--units", "1", "--arms", "right", "--port", udp, "--site", site]
    done = cli(*sim, "--dry-run", "--write-config", str(cfg), timeout=60)
    assert done.returncode == 0, done.stderr
    logs = tmp_path / "logs"
    logs.mkdir()
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447"]
    procs: list[Proc] = []

    def status() -> subprocess.CompletedProcess:
        return cs.cli_in(hosts["cloud"], "status", "--site", site, *zen)

    try:
        no_shm = no_shm_config(tmp_path)
        _routers(procs, hosts, logs, no_shm, {site: no_shm})
        procs.append(Proc(logs / "run.log", ["run", "--config", str(cfg), "--data", str(data),
                          *zen], ns=hosts[site]))  # fmt: skip
        procs.append(Proc(logs / "archive.log", [
            "archive", "--config", str(cfg), "--data-dir", str(data), *zen, "--scan-every", "1",
        ], ns=hosts[site]))  # fmt: skip
        cloud = Proc(logs / "cloud.log", ["cloud", "--archive", str(archive), *zen,
                     "--poll-every", "1"], ns=hosts["cloud"])  # fmt: skip
        procs.append(cloud)
        assert wait_for(lambda: status().returncode == 0, timeout=90, interval=1.0), (
            status().stdout + procs[2].log()
        )
        done = cs.cli_in(hosts[site], *sim, "--duration", "15", timeout=120)
        assert done.returncode == 0, done.stderr
        # the session closes when its data stops (idle timeout), then travels
        assert wait_for(lambda: list(data.rglob("*.mcap.archived")), timeout=120), (
            cloud.log() + procs[3].log()
        )
    finally:
        cs.stop_all(procs, timeout=60)
    [side] = list(data.rglob("*.mcap.archived"))
    f = side.with_name(side.name.removesuffix(".archived"))
    [s] = cs.catalogued(archive, with_motions=True)
    assert (s.row.site, s.row.session_id) == (site, f.stem)
    assert (archive / s.archive_path).read_bytes() == f.read_bytes()
    assert s.row.duration_s > 10 and s.row.samples > 0
    assert s.row.motions and max(m.rom_deg for m in s.row.motions) > 10  # the patient moved
    assert s.row.protocol and sum(m.repetitions for m in s.row.motions) >= 1


# --- the cloud sees every site live; raw unit data stays in the clinic ---------------------------
CLINIC = """
import json, sys, threading, time
import numpy as np
import zenoh
from runtime.transport import ZenohSettings, open_session
from schemas import keys
from schemas.batches import JOINT
from schemas.messages import (Analytics, FusionHealth, IngestHealth, KinematicsHealth,
                              MotionAnalytics, RecorderHealth, SensorCounters)
from tests.bundles_support import bundle
site, cfg, hz, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
s = open_session(ZenohSettings(mode="client", connect=["tls/localhost:7447"], listen=[],
                               config_file=cfg))
BLOCK = zenoh.CongestionControl.BLOCK
go, done = threading.Event(), threading.Event()
def commands():
    for line in sys.stdin:
        go.set()
    done.set()
threading.Thread(target=commands, daemon=True).start()
def health():  # the four services of the site, healthy, as `kinestream run` reports them
    t = time.time_ns()
    for name, h in (
        ("ingest", IngestHealth(site=site, instance="0", t_ns=t, uptime_s=60.0, datagrams=3600,
            records=7200, rejected={}, oversize_datagrams=0,
            sensors=[SensorCounters(unit="u1", sensor=0, kind="R", received=3600)])),
        ("fusion", FusionHealth(site=site, instance="0", t_ns=t, samples_in=7200,
            samples_out=7200, unassigned=0, resyncs=0, resets=0, late_dropped=0,
            decode_errors=0, sensors=1)),
        ("kinematics", KinematicsHealth(site=site, instance="0", t_ns=t, segments_in=7200,
            angles_out=3600, stale_skipped=0, decode_errors=0)),
        ("recorder", RecorderHealth(site=site, instance="0", t_ns=t, received=20000, unrouted=0,
            decode_errors=0, open_sessions=1, closed_files=0, write_errors=0, queue=0)),
    ):
        s.put(keys.health(site, name, "0"), h.to_bytes())
while not go.is_set():
    health()
    go.wait(0.25)
n = int(hz * seconds)
sent = {"joint": 0, "raw": 0, "unit": 0, "analytics": 0}
t0 = time.monotonic()
for i in range(n):
    arr = JOINT.empty(1)
    arr["t_ns"] = 1_600_000_000_000_000_000 + i * int(1e9 / hz)
    arr["angles"][:] = np.nan
    arr["angles"][0, 0] = np.radians(90.0 * (i % int(hz)) / hz)
    s.put(keys.data(site, "joint", "0"), bundle([(JOINT, "bed-1", "right_elbow", arr)]),
          congestion_control=BLOCK)
    s.put(keys.data(site, "raw", "0"), b"R" * 400, congestion_control=BLOCK)
    sent["joint"] += 1
    sent["raw"] += 1
    if i % int(hz) == 0:
        a = Analytics(site=site, bed="bed-1", t_ns=int(arr["t_ns"][0]), joint="right_elbow",
                      motions=[MotionAnalytics(column="right_elbow_flexion_deg", min_deg=0.0,
                               max_deg=90.0, peak_velocity_deg_s=90.0,
                               counts={"flexion_90": i // int(hz)})])
        s.put(keys.bed_analytics(site, "bed-1"), a.to_bytes(), congestion_control=BLOCK)
        s.put(keys.unit_status(site, "u1"), b"{}", congestion_control=BLOCK)
        sent["analytics"] += 1
        sent["unit"] += 1
        health()
    time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))
print(json.dumps(sent), flush=True)
while not done.is_set():  # still a healthy site for `kinestream status`
    health()
    done.wait(0.5)
s.close()
"""
CLOUD_LISTEN = """
import collections, json, sys
from runtime.transport import ZenohSettings, open_session
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
got = collections.Counter()
seen = set()
def on(x):
    k = str(x.key_expr)
    site, scope = k.split("/")[1:3]
    if scope == "health":
        if site not in seen:
            seen.add(site)
            print("seen", site, flush=True)
        return
    got.update([k.rsplit("/", 1)[0] if scope == "unit" else k])
subs = [s.declare_subscriber(k, on) for k in (
    "kinestream/*/data/joint/*", "kinestream/*/data/raw/*", "kinestream/*/unit/**",
    "kinestream/*/bed/*/analytics", "kinestream/*/health/**")]
print("ready", flush=True)
sys.stdin.readline()
print(json.dumps(dict(got)), flush=True)
s.close()
"""


def test_the_cloud_sees_every_site_live_and_raw_data_stays_in_the_clinic(hosts, tmp_path):
    """Both clinics' routers are the example one (mutual TLS, the per-role ACL) with the live
    mirror's downsampling on their WAN interface; clinic-b's also has the setting that sends
    raw data. From the cloud's host: `kinestream view --all-sites` shows both sites' beds
    (the same bed id at each), `kinestream status --all-sites` every site's services, each
    clinic's archive sender and the cloud's receiver; a cloud subscriber to everything gets
    each site's joint angles at 5 Hz and every analytics message, clinic-b's raw data whole,
    and not one raw sample or unit status of clinic-a."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    logs = tmp_path / "logs"
    logs.mkdir()
    archive = tmp_path / "archive"
    pkis, cfgs, connect = _tls_clinics(tmp_path, hosts, live=True)
    for i, site in enumerate(SITES, 1):
        write_session(tmp_path / site, site=site, bed="bed-1", patient=f"p-{i}",
                      start_ns=T0 + i * 10**12, seconds=10, seed=i)  # fmt: skip
    cloud_cfg = cs.cloud_router_config(tmp_path, connect)
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447"]
    rrd = tmp_path / "cloud.rrd"
    procs: list[Proc] = []
    listener = None
    clinics: list[subprocess.Popen] = []
    try:
        cs.tls_routers(procs, hosts, logs, cfgs, cloud_cfg)
        for site in SITES:
            client = client_file(tmp_path, pkis[site], "archive")
            procs.append(cs.tls_sender(hosts, logs, site, tmp_path / site, client))
        procs.append(Proc(logs / "cloud.log", [
            "cloud", "--archive", str(archive), *zen, "--poll-every", "0.5",
            "--site", "clinic-a", "--site", "clinic-b",
        ], ns=hosts["cloud"]))  # fmt: skip
        viewer = Proc(logs / "view.log", ["view", "--all-sites", "--save", str(rrd), *zen],
                      ns=hosts["cloud"])  # fmt: skip
        procs.append(viewer)
        listener = cs.script_in(hosts["cloud"], CLOUD_LISTEN, stdin=True)
        assert listener.stdout.readline().strip() == "ready"
        assert wait_for(lambda: "viewer subscribed" in viewer.log(), timeout=60), viewer.log()
        for site in SITES:
            host_cfg = str(client_file(tmp_path, pkis[site], "host"))
            clinics.append(cs.script_in(hosts[site], CLINIC, site, host_cfg, "50", "4", stdin=True))
        # Each clinic's health has crossed its WAN link: the cloud's subscriptions are in place.
        seen = {listener.stdout.readline().split()[-1] for _ in (*SITES, "cloud")}
        assert set(SITES) <= seen, seen
        for c in clinics:
            c.stdin.write("go\n")
            c.stdin.flush()
        sent = {
            site: json.loads(c.stdout.readline()) for site, c in zip(SITES, clinics, strict=True)
        }

        # Every site at once from the cloud: the clinics' services, their archive senders
        # (each file confirmed) and the cloud's own receiver.
        def status() -> subprocess.CompletedProcess:
            return cs.cli_in(hosts["cloud"], "status", "--all-sites", *zen)

        def all_well() -> bool:
            out = status()
            return (
                out.returncode == 0
                and out.stdout.count("0 files waiting") == 2
                and (out.stdout.count("1 confirmed") == 2)
            )

        assert wait_for(all_well, timeout=90, interval=0.5), status().stdout + procs[-3].log()
        shown = status().stdout
        out, _ = listener.communicate("done\n", timeout=60)
        got = json.loads(out.strip().splitlines()[-1])
        viewer.proc.send_signal(signal.SIGINT)
        viewer.proc.wait(timeout=60)
    finally:
        for c in [*clinics, listener]:
            if c is not None and c.poll() is None:
                c.kill()
        cs.stop_all(procs)

    for site in SITES:
        assert sent[site] == {"joint": 200, "raw": 200, "unit": 4, "analytics": 4}
        mirrored = got.get(f"kinestream/{site}/data/joint/0", 0)
        assert 10 <= mirrored <= 5 * 4 + 3, (site, mirrored)  # 5 Hz on the WAN, not 50 Hz
        assert got.get(f"kinestream/{site}/bed/bed-1/analytics", 0) == 4
    # Raw unit data: none of clinic-a's crossed; clinic-b's router was told to send it.
    assert got.get("kinestream/clinic-a/data/raw/0", 0) == 0, got
    assert got.get("kinestream/clinic-a/unit/u1", 0) == 0, got
    assert got.get("kinestream/clinic-b/data/raw/0", 0) == 200, got
    assert got.get("kinestream/clinic-b/unit/u1", 0) == 4, got
    # `kinestream status --all-sites` on the cloud
    for site in (*SITES, "cloud"):
        assert f"site {site}:" in shown, shown
    assert shown.count("archive     0    0 files waiting for the cloud (0.0 MB), 1 confirmed") == 2
    assert "cloud       cloud 2 archived" in shown, shown
    assert shown.strip().endswith("ok"), shown
    # `kinestream view --all-sites` on the cloud: both sites' bed-1, their angles and ROM
    assert "beds: clinic-a/bed-1, clinic-b/bed-1" in viewer.log() or (
        "beds: clinic-b/bed-1, clinic-a/bed-1" in viewer.log()
    ), viewer.log()
    from tests.unit.test_viewer import rrd_stats

    ents = rrd_stats(rrd)
    for site in SITES:
        assert ents.get(f"/clinic/{site}/bed-1/angles/right_elbow_flexion_deg", 0) >= 1, ents
        assert ents.get(f"/clinic/{site}/bed-1/analytics", 0) >= 1, ents
