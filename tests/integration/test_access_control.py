"""Mutual TLS and access control per service role on a real router, with the files of docs/zenoh/.

The router is `docs/zenoh/router-acl.example.json5`, the clients `docs/zenoh/client.example.json5`,
the certificates made by `docs/zenoh/make-certs.sh` (one per role; the router's ACL matches the
certificate's common name). Plain Zenoh sessions log in as each role and try to put, query and
declare queryables on keys their role may and may not use; a witness that reads the whole site
(and the cloud, which reads every site) sees exactly the allowed puts, queries reach only the real
fusion queryable, and a client without a certificate of the clinic's CA does not get in.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from runtime.transport import ZenohSettings, open_session
from schemas import keys
from tests.conftest import ROOT, free_port, kinestream, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]
EXAMPLES = ROOT / "docs" / "zenoh"
SITE = "clinic-a"
ROLES = (
    "ingest", "fusion", "kinematics", "recorder", "reader", "operator", "archive", "host", "cloud"
)  # fmt: skip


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


def make_pki(d: Path, *names: str) -> Path:
    """The clinic's CA, the router's and every role's certificate, as docs/deployment.md says."""
    done = subprocess.run(
        ["sh", str(EXAMPLES / "make-certs.sh"), str(d), SITE, *names],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return d


def client_file(tmp_path: Path, pki: Path, role: str, *, ca: Path | None = None) -> Path:
    """The example client file, `role`'s certificate directory in place of /etc/kinestream/tls."""
    text = (
        (EXAMPLES / "client.example.json5")
        .read_text()
        .replace("/etc/kinestream/tls/", f"{pki / role}/")
    )
    if ca is not None:
        text = text.replace(f"{pki / role}/ca.pem", str(ca))
    cfg = tmp_path / f"client-{pki.name}-{role}.json5"
    cfg.write_text(text)
    return cfg


def connect(endpoint: str, cfg: Path):
    return open_session(
        ZenohSettings(mode="client", connect=[endpoint], listen=[], config_file=cfg)
    )


@pytest.fixture
def pki(tmp_path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    return make_pki(tmp_path / "pki", "localhost")


@pytest.fixture
def router(tmp_path, pki):
    endpoint = f"tls/localhost:{free_port()}"
    text = (EXAMPLES / "router-acl.example.json5").read_text()
    assert '"tls/0.0.0.0:7447"' in text
    text = text.replace("/etc/kinestream/tls/", f"{pki}/").replace("tls/0.0.0.0:7447", endpoint)
    cfg = tmp_path / "router.json5"
    cfg.write_text(text)
    proc = kinestream(["router", "--zenoh-config", str(cfg)])
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening" in line, line + proc.stdout.read()
    yield endpoint
    out = stop(proc)
    assert proc.returncode == 0, out


def data_key(site: str, stage: str) -> str:
    # `kinestream/<site>/data/<stage>/<instance>`: the bundle keys of docs/keys.md.
    return f"kinestream/{site}/data/{stage}/0"


S, B = SITE, "bed-1"
OTHER = "clinic-b"
# What each role may publish, and what it tries to publish but may not.
ALLOWED = {
    "ingest": [data_key(S, "raw"), keys.unit_status(S, "u1"), keys.health(S, "ingest", "0")],
    "fusion": [
        data_key(S, "orientation"),
        data_key(S, "segment"),
        keys.bed_calibration(S, B),
        keys.bed_event(S, B),
        keys.health(S, "fusion", "0"),
    ],
    "kinematics": [
        data_key(S, "joint"),
        keys.bed_analytics(S, B),
        keys.bed_summary(S, B),
        keys.bed_calibration(S, B),
        keys.bed_event(S, B),  # calibration_poor: a poor calibration says so before recording
        keys.health(S, "kinematics", "0"),
    ],
    "recorder": [keys.bed_event(S, B), keys.bed_summary(S, B), keys.health(S, "recorder", "0")],
    "operator": [keys.session_command(S, B)],
    "archive": [f"kinestream/{S}/archive/offer", keys.health(S, "archive", "0")],
}
# Raw unit data stays in the clinic: the cloud is not sent these (cloud-deliver-raw allows it).
KEPT_IN_CLINIC = {data_key(S, "raw"), data_key(S, "orientation"), keys.unit_status(S, "u1")}
FORBIDDEN = {
    "ingest": [
        data_key(S, "segment"),
        keys.session_command(S, B),
        keys.health(S, "fusion", "0"),
        keys.assignment(S),
        data_key(OTHER, "raw"),
    ],
    "fusion": [
        data_key(S, "raw"),
        data_key(S, "joint"),
        keys.session_command(S, B),
        keys.health(S, "recorder", "0"),
    ],
    "kinematics": [
        data_key(S, "segment"),
        keys.session_command(S, B),
        keys.health(S, "ingest", "0"),
    ],
    "recorder": [
        data_key(S, "joint"),
        keys.session_command(S, B),
        keys.bed_calibration(S, B),
        keys.health(S, "fusion", "0"),
    ],
    "operator": [
        data_key(S, "raw"),
        keys.bed_event(S, B),
        keys.unit_status(S, "u1"),
        keys.health(S, "recorder", "0"),
        keys.session_command(OTHER, B),
    ],
    "reader": [keys.session_command(S, B), data_key(S, "joint"), keys.health(S, "recorder", "0")],
    "archive": [keys.session_command(S, B), keys.bed_summary(S, B)],
    "cloud": [
        keys.session_command(S, B),
        keys.assignment(S),
        keys.session_command(OTHER, B),
        f"kinestream/{S}/archive/offer",
    ],
}
PENDING = f"kinestream/{S}/archive/pending"  # services/archive/protocol.py


def _msg(role: str, key: str) -> bytes:
    return f"{role} {key}".encode()


def test_each_role_publishes_and_asks_only_what_its_role_does(router, pki, tmp_path) -> None:
    s = {r: connect(router, client_file(tmp_path, pki, r)) for r in ROLES if r != "host"}
    # Witnesses in sessions of their own (a session delivers its own puts to itself).
    s["site-watch"] = connect(router, client_file(tmp_path, pki, "reader"))
    s["cloud-watch"] = connect(router, client_file(tmp_path, pki, "cloud"))
    s["wide-watch"] = connect(router, client_file(tmp_path, pki, "reader"))
    try:
        site = Inbox(s["site-watch"], keys.site_all(S))  # what the clinic sees
        cloud = Inbox(s["cloud-watch"], "kinestream/**")  # what the cloud sees, every site
        # Wider than the reader's role (every site): the router refuses the declaration.
        too_wide = Inbox(s["wide-watch"], "kinestream/**")
        probe = keys.health(S, "ingest", "probe")

        def probed() -> bool:
            s["ingest"].put(probe, b"probe")
            return b"probe" in site.payloads() and b"probe" in cloud.payloads()

        assert wait_for(probed, timeout=20, interval=0.2)

        # Queries: the real fusion answers both control keys; impostors declare the same
        # queryables under roles that may not, and must never be asked (finding: the recorder
        # took the first reply from any queryable).
        asked: dict[str, list[tuple[str, bytes]]] = {"fusion": [], "impostor": []}

        def answer(who: str):
            def on_query(q) -> None:
                payload = q.payload.to_bytes() if q.payload is not None else b""
                asked[who].append((str(q.key_expr), payload))
                q.reply(q.key_expr, f"{who} answers {q.key_expr}".encode())

            return on_query

        qs = [
            s["fusion"].declare_queryable(keys.bed_leaf_any(S, "calibrate"), answer("fusion")),
            s["fusion"].declare_queryable(keys.assignment(S), answer("fusion")),
            s["archive"].declare_queryable(f"kinestream/{S}/archive/**", answer("archive")),
        ]
        asked["archive"] = []
        # Impostors in sessions of their own (a session answers its own queries locally).
        for role, key in (
            ("operator", keys.assignment(S)),
            ("kinematics", keys.bed_leaf_any(S, "calibrate")),
            ("cloud", keys.assignment(S)),
            ("recorder", keys.assignment(S)),
            ("archive", keys.assignment(S)),
            ("operator", f"kinestream/{S}/archive/**"),
        ):
            s[f"impostor-{role}"] = connect(router, client_file(tmp_path, pki, role))
            qs.append(s[f"impostor-{role}"].declare_queryable(key, answer("impostor")))

        def replies(role: str, key: str, payload: bytes | None = None, timeout: float = 2.0):
            got = s[role].get(key, payload=payload, timeout=timeout)
            return lambda: sorted(r.ok.payload.to_bytes() for r in got if r.ok is not None)

        cal = keys.bed_calibrate(S, B)
        assert wait_for(lambda: replies("operator", cal, timeout=1.0)(), timeout=20, interval=0.2)
        n_sync = len(asked["fusion"])

        # Puts: first what is forbidden, then what is allowed, from every role. A session's
        # puts share one link to the router and one priority, so the router handles and
        # forwards them in order: a role's allowed puts, once at the witnesses, are the
        # sentinels after its forbidden ones. The reader and the cloud may put nothing (no
        # sentinel of theirs can exist): theirs go out before the queries below, whose
        # refused ones each run to their timeout before the witnesses are read.
        for role, ks in FORBIDDEN.items():
            for k in ks:
                s[role].put(k, _msg(role, k))
        for role, ks in ALLOWED.items():
            for k in ks:
                s[role].put(k, _msg(role, k))
        # Every query at once (each denied one runs to its timeout).
        new_assignment = json.dumps({"site": S, "beds": [{"id": "bed-x", "patient": "p-x"}]})
        pending = {
            "operator calibrate": replies("operator", cal),
            "operator assignment": replies("operator", keys.assignment(S)),
            "recorder assignment": replies("recorder", keys.assignment(S)),
            "recorder calibrate": replies("recorder", cal),
            "cloud assignment": replies("cloud", keys.assignment(S), new_assignment.encode()),
            "cloud calibrate": replies("cloud", cal),
            "ingest assignment": replies("ingest", keys.assignment(S), new_assignment.encode()),
            "reader assignment": replies("reader", keys.assignment(S)),
            "kinematics calibrate": replies("kinematics", cal),
            "cloud archive": replies("cloud", PENDING),
            "operator archive": replies("operator", PENDING),
            "archive assignment": replies("archive", keys.assignment(S)),
        }
        got = {name: fn() for name, fn in pending.items()}

        allowed = {_msg(r, k) for r, ks in ALLOWED.items() for k in ks}
        to_cloud = {_msg(r, k) for r, ks in ALLOWED.items() for k in ks if k not in KEPT_IN_CLINIC}
        assert wait_for(lambda: allowed <= site.payloads(), timeout=10), allowed - site.payloads()
        assert wait_for(lambda: to_cloud <= cloud.payloads(), timeout=10), (
            to_cloud - cloud.payloads()
        )
        assert site.payloads() - {b"probe"} == allowed
        assert cloud.payloads() - {b"probe"} == to_cloud
        assert too_wide.payloads() == set()

        fusion_cal = f"fusion answers {cal}".encode()
        fusion_assign = f"fusion answers {keys.assignment(S)}".encode()
        assert got == {
            "operator calibrate": [fusion_cal],
            "operator assignment": [fusion_assign],
            "recorder assignment": [fusion_assign],
            "recorder calibrate": [],
            "cloud assignment": [],
            "cloud calibrate": [],
            "ingest assignment": [],
            "reader assignment": [],
            "kinematics calibrate": [],
            # The archive's keys are the only ones the cloud may query.
            "cloud archive": [f"archive answers {PENDING}".encode()],
            "operator archive": [],
            "archive assignment": [],
        }
        # Fusion was asked exactly the three allowed queries, none with the cloud's payload;
        # no impostor was ever asked anything.
        assert sorted(k for k, _ in asked["fusion"][n_sync:]) == sorted(
            [cal, keys.assignment(S), keys.assignment(S)]
        )
        assert all(p == b"" for _, p in asked["fusion"])
        assert asked["impostor"] == []
        assert asked["archive"] == [(PENDING, b"")]
        for q in qs:
            q.undeclare()
    finally:
        for session in s.values():
            session.close()


def test_a_certificate_of_the_clinic_ca_with_no_role_can_do_nothing(router, pki, tmp_path) -> None:
    """Signed by the clinic's CA but with a common name no subject lists: it gets in, and every
    message it sends is refused (the ACL's default)."""
    d = pki / "visitor"
    shutil.copytree(pki / "reader", d)

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    ssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", "client-key.pem", "-out", "v.csr", "-subj", f"/CN={SITE}-visitor")  # fmt: skip
    (d / "v.ext").write_text("extendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\n")
    ssl("x509", "-req", "-in", "v.csr", "-CA", str(pki / "ca.pem"), "-CAkey",
        str(pki / "ca-key.pem"), "-CAcreateserial", "-out", "client.pem", "-days", "2",
        "-extfile", "v.ext")  # fmt: skip
    reader = connect(router, client_file(tmp_path, pki, "reader"))
    visitor = connect(router, client_file(tmp_path, pki, "visitor"))
    ingest = connect(router, client_file(tmp_path, pki, "ingest"))
    try:
        site = Inbox(reader, keys.site_all(SITE))
        seen = Inbox(visitor, keys.site_all(SITE))
        assert wait_for(
            lambda: ingest.put(keys.health(SITE, "ingest", "0"), b"ingest") or site.payloads(),
            timeout=20,
            interval=0.2,
        )
        # It may send nothing, so no sentinel of its own can follow its put: the put goes out
        # before its query, refused too, which runs to its timeout; then a put of another
        # role that gets through.
        visitor.put(keys.session_command(SITE, B), b'{"action":"stop"}')
        replies = list(visitor.get(keys.assignment(SITE), timeout=2.0))
        ingest.put(keys.health(SITE, "ingest", "0"), b"after")
        assert wait_for(lambda: b"after" in site.payloads(), timeout=10)
        assert site.payloads() == {b"ingest", b"after"}
        assert replies == [] or all(r.ok is None for r in replies)
        # Its subscription was refused too: nothing from the site (its own put it gets only
        # inside its own session).
        assert seen.payloads() == {b'{"action":"stop"}'}
    finally:
        for session in (reader, visitor, ingest):
            session.close()


def test_a_client_without_a_certificate_does_not_get_in(router, pki, tmp_path) -> None:
    text = client_file(tmp_path, pki, "operator").read_text()
    cfg = tmp_path / "no-cert.json5"
    cfg.write_text(
        re.sub(r"\s*(enable_mtls|connect_certificate|connect_private_key):[^\n]*", "", text)
    )
    t0 = time.monotonic()
    with pytest.raises(Exception, match=r"(?i)unable to connect"):
        connect(router, cfg)
    assert time.monotonic() - t0 < 30


def test_a_certificate_of_another_ca_does_not_get_in(router, pki, tmp_path) -> None:
    """A complete PKI of the same names but another CA (an attacker's): the client trusts the
    router (it is given the clinic's CA), the router does not trust the client."""
    other = make_pki(tmp_path / "other", "localhost")
    with pytest.raises(Exception, match=r"(?i)unable to connect"):
        connect(router, client_file(tmp_path, other, "operator", ca=pki / "ca.pem"))


def test_a_client_that_does_not_trust_the_clinic_ca_does_not_get_in(router, pki, tmp_path) -> None:
    other = make_pki(tmp_path / "other", "localhost")
    # Its own certificate is good; the router's fails against the CA it was given.
    with pytest.raises(Exception, match=r"(?i)unable to connect"):
        connect(router, client_file(tmp_path, pki, "operator", ca=other / "ca.pem"))


@pytest.mark.timeout(150)
def test_a_whole_clinic_runs_as_clients_of_the_router(router, pki, tmp_path) -> None:
    """docs/deployment.md: `kinestream run --mode client` over mutual TLS with the host role's
    certificate; the cloud sees its services healthy and the session is recorded."""
    udp = free_port(2)
    cfg, data = tmp_path / "clinic-a.toml", tmp_path / "data"
    sim = ["simulate", "--units", "1", "--arms", "right", "--port", str(udp), "--site", SITE]
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", *sim, "--dry-run", "--write-config", str(cfg)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    host = client_file(tmp_path, pki, "host")
    cloud = client_file(tmp_path, pki, "cloud")
    zargs = ["--mode", "client", "--connect", router, "--zenoh-config", str(host)]

    def status() -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", "status", "--site", SITE, "--mode",
             "client", "--connect", router, "--zenoh-config", str(cloud)],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    run = kinestream(["run", "--config", str(cfg), "--data", str(data), *zargs])
    try:
        # The cloud sees all four services of clinic-a report before any data is sent.
        ok = wait_for(lambda: status().returncode == 0, timeout=60, interval=0.5)
        st = status()
        assert ok, st.stdout + st.stderr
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
    from recording.reader import open_recording

    rs = open_recording(files[0])
    assert not rs.torn and len(rs.joint_angles()[0]) > 300


@pytest.mark.timeout(180)
def test_each_service_runs_under_its_own_role(router, pki, tmp_path) -> None:
    """The four services as separate processes, each with its own role's certificate, as on
    separate hosts: the rules of the example file are enough for a real session to be
    recorded; the operator may read the assignment, a reader may not (no answer reaches it)."""
    udp = free_port(2)
    cfg, data = tmp_path / "clinic-a.toml", tmp_path / "data"
    sim = ["simulate", "--units", "1", "--arms", "right", "--port", str(udp), "--site", SITE]
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", *sim, "--dry-run", "--write-config", str(cfg)],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr

    def zargs(role: str) -> list[str]:
        conf = client_file(tmp_path, pki, role)
        return ["--mode", "client", "--connect", router, "--zenoh-config", str(conf)]

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    def status() -> subprocess.CompletedProcess:
        return cli("status", "--site", SITE, *zargs("reader"))

    extra = {"recorder": ["--data-dir", str(data)]}
    services = ("ingest", "fusion", "kinematics", "recorder")  # each runs as its own role
    logs = {svc: open(tmp_path / f"{svc}.log", "w") for svc in services}  # noqa: SIM115
    procs = {
        svc: kinestream([svc, "--config", str(cfg), *extra.get(svc, []), *zargs(svc)], stdout=log)
        for svc, log in logs.items()
    }
    try:
        ok = wait_for(lambda: status().returncode == 0, timeout=60, interval=0.5)
        st = status()
        assert ok, st.stdout + st.stderr
        own = cli("assign", "--site", SITE, "--timeout", "3", *zargs("operator"))
        assert own.returncode == 0 and "bed-1" in own.stdout, own.stdout + own.stderr
        denied = cli("assign", "--site", SITE, "--timeout", "3", *zargs("reader"))
        assert denied.returncode == 1 and "no fusion worker answered" in denied.stdout
        done = cli(*sim, "--duration", "12")
        assert done.returncode == 0, done.stderr
        st = status()
        assert st.returncode == 0, st.stdout + st.stderr
    finally:
        outs = {svc: stop(p, timeout=60) for svc, p in procs.items()}
        for log in logs.values():
            log.close()
    texts = {svc: (tmp_path / f"{svc}.log").read_text() for svc in procs}
    assert all(p.returncode == 0 for p in procs.values()), {**outs, **texts}
    files = sorted(data.rglob("*.mcap"))
    assert files, texts
    from recording.reader import open_recording

    rs = open_recording(files[0])
    assert not rs.torn and len(rs.joint_angles()[0]) > 300
