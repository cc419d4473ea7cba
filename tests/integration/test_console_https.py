"""`kinestream console --cert --key` serves HTTPS only, and its login cookie is Secure there."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import ssl
import subprocess
import sys
import urllib.request

import pytest

from tests.conftest import ROOT, free_port, kinestream, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _get(url: str, context: ssl.SSLContext) -> int:
    try:
        with urllib.request.urlopen(url, timeout=2, context=context) as r:
            return r.status
    except OSError:
        return 0


def test_console_over_https_with_a_secure_cookie(tmp_path, anchor) -> None:
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl not installed (needed to make a test certificate)")
    cert, key, data = tmp_path / "console.pem", tmp_path / "console-key.pem", tmp_path / "data"
    subprocess.run(
        [openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    subprocess.run(
        [sys.executable, "-m", "services.cli", "console", "--data", str(data),
         "--add-user", "anna", "--role", "physiotherapist"],
        cwd=ROOT, env={**os.environ, "KINESTREAM_CONSOLE_PASSWORD": "physio-pass-1"},
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    port = free_port()
    proc = kinestream(
        ["console", "--site", "tls", "--data", str(data), "--port", str(port),
         "--connect", anchor, "--cert", str(cert), "--key", str(key)],
    )  # fmt: skip
    try:
        trusted = ssl.create_default_context(cafile=str(cert))
        url = f"https://127.0.0.1:{port}"
        assert wait_for(lambda: _get(url + "/login", trusted) == 200 or proc.poll() is not None, 30)
        assert proc.poll() is None
        # Not over plain HTTP.
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        with pytest.raises((http.client.HTTPException, OSError)):
            conn.request("GET", "/login")
            conn.getresponse().read()
        conn.close()
        # The certificate is checked: a client that does not trust it does not talk.
        assert _get(url + "/login", ssl.create_default_context()) == 0
        req = urllib.request.Request(
            url + "/api/login",
            data=json.dumps({"name": "anna", "password": "physio-pass-1"}).encode(),
            headers={"Content-Type": "application/json"},
            method="POST",
        )
        with urllib.request.urlopen(req, timeout=10, context=trusted) as r:
            assert json.loads(r.read()) == {"name": "anna", "role": "physiotherapist"}
            cookie = r.headers["Set-Cookie"]
        assert "Secure" in cookie and "HttpOnly" in cookie and "SameSite=strict" in cookie
    finally:
        out = stop(proc, timeout=20)
    assert proc.returncode == 0, out
    assert f"console for site tls at https://127.0.0.1:{port}/" in out
