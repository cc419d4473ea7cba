"""Shared fixtures: loopback Zenoh sessions, free ports, `kinestream` subprocesses."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
# Every `kinestream run` a test starts runs its clinic console on a free port, not on 8080
# (tests run side by side).
os.environ.setdefault("KINESTREAM_CONSOLE_PORT", "0")


def rerun_cli() -> str | None:
    """The `rerun` command shipped with rerun-sdk: on PATH, or beside this interpreter (CI runs
    `.venv/bin/python` without the venv on PATH)."""
    import shutil

    beside = Path(sys.executable).parent / "rerun"
    return shutil.which("rerun") or (str(beside) if beside.exists() else None)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def shared() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"shared material not found at {SHARED}")
    return SHARED


@pytest.fixture
def anchor() -> Iterator[str]:
    """A Zenoh peer listening on a free loopback port; yields its endpoint."""
    from runtime.transport import ZenohSettings, open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings(listen=[endpoint], connect=[]))
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture
def zsession(anchor: str):
    """A peer session on loopback that meets the services at `anchor`."""
    from runtime.transport import ZenohSettings, open_session

    session = open_session(ZenohSettings(connect=[anchor]))
    try:
        yield session
    finally:
        session.close()


def service_env(anchor: str, **extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["KINESTREAM_ZENOH_CONNECT"] = anchor
    env["KINESTREAM_ZENOH_LISTEN"] = "tcp/127.0.0.1:0"
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def kinestream(args: list[str], *, env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    """Start `kinestream <args>` as a real process."""
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", *args],
        env=env,
        cwd=ROOT,
        stdout=kw.pop("stdout", subprocess.PIPE),
        stderr=kw.pop("stderr", subprocess.STDOUT),
        text=True,
        **kw,
    )


def cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    """Run `kinestream <args>` to completion, capturing its output."""
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def stop(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    """SIGINT then wait; returns the output. Kills if it does not stop in time."""
    import signal

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        # Its children hold the pipe until they exit too (they get SIGTERM when it dies).
        out, _ = proc.communicate(timeout=30)
        raise AssertionError(f"did not stop within {timeout:.0f} s of SIGINT:\n{out}") from None
    return out or ""


def wait_for(cond, timeout: float = 10.0, interval: float = 0.05, *, what: str | None = None):
    """Poll `cond()` until it is truthy; returns that value, or its last (falsy) one at the
    deadline. With `what`, a deadline passed raises AssertionError naming what never came."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if got := cond():
            return got
        time.sleep(interval)
    got = cond()
    if not got and what is not None:
        raise AssertionError(f"{what}: not within {timeout:g} s")
    return got


def routed(session, *keys_: str, timeout: float = 10.0) -> bool:
    """Whether a subscriber somewhere matches each of `keys_`, as seen by `session` (Zenoh's
    matching status of a publisher): the routes towards a service's subscriptions are in place,
    so what the test puts next reaches it."""
    pubs = [session.declare_publisher(k) for k in keys_]
    try:
        return wait_for(lambda: all(p.matching_status.matching for p in pubs), timeout=timeout)
    finally:
        for p in pubs:
            p.undeclare()
