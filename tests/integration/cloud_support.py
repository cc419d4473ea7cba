"""What the cloud's integration tests (test_cloud*.py) share: `kinestream` processes logging to
files, on this host or in a network namespace; the namespaces of the cloud and two clinics with
their WAN links (the `hosts` fixture); each clinic's certificates and the routers' files; and
the checks on an archive (resumed transfers, files whole in the catalogue)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

import pytest

from services.catalogue.db import Catalogue
from services.catalogue.query import parse_time_ns
from tests.conftest import ROOT, wait_for
from tests.integration.test_access_control import EXAMPLES

SITES = ("clinic-a", "clinic-b")
T0 = parse_time_ns("2026-12-01T08:00")


def cloud_addr(i: int) -> str:
    """The cloud's end of clinic i's WAN link (`hosts`)."""
    return f"10.237.{i}.1"


def clinic_addr(i: int) -> str:
    """Clinic i's end of its WAN link (`hosts`)."""
    return f"10.237.{i}.2"


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=30)


def set_wan(hosts: dict[str, str], i: int, state: str) -> None:
    """Clinic i's WAN link `state` ("down" or "up"), at the cloud's end."""
    ip("-n", hosts["cloud"], "link", "set", f"{hosts['tag']}c{i}", state)


@pytest.fixture
def hosts():
    """{name: namespace} for cloud, clinic-a, clinic-b (and "tag", the links' name prefix);
    clinic i reaches the cloud at cloud_addr(i) over veth pair i (its own end clinic_addr(i),
    device <tag>s<i>; the cloud's <tag>c<i>), shaped to 100 kB/s each way with tbf (this
    kernel has no netem)."""
    if shutil.which("ip") is None or shutil.which("tc") is None:
        pytest.skip("iproute2 (ip, tc) is needed for network namespaces")
    tag = f"ks{os.getpid() % 100000}"
    ns = {h: f"{tag}-{h}" for h in ("cloud", *SITES)}
    made: list[str] = []
    try:
        for n in ns.values():
            try:
                ip("netns", "add", n)
            except subprocess.CalledProcessError as err:
                pytest.skip(f"cannot create a network namespace (root needed): {err.stderr}")
            made.append(n)
            ip("-n", n, "link", "set", "lo", "up")
        for i, site in enumerate(SITES, 1):
            c, s = f"{tag}c{i}", f"{tag}s{i}"
            ip("link", "add", c, "type", "veth", "peer", "name", s)
            ip("link", "set", c, "netns", ns["cloud"])
            ip("link", "set", s, "netns", ns[site])
            ip("-n", ns["cloud"], "addr", "add", f"{cloud_addr(i)}/24", "dev", c)
            ip("-n", ns[site], "addr", "add", f"{clinic_addr(i)}/24", "dev", s)
            ip("-n", ns["cloud"], "link", "set", c, "up")
            ip("-n", ns[site], "link", "set", s, "up")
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


def _in(ns: str | None) -> list[str]:
    return ["ip", "netns", "exec", ns] if ns else []


class Proc:
    """One `kinestream <args>` process, in network namespace `ns` if given, its output in the
    file `log` (no pipe to fill); `start` again after `kill` or `stop` (the log goes on)."""

    def __init__(self, log: Path, args: list[str], *, ns: str | None = None) -> None:
        self.log_path, self.args, self.ns = log, args, ns
        self.start()

    def start(self) -> None:
        with open(self.log_path, "a") as f:
            self.proc = subprocess.Popen(
                [*_in(self.ns), sys.executable, "-m", "services.cli", *self.args],
                cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                env=dict(os.environ, PYTHONUNBUFFERED="1"),
            )  # fmt: skip

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self, timeout: float = 40) -> None:
        """SIGINT and wait; one that has not exited within `timeout` s is killed, and fails."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"did not stop within {timeout:.0f} s of SIGINT") from None


def stop_all(procs: Iterable[Proc], *, timeout: float = 40) -> None:
    """SIGINT to each, the last started first, then each waited for (killed after `timeout`)."""
    procs = list(procs)[::-1]
    for p in procs:
        if p.proc.poll() is None:
            p.proc.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.proc.kill()


def wait_listening(procs: Iterable[Proc], *, timeout: float = 30) -> None:
    """Until every router of `procs` listens (clients and peers then connect at once)."""
    for p in procs:
        assert wait_for(lambda p=p: "listening on" in p.log(), timeout=timeout), p.log()


def cli_in(ns: str, *args: str, timeout: float = 90) -> subprocess.CompletedProcess:
    """`kinestream <args>` to completion in namespace `ns`, its output captured."""
    return subprocess.run(
        [*_in(ns), sys.executable, "-m", "services.cli", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def script_in(ns: str, script: str, *args: str, stdin: bool = False) -> subprocess.Popen:
    """`python -c script args` in namespace `ns`, reading its stdout (and writing its stdin)."""
    return subprocess.Popen(
        [*_in(ns), sys.executable, "-c", script, *args], cwd=ROOT,
        stdin=subprocess.PIPE if stdin else None, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip


# --- TLS: each clinic's certificates and the routers' files --------------------------------------
def clinic_pki(tmp_path: Path, i: int, site: str, *names: str) -> Path:
    """Clinic i's CA and certificates (docs/zenoh/make-certs.sh) for its router's names
    localhost, its WAN address and `names`."""
    pki = tmp_path / f"pki-{site}"
    done = subprocess.run(
        ["sh", str(EXAMPLES / "make-certs.sh"), str(pki), site, "localhost", clinic_addr(i),
         *names],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return pki


def tls_endpoint(pki: Path, addr: str) -> str:
    """The cloud router's endpoint towards a clinic router at `addr` (host:port), logging in
    with that clinic's `cloud` certificate."""
    c = pki / "cloud"
    return (
        f"tls/{addr}#root_ca_certificate_file={c}/ca.pem;"
        f"connect_certificate_file={c}/client.pem;connect_private_key_file={c}/client-key.pem;"
        "enable_mtls=true"
    )


def cloud_router_config(tmp_path: Path, connect: list[str], **more: object) -> Path:
    """The cloud's router file: listening on its host's loopback, linked to `connect`, no
    shared memory; `more` are more top-level settings."""
    cfg = tmp_path / "cloud-router.json5"
    cfg.write_text(json.dumps({
        "mode": "router",
        "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
        "connect": {"endpoints": connect},
        "transport": {"shared_memory": {"enabled": False}},
        **more,
    }))  # fmt: skip
    return cfg


def clinic_router_config(
    tmp_path: Path, pki: Path, site: str, *, wan_dev: str | None = None, raw: bool = False
) -> Path:
    """docs/zenoh/router-acl.example.json5 for `site` (its rules renamed, as the file says),
    this site's certificates and shared memory off; with `wan_dev` the live mirror's
    downsampling (docs/cloud.md) on that interface; with `raw` the example's setting that sends
    the cloud raw unit data too (`cloud-deliver-raw` in the cloud's policy)."""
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


def tls_routers(
    procs: list[Proc], hosts: dict[str, str], logs: Path, clinics: dict[str, Path], cloud: Path
) -> None:
    """Each clinic's router on its host with its file (`clinics`), the cloud's on the cloud's
    host with `cloud`, appended to `procs` (clinics first, in SITES order); returns once all
    listen."""
    start = len(procs)
    for name, cfg in [*((s, clinics[s]) for s in SITES), ("cloud", cloud)]:
        procs.append(Proc(logs / f"{name}-router.log", ["router", "--zenoh-config", str(cfg)],
                          ns=hosts[name]))  # fmt: skip
    wait_listening(procs[start:])


def tls_sender(hosts, logs: Path, site: str, data: Path, client: Path, *more: str) -> Proc:
    """`kinestream archive` on `site`'s host, a client of its router over TLS with the client
    file `client`; `more` are more flags."""
    return Proc(logs / f"{site}-archive.log", [
        "archive", "--site", site, "--data-dir", str(data), "--mode", "client",
        "--connect", "tls/localhost:7447", "--zenoh-config", str(client), "--scan-every", "0.5",
        *more,
    ], ns=hosts[site])  # fmt: skip


# --- checks on an archive ------------------------------------------------------------------------
def sha256_of(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def parts(archive: Path, site: str) -> dict[Path, int]:
    """The cloud's partial files of `site` that hold bytes: path -> their size."""
    out = {}
    for p in (archive / ".partial" / site).glob("*/*.part"):
        try:
            n = p.stat().st_size
        except FileNotFoundError:  # filed away meanwhile
            continue
        if n > 0:
            out[p] = n
    return out


def resumes(log: str) -> list[str]:
    """The cloud's log lines of transfers that went on from a partial file."""
    return [ln for ln in log.splitlines() if "resuming at" in ln]


def resumed(lines: list[str], part: Path, n: int) -> bool:
    """Whether the transfer of `part` went on at its length `n` (resumed, not started over)."""
    return any(f"{part.name.split('.')[0]}: resuming at {n} of" in ln for ln in lines)


def confirmed(files: Iterable[Path]) -> bool:
    """Whether the cloud confirmed every one of `files` to its clinic."""
    return all(Path(f"{f}.archived").exists() for f in files)


def catalogued(archive: Path, **query: object) -> list:
    """What the archive's catalogue holds (`Catalogue.query(**query)`)."""
    with Catalogue(f"sqlite:///{archive / 'catalogue.sqlite'}") as cat:
        return cat.query(**query)


def assert_archived_whole(archive: Path, files: list[Path]) -> None:
    """Every one of `files` catalogued, its copy in the archive byte for byte, its SHA-256 the
    catalogue's and the confirmation's; nothing else catalogued."""
    stored = {s.row.session_id: s for s in catalogued(archive)}
    assert sorted(stored) == sorted(f.stem for f in files)
    for f in files:
        s = stored[f.stem]
        assert (archive / s.archive_path).read_bytes() == f.read_bytes()
        sha = sha256_of(f)
        assert s.row.sha256 == sha == json.loads(Path(f"{f}.archived").read_text())["sha256"]
