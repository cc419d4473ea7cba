"""The archive over TLS between separate hosts, with the WAN failing: the cloud and two clinics
each in its own network namespace (veth links shaped to 100 kB/s, as in test_cloud_netns.py),
every clinic's router the example one (`docs/zenoh/router-acl.example.json5`: mutual TLS, the
per-role ACL) with its own CA and certificates from `docs/zenoh/make-certs.sh`, each sender a
client with the example client file and its site's `archive` certificate, the cloud's router
linked to every clinic with that clinic's `cloud` certificate given per endpoint.

Clinic-a's WAN is its veth link, taken down in the middle of a transfer; clinic-b's WAN runs
through a delaying TCP proxy on the cloud's host (benchmarks.cloud.Link), whose connection is
dropped in the middle of a transfer too. While clinic-a is cut off the cloud's receiver is
killed and restarted; then the link comes back. Every session is archived once, byte for byte,
catalogued and confirmed, and the TLS sessions between the routers were made anew."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from benchmarks.cloud import write_session
from tests.conftest import wait_for
from tests.integration import cloud_support as cs
from tests.integration.cloud_support import SITES, T0, Proc, confirmed, parts, sha256_of
from tests.integration.test_access_control import client_file

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
hosts = cs.hosts  # the namespaces fixture: cloud, clinic-a, clinic-b and their veth links

# The emulated WAN of clinic-b: a TCP proxy on the cloud's host in front of clinic-b's router
# (another host), every piece held `delay` s; stdin: "cut" drops its connections and refuses
# new ones, "restore" lets them in, "stats" prints what it forwarded.
PROXY = """
import json, sys
from benchmarks.cloud import Link
host, port, delay, rate = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
link = Link(target_port=port, rate_bytes_s=rate, delay_s=delay)
link.target = (host, port)
print(link.port, flush=True)
for line in sys.stdin:
    cmd = line.strip()
    if cmd == "cut":
        link.cut()
    elif cmd == "restore":
        link.restore()
    print(json.dumps({"forwarded": link.forwarded, "connections": link.connections}), flush=True)
link.close()
"""

# On the cloud's host: the cloud router's sessions from its admin space, one JSON line per line
# read from stdin ({peer zid: [its links' local ends]}).
ADMIN = """
import json, sys
from runtime.transport import ZenohSettings, open_session
s = open_session(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], listen=[]))
for line in sys.stdin:
    out = {}
    for r in s.get(f"@/{sys.argv[1]}/router", timeout=5):
        if r.ok is not None:
            for sess in json.loads(r.ok.payload.to_bytes()).get("sessions", []):
                out[sess["peer"]] = [f"{k['src']} -> {k['dst']}" for k in sess.get("links", [])]
    print(json.dumps(out), flush=True)
s.close()
"""


def test_tls_wan_link_down_proxy_drop_and_cloud_restart(hosts, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    logs = tmp_path / "logs"
    logs.mkdir()
    archive = tmp_path / "archive"
    data = {s: tmp_path / s for s in SITES}
    files: dict[str, list[Path]] = {s: [] for s in SITES}
    pkis: dict[str, Path] = {}
    cfgs: dict[str, Path] = {}
    for i, site in enumerate(SITES, 1):
        # the router's names: its host for its own clients, its WAN address, and 127.0.0.1
        # for the cloud's end of clinic-b's proxy
        pki = pkis[site] = cs.clinic_pki(tmp_path, i, site, "127.0.0.1")
        cfgs[site] = cs.clinic_router_config(tmp_path, pki, site)
        for b in (1, 2, 3):
            files[site].append(write_session(
                data[site], site=site, bed=f"bed-{b}", patient=f"p-{i}{b}",
                start_ns=T0 + (i * 3 + b) * 3600 * 10**9, seconds=40, rom_deg=50 + 10 * b,
                seed=i * 10 + b,
            ))  # fmt: skip
    every = [f for s in SITES for f in files[s]]
    procs: list[Proc] = []
    proxy = admin = None
    t_up = None
    try:
        proxy = cs.script_in(
            hosts["cloud"], PROXY, cs.clinic_addr(2), "7447", "0.02", "200000", stdin=True
        )
        proxy_port = int(proxy.stdout.readline())

        def proxy_do(cmd: str) -> dict:
            proxy.stdin.write(cmd + "\n")
            proxy.stdin.flush()
            return json.loads(proxy.stdout.readline())

        cloud_cfg = cs.cloud_router_config(
            tmp_path,
            [
                cs.tls_endpoint(pkis["clinic-a"], f"{cs.clinic_addr(1)}:7447"),
                cs.tls_endpoint(pkis["clinic-b"], f"127.0.0.1:{proxy_port}"),
            ],
            adminspace={"enabled": True, "permissions": {"read": True, "write": False}},
        )
        cs.tls_routers(procs, hosts, logs, cfgs, cloud_cfg)
        zid = {
            name: p.log().split("zenoh router ", 1)[1].split()[0]
            for name, p in zip((*SITES, "cloud"), procs, strict=True)
        }
        admin = cs.script_in(hosts["cloud"], ADMIN, zid["cloud"], stdin=True)

        def sessions() -> dict[str, list[str]]:
            admin.stdin.write("?\n")
            admin.stdin.flush()
            return json.loads(admin.stdout.readline())

        # the cloud's router has a TLS session with each clinic's router
        assert wait_for(lambda: {zid[s] for s in SITES} <= set(sessions()), timeout=60), sessions()
        first = sessions()
        assert all(" -> tls/" in ln for s in SITES for ln in first[zid[s]]), first
        assert first[zid["clinic-a"]][0].endswith("-> tls/10.237.1.2:7447"), first
        assert first[zid["clinic-b"]][0].endswith(f"-> tls/127.0.0.1:{proxy_port}"), first
        for site in SITES:
            client = client_file(tmp_path, pkis[site], "archive")
            procs.append(cs.tls_sender(hosts, logs, site, data[site], client, "--offer-every", "2"))
        cloud_args = [
            "cloud", "--archive", str(archive), "--mode", "client",
            "--connect", "tcp/127.0.0.1:7447", "--poll-every", "0.5", "--chunk-bytes", "8192",
            "--query-timeout", "3", "--site", "clinic-a", "--site", "clinic-b",
        ]  # fmt: skip
        cloud = Proc(logs / "cloud.log", cloud_args, ns=hosts["cloud"])
        procs.append(cloud)

        # 1. both WANs fail in the middle of a transfer: clinic-a's link goes down, clinic-b's
        # proxy drops its connection and refuses new ones for a while
        assert wait_for(
            lambda: parts(archive, "clinic-a") and parts(archive, "clinic-b"), timeout=120
        ), cloud.log()
        proxy_do("cut")
        cs.set_wan(hosts, 1, "down")
        t_down = time.monotonic()
        # until the cloud gives clinic-b's transfer up (the part stays), then the proxy is back
        assert wait_for(lambda: "not yet: clinic-b" in cloud.log(), timeout=60), cloud.log()
        b_cut = parts(archive, "clinic-b")
        proxy_do("restore")
        assert wait_for(lambda: confirmed(files["clinic-b"]), timeout=150), cloud.log()
        assert not confirmed(files["clinic-a"])

        # 2. clinic-a is still cut off: the cloud gives up its transfer, and its receiver is
        # killed and started again
        assert wait_for(lambda: "not yet: clinic-a" in cloud.log(), timeout=60), cloud.log()
        cloud.kill()
        a_cut = parts(archive, "clinic-a")
        assert a_cut, "clinic-a's transfer was to be cut in the middle"
        size_of = {f.stem: f.stat().st_size for f in every}
        assert any(0 < n < size_of[p.name.split(".")[0]] for p, n in a_cut.items()), a_cut
        cloud = Proc(logs / "cloud-2.log", cloud_args, ns=hosts["cloud"])
        procs.append(cloud)
        assert wait_for(lambda: "archiving into" in cloud.log(), timeout=60), cloud.log()
        # down longer than Zenoh's lease: the routers' TLS session to clinic-a is gone
        assert wait_for(lambda: zid["clinic-a"] not in sessions(), timeout=60), sessions()

        # 3. the link comes back: the cloud's router makes its TLS session to clinic-a anew
        cs.set_wan(hosts, 1, "up")
        t_up = time.monotonic()
        down_s = t_up - t_down
        # ... and is made anew (another connection: a new local end)
        assert wait_for(lambda: zid["clinic-a"] in sessions(), timeout=60), sessions()
        relinked_s = time.monotonic() - t_up
        again = sessions()[zid["clinic-a"]]
        assert again[0].endswith("-> tls/10.237.1.2:7447") and again != first[zid["clinic-a"]]
        assert wait_for(lambda: confirmed(files["clinic-a"]), timeout=150), cloud.log()
        catch_up_s = time.monotonic() - t_up
        proxied = proxy_do("stats")
    finally:
        cs.stop_all(procs)
        for helper in (admin, proxy):
            if helper is not None and helper.poll() is None:
                helper.stdin.close()
                try:
                    helper.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    helper.kill()

    left_kb = sum(size_of[p.name.split(".")[0]] - n for p, n in a_cut.items()) / 1e3
    print(
        f"\nclinic-a link down {down_s:.1f} s; up -> TLS session between the routers again "
        f"in {relinked_s:.1f} s, "
        f"every clinic-a session archived in {catch_up_s:.1f} s ({left_kb:.0f} kB were left, "
        f"receiver restarted meanwhile); clinic-b through the proxy: "
        f"{proxied['forwarded'] / 1e3:.0f} kB forwarded over {proxied['connections']} TLS "
        "connections"
    )
    # clinic-b's router link was made anew through the proxy after the drop, and its files
    # crossed it (nothing around it: shared memory is off)
    assert proxied["connections"] >= 2, proxied
    b_bytes = sum(size_of[f.stem] for f in files["clinic-b"])
    assert proxied["forwarded"] > b_bytes, (proxied, b_bytes)
    # resumed, not started over: each cut transfer went on at its part's length
    log = (logs / "cloud.log").read_text() + (logs / "cloud-2.log").read_text()
    lines = cs.resumes(log)
    for cut in (a_cut, b_cut):
        assert any(cs.resumed(lines, p, n) for p, n in cut.items()), (cut, lines)
    # every session once, byte for byte (SHA-256), catalogued and confirmed
    stored = cs.catalogued(archive, with_motions=True)
    assert len(stored) == len({s.row.key for s in stored}) == len(every) == 6
    by_id = {s.row.session_id: s for s in stored}
    assert sorted(by_id) == sorted(f.stem for f in every)
    for f in every:
        s = by_id[f.stem]
        site, bed = f.parent.parent.name, f.parent.name
        assert (s.row.site, s.row.bed) == (site, bed)
        assert s.archive_path == f"{site}/{bed}/{f.name}"
        assert sorted(p.name for p in (archive / site / bed).iterdir()) == [f.name]
        assert sha256_of(archive / s.archive_path) == sha256_of(f) == s.row.sha256
        assert s.row.file_size == f.stat().st_size
        assert json.loads(Path(f"{f}.archived").read_text())["sha256"] == s.row.sha256
        flex = next(m.rom_deg for m in s.row.motions if m.column.endswith("flexion_deg"))
        assert flex == 50 + 10 * int(bed.removeprefix("bed-"))
    assert not list((archive / ".partial").rglob("*.part"))
