"""What the process benchmarks share: the project root, free loopback ports, `kinestream` runs
(to completion, or started with their output in a log file and stopped together), waiting on a
condition, and the best time of a few runs."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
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


def start(args: list[str], log: Path, *, env: dict[str, str] | None = None) -> subprocess.Popen:
    """`kinestream <args>` started, its output (stdout and stderr) appended to the file `log`."""
    with open(log, "a") as f:  # the child has its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args],
            cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip


def stop_all(procs: Iterable[subprocess.Popen], *, timeout: float = 40.0) -> None:
    """SIGINT to each, the last started first, then each waited for (killed after `timeout`)."""
    procs = list(procs)[::-1]
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            p.kill()


def wait_until(cond: Callable[[], object], timeout: float, what: str) -> float:
    """Seconds until cond() holds (polled every 20 ms); exits naming `what` if it does not
    within `timeout`."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise SystemExit(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)
    return time.monotonic() - t0


def best_s(fn: Callable[[], object], repeat: int = 3) -> float:
    """The shortest of `repeat` runs of fn(), in seconds."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best
