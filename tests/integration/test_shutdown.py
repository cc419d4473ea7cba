"""A stop never hangs: a service past its grace exits by itself, a supervisor kills a straggler."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import pytest

from services.supervisor.children import Child, stop_stage
from tests.conftest import ROOT

pytestmark = pytest.mark.integration  # real processes and signals

# A process that, once signalled, either finishes its work (`sleep_after` s) or hangs in it.
_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from runtime.cli import stop_on_signals

    stop = stop_on_signals(grace_s=float(sys.argv[1]))
    print("ready", flush=True)
    stop.wait()
    time.sleep(float(sys.argv[2]))  # the shutdown's own work, or a close that never returns
    print("clean exit", flush=True)
    """
)


def _start(grace_s: float, work_s: float) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", _SCRIPT, str(grace_s), str(work_s)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.timeout(60)
def test_a_shutdown_within_its_grace_exits_cleanly() -> None:
    proc = _start(grace_s=5.0, work_s=0.3)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "clean exit" in out
    assert "Thread" not in err


@pytest.mark.timeout(60)
def test_a_hung_shutdown_dumps_its_threads_and_exits_after_the_grace() -> None:
    proc = _start(grace_s=1.0, work_s=600.0)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    took = time.monotonic() - t0
    assert proc.returncode == 1
    assert "clean exit" not in out
    assert 0.9 <= took < 15.0
    # faulthandler's dump names the frame the process was stuck in
    assert "most recent call first" in err and "<string>" in err


@pytest.mark.timeout(60)
def test_a_supervisor_stage_kills_a_child_that_ignores_sigint() -> None:
    stubborn = Child("stubborn", [], {})
    stubborn.proc = subprocess.Popen(
        [sys.executable, "-c", "import faulthandler, signal, time\n"
         "faulthandler.register(signal.SIGUSR1, all_threads=True)\n"
         "signal.signal(signal.SIGINT, signal.SIG_IGN)\nprint('ready', flush=True)\n"
         "time.sleep(600)"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    polite = Child("polite", [], {})
    polite.proc = subprocess.Popen(
        [sys.executable, "-c", "import time\nprint('ready', flush=True)\ntime.sleep(600)"],
        stdout=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    for c in (stubborn, polite):
        assert c.proc.stdout.readline().strip() == "ready"
    t0 = time.monotonic()
    stop_stage([stubborn, polite], timeout_s=1.5)
    took = time.monotonic() - t0
    assert stubborn.proc.returncode == -signal.SIGKILL
    # Before the kill, its threads' tracebacks (SIGUSR1, as `stop_on_signals` registers it).
    assert "most recent call first" in stubborn.proc.stderr.read()
    assert polite.proc.returncode != 0 and polite.proc.returncode != -signal.SIGKILL  # SIGINT
    assert 1.4 <= took < 8.0  # one deadline for the stage, not one per child
    assert stubborn.gave_up and polite.gave_up  # neither is restarted afterwards


@pytest.mark.timeout(60)
def test_sigusr1_makes_a_running_service_write_its_threads_and_go_on(anchor, zsession) -> None:
    import threading

    from schemas import keys
    from tests.conftest import free_port, kinestream, service_env, stop, wait_for

    reports: list[float] = []  # when each of the ingest's health reports arrived
    lock = threading.Lock()

    def on_health(_sample) -> None:
        with lock:
            reports.append(time.monotonic())

    sub = zsession.declare_subscriber(keys.health("usr1", "ingest", "0"), on_health)

    proc = kinestream(
        ["ingest", "--host", "127.0.0.1", "--port", str(free_port(2)), "--site", "usr1"],
        env=service_env(anchor),
    )
    assert proc.stdout is not None
    seen = [proc.stdout.readline() for _ in range(1)]
    while "ingest: listening" not in seen[-1] and seen[-1] and len(seen) < 50:
        seen.append(proc.stdout.readline())  # log lines may come first
    assert "ingest: listening" in seen[-1], seen
    proc.send_signal(signal.SIGUSR1)
    dump = [proc.stdout.readline()]
    while "most recent call first" not in dump[-1] and dump[-1]:
        dump.append(proc.stdout.readline())
    assert "most recent call first" in dump[-1], dump
    # ... and goes on: a health report after the dump.
    t_dump = time.monotonic()
    assert wait_for(lambda: any(t > t_dump for t in list(reports)), timeout=10)
    assert proc.poll() is None
    sub.undeclare()
    out = "".join(dump) + stop(proc)
    assert proc.returncode == 0
    # The dump went to the output and the service went on without an error. Which frames it
    # lists depends on the thread the signal lands on (one of Zenoh's sometimes, whose dump
    # held only its own header once in three runs here), so the main loop's file is not
    # asserted.
    assert "Traceback" not in out, out
