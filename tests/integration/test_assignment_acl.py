"""Setting the sensor assignment on a real router with the example ACL (issue 11, finding 3).

`kinestream fusion` runs with the fusion role's certificate behind `docs/zenoh/router-acl.
example.json5`. Only the operator role may query `control/assignment/set`: the recorder, the
reader and the cloud try (with the CLI and with a raw query carrying a configuration) and
change nothing, no answer reaches them; the operator's `kinestream assign --set` replaces the
assignment, and a subscriber of `control/assignment/current` receives it. A configuration sent
on the read key `control/assignment` is refused by fusion itself.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from schemas import keys
from schemas.config import parse_clinic_config
from schemas.messages import AssignmentReply, from_bytes
from tests.conftest import ROOT, kinestream, stop, wait_for
from tests.integration.test_access_control import SITE, client_file, connect, pki, router

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]
__all__ = ["pki", "router"]  # the fixtures, from the ACL test


def clinic(path, bed: str) -> None:
    path.write_text(
        f'site = "{SITE}"\nauto_calibrate = false\n[[beds]]\nid = "{bed}"\npatient = "p-1"\n'
        '[[beds.sensors]]\nunit = "u1"\nsensor = 0\nsegment = "right_upper_arm"\n'
    )


def test_only_the_operator_sets_the_assignment_and_fusion_publishes_it(
    router, pki, tmp_path
) -> None:
    cfg, other, new = tmp_path / "clinic.toml", tmp_path / "other.toml", tmp_path / "new.toml"
    clinic(cfg, "bed-1")
    clinic(other, "bed-x")
    clinic(new, "bed-9")

    def zargs(role: str) -> list[str]:
        conf = client_file(tmp_path, pki, role)
        return ["--mode", "client", "--connect", router, "--zenoh-config", str(conf)]

    def assign(role: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "services.cli", "assign", "--site", SITE, "--timeout", "3",
             *args, *zargs(role)],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    watch = connect(router, client_file(tmp_path, pki, "reader"))
    lock, published = threading.Lock(), []

    def on_current(sample) -> None:
        r = from_bytes(AssignmentReply, sample.payload.to_bytes())
        with lock:
            published.append([b.id for b in r.config.beds])

    sub = watch.declare_subscriber(keys.assignment_current(SITE), on_current)
    fusion = kinestream(["fusion", "--config", str(cfg), *zargs("fusion")])
    try:
        # Fusion publishes the assignment in force at start.
        assert wait_for(lambda: published == [["bed-1"]], timeout=60), published
        own = assign("operator")
        assert own.returncode == 0 and "bed-1" in own.stdout, own.stdout + own.stderr
        # Roles that may not set it: no answer reaches them, nothing changes.
        for role in ("recorder", "reader", "cloud"):
            denied = assign(role, "--set", str(other))
            assert denied.returncode == 1, (role, denied.stdout + denied.stderr)
            assert "no fusion worker answered" in denied.stdout, (role, denied.stdout)
        raw = connect(router, client_file(tmp_path, pki, "recorder"))
        payload = parse_clinic_config(
            {"site": SITE, "beds": [{"id": "bed-x", "patient": "p-x"}]}
        ).model_dump_json()
        assert list(raw.get(keys.assignment_set(SITE), payload=payload, timeout=2.0)) == []
        # The recorder may read the assignment; a configuration sent there is refused.
        got = [r.ok for r in raw.get(keys.assignment(SITE), payload=payload, timeout=5.0)]
        assert len(got) == 1 and got[0] is not None
        r = from_bytes(AssignmentReply, got[0].payload.to_bytes())
        assert not r.ok and "read-only" in r.reason and [b.id for b in r.config.beds] == ["bed-1"]
        raw.close()
        still = assign("operator")
        assert still.returncode == 0 and "bed-1" in still.stdout and "bed-x" not in still.stdout
        # The operator sets it; the change is published to subscribers.
        done = assign("operator", "--set", str(new))
        assert done.returncode == 0 and "bed-9" in done.stdout, done.stdout + done.stderr
        assert wait_for(lambda: published[-1:] == [["bed-9"]], timeout=10), published
        with lock:
            assert ["bed-x"] not in published
        now = assign("operator")
        assert now.returncode == 0 and "bed-9" in now.stdout and "bed-1" not in now.stdout
    finally:
        out = stop(fusion, timeout=30)
        sub.undeclare()
        watch.close()
    assert fusion.returncode == 0 and "Traceback" not in out, out
