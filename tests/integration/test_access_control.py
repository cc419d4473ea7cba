"""TLS and access control per site on a real router, with the example files of docs/zenoh/.

The key space puts the site first (`kinestream/<site>/...`), so one router rule per site is
enough: a clinic's services log in as that clinic and can use their own site's keys only; the
cloud aggregator reads every site; a wrong password, or a client that does not check the
router's certificate against the clinic's CA, does not get in.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from schemas import keys
from schemas.transport import ZenohSettings, open_session
from tests.conftest import ROOT, free_port, kinestream, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]
EXAMPLES = ROOT / "docs" / "zenoh"
USERS = {"clinic-a": "pw-a-7f3", "clinic-b": "pw-b-19c", "cloud": "pw-c-e42"}


class Inbox:
    def __init__(self, session, key_expr: str) -> None:
        self.lock = threading.Lock()
        self.got: list[tuple[str, bytes]] = []
        self.sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> set[bytes]:
        with self.lock:
            return {p for _, p in self.got}


def make_certificates(d: Path) -> None:
    """A CA, and a router certificate it signed for localhost (what docs/deployment.md does)."""

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    ssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca-key.pem",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=kinestream test CA",
    )
    ssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "router-key.pem",
        "-out",
        "router.csr",
        "-subj",
        "/CN=localhost",
    )
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost\n")
    ssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem",
        "-CAcreateserial", "-out", "router.pem", "-days", "2", "-extfile", "san.cnf")  # fmt: skip


@pytest.fixture
def router(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    make_certificates(tmp_path)
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    cfg = tmp_path / "router.json5"
    text = (EXAMPLES / "router-acl.example.json5").read_text()
    text = text.replace("/etc/kinestream/zenoh-users.txt", str(users))
    cfg.write_text(text.replace("/etc/kinestream/tls/", f"{tmp_path}/"))
    endpoint = f"tls/localhost:{free_port()}"
    proc = kinestream(["router", "--zenoh-config", str(cfg), "--listen", endpoint])
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening" in line, line + proc.stdout.read()
    yield endpoint
    out = stop(proc)
    assert proc.returncode == 0, out


def client(tmp_path, endpoint: str, user: str, password: str, *, ca: bool = True):
    text = (EXAMPLES / "client.example.json5").read_text()
    text = text.replace('"clinic-a"', f'"{user}"').replace('"change-me"', f'"{password}"')
    # Without the clinic's CA the client trusts only the system's: the router's certificate fails.
    text = text.replace("/etc/kinestream/tls/ca.pem", str(tmp_path / "ca.pem") if ca else "")
    if not ca:
        text = text.replace('link: { tls: { root_ca_certificate: "" } },', "")
    cfg = tmp_path / f"client-{user}-{password}-{ca}.json5"
    cfg.write_text(text)
    return open_session(
        ZenohSettings(mode="client", connect=[endpoint], listen=[], config_file=cfg)
    )


def test_each_site_uses_only_its_own_keys_and_the_cloud_reads_all(router, tmp_path) -> None:
    cloud = client(tmp_path, router, "cloud", USERS["cloud"])
    a = client(tmp_path, router, "clinic-a", USERS["clinic-a"])
    b = client(tmp_path, router, "clinic-b", USERS["clinic-b"])
    try:
        everything = Inbox(cloud, "kinestream/**")
        a_sees_b = Inbox(a, keys.site_all("clinic-b"))  # denied at the router
        b_sees_a = Inbox(b, keys.site_all("clinic-a"))
        a_own = Inbox(a, keys.site_all("clinic-a"))
        # The declarations have reached the router once a probe from a reaches the cloud.
        probe = keys.unit_imu("clinic-a", "probe", 0)

        def probed() -> bool:
            a.put(probe, b"probe")
            return b"probe" in everything.payloads()

        assert wait_for(probed, timeout=20, interval=0.2)
        time.sleep(0.5)  # b's and the denied subscriptions went out at the same time
        a.put(keys.unit_imu("clinic-a", "u1", 0), b"a: own site")
        b.put(keys.unit_imu("clinic-a", "u1", 0), b"b: forged into a")
        b.put(keys.bed_joint("clinic-b", "bed-1", "right_elbow"), b"b: own site")
        a.put(keys.health("clinic-b", "ingest", "0"), b"a: forged into b")
        cloud.put(keys.session_command("clinic-a", "bed-1"), b"cloud: to a")  # reads only
        assert wait_for(lambda: len(everything.payloads() - {b"probe"}) >= 3, timeout=10)
        time.sleep(1.0)  # anything forged would have arrived by now
        # The cloud's own put comes back only inside its own session; clinic-a never gets it.
        assert everything.payloads() - {b"probe"} == {
            b"a: own site",
            b"b: own site",
            b"cloud: to a",
        }
        assert a_own.payloads() - {b"probe"} == {b"a: own site"}
        # Of the other site, each clinic sees only its own forgery, delivered inside its own
        # session (it never left it: the cloud did not get it), nothing from the other clinic.
        assert a_sees_b.payloads() == {b"a: forged into b"}
        assert b_sees_a.payloads() == {b"b: forged into a"}
    finally:
        for s in (cloud, a, b):
            s.close()


def test_a_wrong_password_does_not_get_in(router, tmp_path) -> None:
    t0 = time.monotonic()
    with pytest.raises(Exception, match=r"(?i)unable to connect"):
        client(tmp_path, router, "clinic-a", "not-the-password")
    assert time.monotonic() - t0 < 30


def test_a_client_that_does_not_trust_the_clinic_ca_does_not_get_in(router, tmp_path) -> None:
    with pytest.raises(Exception, match=r"(?i)unable to connect"):
        client(tmp_path, router, "cloud", USERS["cloud"], ca=False)


@pytest.mark.timeout(150)
def test_a_whole_clinic_runs_as_clients_of_the_router(router, tmp_path) -> None:
    """docs/deployment.md step 4: `kinestream run --mode client` over TLS, logged in as
    clinic-a; the cloud sees its services healthy and the session is recorded."""
    udp = free_port(2)
    cfg, data = tmp_path / "clinic-a.toml", tmp_path / "data"
    sim = ["simulate", "--units", "1", "--arms", "right", "--port", str(udp), "--site", "clinic-a"]
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", *sim, "--dry-run", "--write-config", str(cfg)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    text = (EXAMPLES / "client.example.json5").read_text()
    conf = tmp_path / "clinic-a.json5"
    conf.write_text(
        text.replace("change-me", USERS["clinic-a"]).replace(
            "/etc/kinestream/tls/ca.pem", str(tmp_path / "ca.pem")
        )
    )
    zargs = ["--mode", "client", "--connect", router, "--zenoh-config", str(conf)]
    cloud = tmp_path / "cloud.json5"
    cloud.write_text(
        text.replace('"clinic-a"', '"cloud"')
        .replace("change-me", USERS["cloud"])
        .replace("/etc/kinestream/tls/ca.pem", str(tmp_path / "ca.pem"))
    )

    def status() -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", "status", "--site", "clinic-a", "--mode",
             "client", "--connect", router, "--zenoh-config", str(cloud)],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    run = kinestream(["run", "--config", str(cfg), "--data", str(data), *zargs])
    try:
        # The cloud sees all four services of clinic-a report before any data is sent.
        assert wait_for(lambda: status().returncode == 0, timeout=60, interval=0.5)
        done = subprocess.run(
            [sys.executable, "-m", "services.cli", *sim, "--duration", "12"],
            cwd=ROOT, capture_output=True, text=True, timeout=90,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        st = status()
        assert st.returncode == 0, st.stdout + st.stderr
        m = re.search(r"(\d+) open sessions, (\d+) files closed", st.stdout)
        assert m and int(m[1]) + int(m[2]) >= 1, st.stdout  # the recorder has the session
    finally:
        out = stop(run, timeout=60)
    assert run.returncode == 0, out
    files = sorted(data.rglob("*.mcap"))
    assert files, out
    from schemas.recording import open_session as open_recording

    rs = open_recording(files[0])
    assert not rs.torn and len(rs.joint_angles()[0]) > 300
