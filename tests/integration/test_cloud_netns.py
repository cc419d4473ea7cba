"""The archive between real separate hosts: the cloud and two clinics each in its own network
namespace, every clinic's router linked to the cloud's router by its own veth pair (the WAN,
shaped to 100 kB/s with tbf: this kernel has no netem). Each host runs what a deployment runs,
with the same command lines: its router on port 7447 and its service as a client of it.
Clinic-a's WAN link is taken down in the middle of a transfer and brought up again."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.cloud import no_shm_config, write_session
from services.catalogue.db import Catalogue
from services.catalogue.query import parse_time_ns
from tests.conftest import ROOT, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
SITES = ("clinic-a", "clinic-b")
T0 = parse_time_ns("2026-12-01T08:00")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


@pytest.fixture
def hosts():
    """{name: namespace} for cloud, clinic-a, clinic-b; clinic i reaches the cloud at
    10.237.i.1 over veth pair i (its own end 10.237.i.2)."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        pytest.skip("iproute2 (ip, tc) is needed for network namespaces")
    tag = f"ks{os.getpid() % 100000}"
    ns = {h: f"{tag}-{h}" for h in ("cloud", *SITES)}
    made: list[str] = []
    try:
        for n in ns.values():
            try:
                _ip("netns", "add", n)
            except subprocess.CalledProcessError as err:
                pytest.skip(f"cannot create a network namespace (root needed): {err.stderr}")
            made.append(n)
            _ip("-n", n, "link", "set", "lo", "up")
        for i, site in enumerate(SITES, 1):
            c, s = f"{tag}c{i}", f"{tag}s{i}"
            _ip("link", "add", c, "type", "veth", "peer", "name", s)
            _ip("link", "set", c, "netns", ns["cloud"])
            _ip("link", "set", s, "netns", ns[site])
            _ip("-n", ns["cloud"], "addr", "add", f"10.237.{i}.1/24", "dev", c)
            _ip("-n", ns[site], "addr", "add", f"10.237.{i}.2/24", "dev", s)
            _ip("-n", ns["cloud"], "link", "set", c, "up")
            _ip("-n", ns[site], "link", "set", s, "up")
            for n, dev in ((ns["cloud"], c), (ns[site], s)):  # a slow WAN, both ways
                subprocess.run(
                    ["ip", "netns", "exec", n, "tc", "qdisc", "add", "dev", dev, "root", "tbf",
                     "rate", "800kbit", "burst", "16kb", "latency", "400ms"],
                    check=True, capture_output=True, timeout=30,
                )  # fmt: skip
        yield {**ns, "tag": tag}
    finally:
        for n in made:
            subprocess.run(["ip", "netns", "del", n], capture_output=True, timeout=30)


class Proc:
    def __init__(self, ns: str, log: Path, args: list[str]):
        self.log_path = log
        with open(log, "a") as f:
            self.proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, sys.executable, "-m", "services.cli", *args],
                cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )  # fmt: skip

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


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
    shm = ["--zenoh-config", str(no_shm_config(tmp_path))]
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447", *shm]
    try:
        cloud_router = Proc(hosts["cloud"], logs / "cloud-router.log",
                            ["router", "--listen", "tcp/0.0.0.0:7447", *shm])  # fmt: skip
        procs.append(cloud_router)
        for i, site in enumerate(SITES, 1):
            procs.append(Proc(hosts[site], logs / f"{site}-router.log", [
                "router", "--listen", "tcp/127.0.0.1:7447", "--connect", f"tcp/10.237.{i}.1:7447",
                *shm,
            ]))  # fmt: skip
        for p in procs:
            assert wait_for(lambda p=p: "listening on" in p.log(), timeout=30), p.log()
        for site in SITES:
            procs.append(Proc(hosts[site], logs / f"{site}-archive.log", [
                "archive", "--site", site, "--data-dir", str(data[site]), *zen,
                "--scan-every", "0.5", "--offer-every", "2",
            ]))  # fmt: skip
        cloud = Proc(hosts["cloud"], logs / "cloud.log", [
            "cloud", "--archive", str(archive), *zen, "--poll-every", "0.5",
            "--chunk-bytes", "8192", "--query-timeout", "3",
        ])  # fmt: skip
        procs.append(cloud)

        part_dir = archive / ".partial" / "clinic-a"
        assert wait_for(
            lambda: any(p.stat().st_size > 0 for p in part_dir.glob("*/*.part")), timeout=90
        ), cloud.log()
        _ip("-n", hosts["cloud"], "link", "set", f"{hosts['tag']}c1", "down")  # the WAN drops
        b_files = [f for f in files if f.parent.parent.name == "clinic-b"]
        a_files = [f for f in files if f.parent.parent.name == "clinic-a"]
        assert wait_for(
            lambda: all(Path(f"{f}.archived").exists() for f in b_files), timeout=120
        ), cloud.log()
        assert not all(Path(f"{f}.archived").exists() for f in a_files)
        # down for longer than a chunk may take: the cloud gives that transfer up (the part stays)
        assert wait_for(lambda: "not yet: clinic-a" in cloud.log(), timeout=60), cloud.log()
        _ip("-n", hosts["cloud"], "link", "set", f"{hosts['tag']}c1", "up")
        assert wait_for(
            lambda: all(Path(f"{f}.archived").exists() for f in a_files), timeout=150
        ), cloud.log()
    finally:
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.proc.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.proc.kill()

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
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        stored = {s.row.session_id: s for s in cat.query()}
    assert sorted(stored) == sorted(f.stem for f in files)
    for f in files:
        s = stored[f.stem]
        assert (archive / s.archive_path).read_bytes() == f.read_bytes()
        sha = hashlib.sha256(f.read_bytes()).hexdigest()
        assert s.row.sha256 == sha == json.loads(Path(f"{f}.archived").read_text())["sha256"]


# --- the live mirror: what a clinic's router lets through to the cloud, and how often -------------
PUBLISH = """
import json, sys, time
import zenoh
from schemas import keys
from runtime.transport import ZenohSettings, open_session
site, hz, seconds = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
joint = s.declare_publisher(keys.data(site, "joint", "0"))
raw = s.declare_publisher(keys.data(site, "raw", "0"))
local = []
sub = s.declare_subscriber(keys.data_any(site, "joint"), lambda x: local.append(1))
deadline = time.monotonic() + 60
while not joint.matching_status.matching and time.monotonic() < deadline:
    time.sleep(0.05)  # until the cloud's subscription has crossed the WAN
time.sleep(0.5)
n = int(hz * seconds)
t0 = time.monotonic()
for i in range(n):
    joint.put(b"J" * 400)
    raw.put(b"R" * 400)
    if i % int(hz) == 0:
        s.put(keys.bed_analytics(site, "bed-1"), json.dumps({"i": i}).encode())
    time.sleep(max(0.0, t0 + (i + 1) / hz - time.monotonic()))
time.sleep(1.0)
print(json.dumps({"published": n, "analytics": (n + int(hz) - 1) // int(hz), "local": len(local)}))
s.close()
"""

LISTEN = """
import json, sys, time, collections
from runtime.transport import ZenohSettings, open_session
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
got = collections.Counter()
subs = [s.declare_subscriber(k, lambda x: got.update([str(x.key_expr)]))
        for k in ("kinestream/*/data/joint/*", "kinestream/*/bed/*/analytics")]
print("ready", flush=True)
sys.stdin.readline()
print(json.dumps(dict(got)), flush=True)
s.close()
"""


def test_live_mirror_is_downsampled_on_the_wan_only(hosts, tmp_path):
    """Each clinic's router downsamples joint bundles to 5 Hz on its WAN interface only (Zenoh's
    downsampling interceptor): the cloud sees both sites' joint angles at 5 Hz and every
    analytics message; the clinic's own subscribers keep the full 50 Hz."""
    logs = tmp_path / "logs"
    logs.mkdir()
    shm = ["--zenoh-config", str(no_shm_config(tmp_path))]
    procs: list[Proc] = []
    listener = None
    try:
        procs.append(Proc(hosts["cloud"], logs / "cloud-router.log",
                          ["router", "--listen", "tcp/0.0.0.0:7447", *shm]))  # fmt: skip
        for i, site in enumerate(SITES, 1):
            cfg = tmp_path / f"{site}-router.json5"
            cfg.write_text(json.dumps({
                "transport": {"shared_memory": {"enabled": False}},
                "downsampling": [{
                    "id": "wan", "interfaces": [f"{hosts['tag']}s{i}"], "flows": ["egress"],
                    "messages": ["put"],
                    "rules": [{"key_expr": "kinestream/*/data/joint/*", "freq": 5.0}],
                }],
            }))  # fmt: skip
            procs.append(Proc(hosts[site], logs / f"{site}-router.log", [
                "router", "--listen", "tcp/127.0.0.1:7447", "--connect", f"tcp/10.237.{i}.1:7447",
                "--zenoh-config", str(cfg),
            ]))  # fmt: skip
        for p in procs:
            assert wait_for(lambda p=p: "listening on" in p.log(), timeout=30), p.log()
        listener = subprocess.Popen(
            ["ip", "netns", "exec", hosts["cloud"], sys.executable, "-c", LISTEN], cwd=ROOT,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert listener.stdout.readline().strip() == "ready"
        pubs = [
            subprocess.Popen(
                ["ip", "netns", "exec", hosts[site], sys.executable, "-c", PUBLISH,
                 site, "50", "4"],
                cwd=ROOT, stdout=subprocess.PIPE, text=True,
            )
            for site in SITES
        ]  # fmt: skip
        sent = [json.loads(p.communicate(timeout=120)[0].strip().splitlines()[-1]) for p in pubs]
        out, _ = listener.communicate("done\n", timeout=60)
        got = json.loads(out.strip().splitlines()[-1])
    finally:
        if listener is not None and listener.poll() is None:
            listener.kill()
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.proc.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.proc.kill()
    for site, s in zip(SITES, sent, strict=True):
        assert s["published"] == 200 and s["local"] == 200  # the clinic keeps the full rate
        mirrored = got.get(f"kinestream/{site}/data/joint/0", 0)
        assert 10 <= mirrored <= 5 * 4 + 3, (site, mirrored)  # 5 Hz for 4 s, not 50 Hz
        assert got.get(f"kinestream/{site}/bed/bed-1/analytics", 0) == s["analytics"] == 4


# --- TLS on the WAN links -----------------------------------------------------------------------
def _clinic_router_config(
    tmp_path: Path, pki: Path, site: str, *, wan_dev: str | None = None, raw: bool = False
) -> Path:
    """docs/zenoh/router-acl.example.json5 for `site` (its rules renamed, as the file says),
    this site's certificates and shared memory off; with `wan_dev` the live mirror's
    downsampling (docs/cloud.md) on that interface; with `raw` the example's setting that sends
    the cloud raw unit data too (`cloud-deliver-raw` in the cloud's policy)."""
    from tests.integration.test_access_control import EXAMPLES

    text = (EXAMPLES / "router-acl.example.json5").read_text()
    assert "transport: {\n" in text and '  mode: "router",\n' in text
    text = text.replace(
        "transport: {\n", "transport: {\n    shared_memory: { enabled: false },\n", 1
    )
    if wan_dev is not None:
        rules = [
            {"key_expr": k, "freq": 5.0}
            for k in ("kinestream/*/data/joint/*", "kinestream/*/data/segment/*")
        ]
        mirror = [{"id": "wan", "interfaces": [wan_dev], "flows": ["egress"],
                   "messages": ["put"], "rules": rules}]  # fmt: skip
        text = text.replace(
            '  mode: "router",\n', f'  mode: "router",\n  downsampling: {json.dumps(mirror)},\n', 1
        )
    if raw:
        anchor = '        rules: [\n          "cloud-read",\n'
        assert text.count(anchor) == 1
        text = text.replace(anchor, anchor + '          "cloud-deliver-raw",\n')
    text = text.replace("/etc/kinestream/tls/", f"{pki}/").replace("clinic-a", site)
    cfg = tmp_path / f"{site}-router.json5"
    cfg.write_text(text)
    return cfg


def test_archive_over_tls_wan_links_between_routers(hosts, tmp_path):
    """Each clinic's router is the example one (mutual TLS, the per-role ACL) on its own host;
    the cloud's router links to every clinic's router over TLS with that clinic's `cloud`
    certificate (one per clinic CA, given per endpoint); the clinic's sender logs in with its
    `archive` certificate. Every file arrives whole, catalogued and confirmed."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    from tests.integration.test_access_control import EXAMPLES, client_file

    logs = tmp_path / "logs"
    logs.mkdir()
    archive = tmp_path / "archive"
    files, connect = [], []
    cfgs: dict[str, Path] = {}
    pkis: dict[str, Path] = {}
    for i, site in enumerate(SITES, 1):
        pki = pkis[site] = tmp_path / f"pki-{site}"
        done = subprocess.run(
            ["sh", str(EXAMPLES / "make-certs.sh"), str(pki), site, "localhost", f"10.237.{i}.2"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        cfgs[site] = _clinic_router_config(tmp_path, pki, site)
        c = pki / "cloud"
        connect.append(
            f"tls/10.237.{i}.2:7447#root_ca_certificate_file={c}/ca.pem;"
            f"connect_certificate_file={c}/client.pem;connect_private_key_file={c}/client-key.pem;"
            "enable_mtls=true"
        )
        for b in (1, 2):
            files.append(write_session(tmp_path / site, site=site, bed=f"bed-{b}",
                                       patient=f"p-{b}", start_ns=T0 + (i * 2 + b) * 10**12,
                                       seconds=20, seed=i * 10 + b))  # fmt: skip
    cloud_cfg = tmp_path / "cloud-router.json5"
    cloud_cfg.write_text(json.dumps({
        "mode": "router",
        "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
        "connect": {"endpoints": connect},
        "transport": {"shared_memory": {"enabled": False}},
    }))  # fmt: skip
    procs: list[Proc] = []
    try:
        for site in SITES:
            procs.append(Proc(hosts[site], logs / f"{site}-router.log",
                              ["router", "--zenoh-config", str(cfgs[site])]))  # fmt: skip
        procs.append(Proc(hosts["cloud"], logs / "cloud-router.log",
                          ["router", "--zenoh-config", str(cloud_cfg)]))  # fmt: skip
        for p in procs:
            assert wait_for(lambda p=p: "listening on" in p.log(), timeout=30), p.log()
        for site in SITES:
            procs.append(Proc(hosts[site], logs / f"{site}-archive.log", [
                "archive", "--site", site, "--data-dir", str(tmp_path / site), "--mode", "client",
                "--connect", "tls/localhost:7447",
                "--zenoh-config", str(client_file(tmp_path, pkis[site], "archive")),
                "--scan-every", "0.5",
            ]))  # fmt: skip
        cloud = Proc(hosts["cloud"], logs / "cloud.log", [
            "cloud", "--archive", str(archive), "--mode", "client",
            "--connect", "tcp/127.0.0.1:7447", "--poll-every", "0.5",
            "--site", "clinic-a", "--site", "clinic-b",
        ])  # fmt: skip
        procs.append(cloud)
        ok = wait_for(lambda: all(Path(f"{f}.archived").exists() for f in files), timeout=120)
        assert ok, "\n".join(p.log() for p in procs)
    finally:
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.proc.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.proc.kill()
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        stored = {s.row.session_id: s for s in cat.query()}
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
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", *sim, "--dry-run", "--write-config", str(cfg)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    logs = tmp_path / "logs"
    logs.mkdir()
    shm = ["--zenoh-config", str(no_shm_config(tmp_path))]
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447"]
    procs: list[Proc] = []

    def in_ns(host: str, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["ip", "netns", "exec", hosts[host], sys.executable, "-m", "services.cli", *args],
            cwd=ROOT, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip

    def status() -> subprocess.CompletedProcess:
        return in_ns("cloud", "status", "--site", site, *zen)

    try:
        procs.append(Proc(hosts["cloud"], logs / "cloud-router.log",
                          ["router", "--listen", "tcp/0.0.0.0:7447", *shm]))  # fmt: skip
        procs.append(Proc(hosts[site], logs / "clinic-router.log", [
            "router", "--listen", "tcp/127.0.0.1:7447", "--connect", "tcp/10.237.1.1:7447", *shm,
        ]))  # fmt: skip
        for p in procs:
            assert wait_for(lambda p=p: "listening on" in p.log(), timeout=30), p.log()
        procs.append(Proc(hosts[site], logs / "run.log",
                          ["run", "--config", str(cfg), "--data", str(data), *zen]))  # fmt: skip
        procs.append(Proc(hosts[site], logs / "archive.log", [
            "archive", "--config", str(cfg), "--data-dir", str(data), *zen, "--scan-every", "1",
        ]))  # fmt: skip
        cloud = Proc(hosts["cloud"], logs / "cloud.log",
                     ["cloud", "--archive", str(archive), *zen, "--poll-every", "1"])  # fmt: skip
        procs.append(cloud)
        assert wait_for(lambda: status().returncode == 0, timeout=90, interval=1.0), (
            status().stdout + procs[2].log()
        )
        done = in_ns(site, *sim, "--duration", "15", timeout=120)
        assert done.returncode == 0, done.stderr
        # the session closes when its data stops (idle timeout), then travels
        assert wait_for(lambda: list(data.rglob("*.mcap.archived")), timeout=120), (
            cloud.log() + procs[3].log()
        )
    finally:
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.proc.kill()
    [side] = list(data.rglob("*.mcap.archived"))
    f = side.with_name(side.name.removesuffix(".archived"))
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        [s] = cat.query(with_motions=True)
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
    from tests.integration.test_access_control import EXAMPLES, client_file

    logs = tmp_path / "logs"
    logs.mkdir()
    archive = tmp_path / "archive"
    connect, cfgs, pkis, files = [], {}, {}, []
    for i, site in enumerate(SITES, 1):
        pki = pkis[site] = tmp_path / f"pki-{site}"
        done = subprocess.run(
            ["sh", str(EXAMPLES / "make-certs.sh"), str(pki), site, "localhost", f"10.237.{i}.2"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        cfgs[site] = _clinic_router_config(
            tmp_path, pki, site, wan_dev=f"{hosts['tag']}s{i}", raw=site == "clinic-b"
        )
        c = pki / "cloud"
        connect.append(
            f"tls/10.237.{i}.2:7447#root_ca_certificate_file={c}/ca.pem;"
            f"connect_certificate_file={c}/client.pem;connect_private_key_file={c}/client-key.pem;"
            "enable_mtls=true"
        )
        files.append(write_session(tmp_path / site, site=site, bed="bed-1", patient=f"p-{i}",
                                   start_ns=T0 + i * 10**12, seconds=10, seed=i))  # fmt: skip
    cloud_cfg = tmp_path / "cloud-router.json5"
    cloud_cfg.write_text(json.dumps({
        "mode": "router",
        "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
        "connect": {"endpoints": connect},
        "transport": {"shared_memory": {"enabled": False}},
    }))  # fmt: skip
    zen = ["--mode", "client", "--connect", "tcp/127.0.0.1:7447"]
    rrd = tmp_path / "cloud.rrd"
    procs: list[Proc] = []
    listener = None
    clinics: list[subprocess.Popen] = []

    def in_cloud(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            ["ip", "netns", "exec", hosts["cloud"], sys.executable, "-m", "services.cli", *args],
            cwd=ROOT, capture_output=True, text=True, timeout=90,
        )  # fmt: skip

    try:
        for site in SITES:
            procs.append(Proc(hosts[site], logs / f"{site}-router.log",
                              ["router", "--zenoh-config", str(cfgs[site])]))  # fmt: skip
        procs.append(Proc(hosts["cloud"], logs / "cloud-router.log",
                          ["router", "--zenoh-config", str(cloud_cfg)]))  # fmt: skip
        for p in procs:
            assert wait_for(lambda p=p: "listening on" in p.log(), timeout=30), p.log()
        for site in SITES:
            procs.append(Proc(hosts[site], logs / f"{site}-archive.log", [
                "archive", "--site", site, "--data-dir", str(tmp_path / site), "--mode", "client",
                "--connect", "tls/localhost:7447",
                "--zenoh-config", str(client_file(tmp_path, pkis[site], "archive")),
                "--scan-every", "0.5",
            ]))  # fmt: skip
        procs.append(Proc(hosts["cloud"], logs / "cloud.log", [
            "cloud", "--archive", str(archive), *zen, "--poll-every", "0.5",
            "--site", "clinic-a", "--site", "clinic-b",
        ]))  # fmt: skip
        viewer = Proc(hosts["cloud"], logs / "view.log",
                      ["view", "--all-sites", "--save", str(rrd), *zen])  # fmt: skip
        procs.append(viewer)
        listener = subprocess.Popen(
            ["ip", "netns", "exec", hosts["cloud"], sys.executable, "-c", CLOUD_LISTEN],
            cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert listener.stdout.readline().strip() == "ready"
        assert wait_for(lambda: "viewer subscribed" in viewer.log(), timeout=60), viewer.log()
        for site in SITES:
            clinics.append(subprocess.Popen(
                ["ip", "netns", "exec", hosts[site], sys.executable, "-c", CLINIC, site,
                 str(client_file(tmp_path, pkis[site], "host")), "50", "4"],
                cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            ))  # fmt: skip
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
            return in_cloud("status", "--all-sites", *zen)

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
        for p in reversed(procs):
            if p.proc.poll() is None:
                p.proc.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.proc.wait(timeout=40)
            except subprocess.TimeoutExpired:
                p.proc.kill()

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
