"""The archive through a clinic router configured exactly as docs/zenoh/ says: mutual TLS, the
per-role ACL. The clinic's sender logs in with the `archive` role's certificate and the cloud's
receiver with the `cloud` one: every file arrives, whole, catalogued and confirmed (the ACL
lets the cloud only subscribe and query the archive's keys, and the clinic only announce and
answer there)."""

from __future__ import annotations

import shutil

import pytest

from benchmarks.cloud import write_session
from tests.conftest import free_port, kinestream, stop, wait_for
from tests.integration.cloud_support import T0, assert_archived_whole, confirmed
from tests.integration.test_access_control import EXAMPLES, SITE, client_file, make_pki

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def test_archive_over_mutual_tls_and_the_role_acl(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make the test certificates")
    pki = make_pki(tmp_path / "pki", "localhost")
    endpoint = f"tls/localhost:{free_port()}"
    text = (EXAMPLES / "router-acl.example.json5").read_text()
    text = text.replace("/etc/kinestream/tls/", f"{pki}/").replace("tls/0.0.0.0:7447", endpoint)
    (tmp_path / "router.json5").write_text(text)
    files = [
        write_session(tmp_path / "data", site=SITE, bed=f"bed-{i}", patient=f"p-{i}",
                      start_ns=T0 + i * 10**12, seconds=20, seed=i)
        for i in (1, 2, 3)
    ]  # fmt: skip
    archive = tmp_path / "archive"
    procs = []
    try:
        router = kinestream(["router", "--zenoh-config", str(tmp_path / "router.json5")])
        procs.append(router)
        line = router.stdout.readline()
        assert "listening" in line, line
        procs.append(kinestream([
            "archive", "--site", SITE, "--data-dir", str(tmp_path / "data"), "--mode", "client",
            "--connect", endpoint, "--zenoh-config", str(client_file(tmp_path, pki, "archive")),
            "--scan-every", "0.5",
        ]))  # fmt: skip
        procs.append(kinestream([
            "cloud", "--archive", str(archive), "--mode", "client", "--connect", endpoint,
            "--zenoh-config", str(client_file(tmp_path, pki, "cloud")), "--poll-every", "0.5",
            "--chunk-bytes", "16384", "--site", SITE,
        ]))  # fmt: skip
        done = wait_for(lambda: confirmed(files), timeout=90)
    finally:
        outs = [stop(p, timeout=40) for p in reversed(procs)]
    assert done, "\n".join(outs)
    assert_archived_whole(archive, files)
