"""What the process benchmarks share: the project root, free loopback ports, `kinestream` runs."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port nobody listens on, on 127.0.0.1 (TCP by default; socket.SOCK_DGRAM for UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """`kinestream <args>` to completion; raises if it fails."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=timeout, check=True,
    )  # fmt: skip
