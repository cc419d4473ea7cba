"""`kinestream simulate` stops at SIGINT even when it inherited SIGINT ignored (a shell's
background job, and everything it starts, does): it summarises what it sent and exits."""

from __future__ import annotations

import re
import signal
import socket

import pytest

from tests.conftest import free_port, kinestream

pytestmark = pytest.mark.integration


def test_sigint_stops_the_sending_even_when_inherited_ignored() -> None:
    port = free_port(socket.SOCK_DGRAM)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
        rx.bind(("127.0.0.1", port))
        rx.settimeout(60.0)
        proc = kinestream(
            ["simulate", "--units", "1", "--arms", "right", "--port", str(port),
             "--duration", "60", "--static-s", "5"],
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )  # fmt: skip
        try:
            rx.recv(65536)  # sending has begun
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=10)  # a 60 s session: far from its end
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, out
    m = re.search(r"simulate: sent (\d+) datagrams", out)
    assert m is not None, out
    # 1 unit x 120 Hz for 60 s is 7,200 frames: stopped well before the end.
    assert 1 <= int(m.group(1)) < 3_600, out
