"""runtime.service.yield_cpu: every thread of the process and, for a session leader, its
autogroup get the nice value; a process that does not lead its session leaves the group alone
(it is the shell's)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PROBE = """
import json, os, threading
from runtime.service import yield_cpu
done = threading.Event()
early = threading.Thread(target=done.wait, daemon=True)  # one already running gets it too
early.start()
before = open("/proc/self/autogroup").read() if os.path.exists("/proc/self/autogroup") else ""
yield_cpu(NICE)
late = threading.Thread(target=lambda: None)  # a thread started afterwards inherits it
late.start(); late.join()
nice = set()
for tid in (tids := os.listdir("/proc/self/task")):
    try:
        nice.add(os.getpriority(os.PRIO_PROCESS, int(tid)))
    except ProcessLookupError:  # a thread that has just ended
        pass
done.set()
early.join()
print(json.dumps({
    "threads": len(tids),
    "nice": sorted(nice),
    "before": before,
    "after": open("/proc/self/autogroup").read() if before else "",
}))
"""

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="Linux thread priorities")


def _probe(nice: int, *, leader: bool) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", PROBE.replace("NICE", str(nice))], cwd=ROOT, capture_output=True,
        text=True, timeout=60, start_new_session=leader, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_every_thread_and_the_leaders_autogroup_get_the_nice_value() -> None:
    got = _probe(7, leader=True)
    assert got["threads"] >= 2 and got["nice"] == [7], got
    if got["before"]:  # a kernel with autogroup: the session's group was reniced, not others
        assert got["after"].split()[-1] == "7", got


def test_a_process_that_does_not_lead_its_session_leaves_the_group_alone() -> None:
    mine = Path("/proc/self/autogroup").read_text() if Path("/proc/self/autogroup").exists() else ""
    got = _probe(7, leader=False)
    assert got["nice"] == [7], got
    assert got["after"] == got["before"] == mine, got


def test_zero_leaves_the_process_as_it_is() -> None:
    got = _probe(0, leader=True)
    assert got["nice"] == [os.getpriority(os.PRIO_PROCESS, 0)], got
    assert got["after"] == got["before"], got
