"""kill -9 in the middle of a recorded session, measured from outside (issue 11, the fault run;
benchmarks/faults.py does it at 50 beds for every service). Here: 4 beds under `kinestream run
--standby`, the Zenoh router a process of its own; the recorder is killed (run brings it back),
then the router (restarted by the test, as systemd would). The fusion kill under `run` is
tests/integration/test_run.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from recording.reader import open_recording
from runtime.transport import ZenohSettings
from runtime.transport import open_session as open_zenoh
from schemas import batches, bundles, keys
from services.supervisor import children as children_mod
from services.supervisor.children import Child, stop_stage
from tests.conftest import ROOT, free_port, kinestream, service_env, stop, wait_for
from tests.integration.pipeline_support import Clinic, Tap
from tests.integration.test_run import children_of

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def comm(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class Joints:
    """Every joint stream received live: (monotonic arrival, bed, t_ns of its samples)."""

    def __init__(self, session, site: str) -> None:
        self.items: list[tuple[float, str, np.ndarray]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(keys.data_any(site, "joint"), self._on)

    def _on(self, sample) -> None:
        now = time.monotonic()
        for st in bundles.decode_streams(sample.payload.to_bytes()):
            with self._lock:
                self.items.append((now, st.owner, st.samples["t_ns"].copy()))

    def beds_after(self, t: float) -> set[str]:
        with self._lock:
            return {bed for when, bed, _ in self.items if when > t}


class Router:
    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc = self.start()

    def start(self) -> subprocess.Popen:
        proc = kinestream(["router", "--listen", self.endpoint, "--log-level", "WARNING"])
        assert proc.stdout is not None
        line = proc.stdout.readline()  # printed once it listens
        assert "listening on" in line, line + (proc.stdout.read() if proc.poll() else "")
        self.proc = proc
        return proc


def _service_pid(run_pid: int, service: str, *, not_pid: int | None = None) -> int | None:
    """The live child of `run` running `service` (a standby that took over: comm ks-<service>)."""
    for pid, cmd in children_of(run_pid).items():
        if pid == not_pid or not running(pid):
            continue
        if comm(pid) == f"ks-{service}" or f"services.cli {service} " in f"{cmd} ":
            return pid
    return None


def _recorded_joint_t(bed_dir: Path) -> tuple[np.ndarray, int, int]:
    """The bed's recorded joint sample times (all files, sorted, unique), files, torn files."""
    ts, torn, files = [], 0, 0
    for p in sorted(bed_dir.glob("*.mcap")):
        rs = open_recording(p)  # raises if a file cannot be read
        files += 1
        torn += rs.torn
        for a in rs.batch_arrays(batches.JOINT).values():
            ts.append(a["t_ns"].astype(np.int64))
    return np.unique(np.concatenate([*ts, np.zeros(0, np.int64)])), files, torn


def test_kill_9_of_the_recorder_and_of_the_router_mid_session(tmp_path) -> None:
    clinic = Clinic(tmp_path, site="faults", units=4)
    beds = [b.id for b in clinic.clinic.beds]
    assert len(beds) == 4
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(endpoint)
    watch = open_zenoh(ZenohSettings(connect=[endpoint]))
    sim = None
    try:
        health = Tap(watch, keys.health_any(clinic.site))
        joints = Joints(watch, clinic.site)
        run = clinic.start(endpoint, "--standby", "--no-console")
        clinic.wait_ready(health)
        sim = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *clinic.sim_args("--duration", "60")],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
        wait_for(lambda: joints.beds_after(0) >= set(beds), 40, what="joint angles of every bed")
        # Every service has its warm spare.
        wait_for(
            lambda: sum(comm(p) == "ks-standby" for p in children_of(run.pid)) == 4,
            60,
            what="a standby per service",
        )

        # The recorder has written a few seconds of every bed's joint angles.
        def on_disk_s() -> float:
            spans = []
            for bed in beds:
                try:
                    t, _, _ = _recorded_joint_t(clinic.data / clinic.site / bed)
                except Exception:  # a file just created: not readable yet
                    return 0.0
                spans.append((t[-1] - t[0]) * 1e-9 if len(t) else 0.0)
            return min(spans)

        wait_for(lambda: on_disk_s() >= 3.0, 60, what="3 s of every bed's joint angles on disk")

        # --- the recorder ------------------------------------------------------------------
        old = _service_pid(run.pid, "recorder")
        assert old is not None
        t_kill_ns, t_kill = time.time_ns(), time.monotonic()
        os.kill(old, signal.SIGKILL)
        new = wait_for(
            lambda: _service_pid(run.pid, "recorder", not_pid=old), 20, what="a new recorder"
        )
        assert comm(new) == "ks-recorder"  # the standby took over
        n_health = len(health.snapshot())

        def recorder_reported() -> bool:
            return any("/health/recorder/" in k for k, _ in health.snapshot()[n_health:])

        wait_for(recorder_reported, 20, what="the new recorder's health report")

        def recording_again() -> bool:  # every bed has samples recorded after the kill
            for bed in beds:
                files = sorted((clinic.data / clinic.site / bed).glob("*.mcap"))
                if len(files) < 2:
                    return False
                try:
                    t, _, _ = _recorded_joint_t(clinic.data / clinic.site / bed)
                except Exception:  # a file just created: not readable yet
                    return False
                if not (t > t_kill_ns + 500_000_000).any():
                    return False
            return True

        wait_for(recording_again, 30, what="every bed recorded again after the recorder's kill")
        print(f"recorder killed: a new one recording after {time.monotonic() - t_kill:.2f} s")

        # --- the router --------------------------------------------------------------------
        t_router = time.monotonic()
        router.proc.kill()
        router.proc.wait(timeout=10)
        router.start()  # as systemd's Restart=always would
        # Live data flows on (the peers met through the router talk directly)...
        wait_for(
            lambda: (
                joints.beds_after(time.monotonic() - 0.2) >= set(beds)
                and joints.beds_after(t_router + 0.5) >= set(beds)
            ),
            20,
            what="joint angles after the router's kill",
        )

        # ...and a tool that connects after the restart sees every service (they re-met it).
        def status_ok() -> bool:
            st = subprocess.run(
                [sys.executable, "-m", "services.cli", "status", "--site", clinic.site,
                 "--connect", endpoint, "--wait", "2.5"],
                cwd=ROOT, capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            listed = {ln.split()[0] for ln in st.stdout.splitlines() if ln.startswith("  ")}
            return {"ingest", "fusion", "kinematics", "recorder"} <= listed

        wait_for(status_ok, 60, what="kinestream status through the restarted router")
        sim.wait(timeout=90)
        out = stop(run, timeout=60)
        assert run.returncode == 0, out
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
        if clinic.run is not None and clinic.run.poll() is None:
            stop(clinic.run, timeout=60)
        watch.close()
        if router.proc.poll() is None:
            stop(router.proc)

    # --- the files: every one readable, the recorder's kill lost <= 1.5 s per bed -------------
    dt_ns = 1e9 / 60  # the simulator's rate
    for bed in beds:
        t, files, _ = _recorded_joint_t(clinic.data / clinic.site / bed)
        assert files >= 2, bed  # before the kill, after it
        near = t[(t > t_kill_ns - 3_000_000_000) & (t < t_kill_ns + 5_000_000_000)]
        assert len(near) > 100, bed
        assert (near < t_kill_ns - 1_000_000_000).any(), bed  # recorded before the kill
        assert (near > t_kill_ns + 2_000_000_000).any(), bed  # and after
        hole_s = float(np.diff(near).max() - dt_ns) * 1e-9
        print(f"{bed}: {files} files, {hole_s:.2f} s of joint angles lost at the recorder's kill")
        # Target 1 s (chunk period 0.5 s + the standby's start); 1.5 s for a loaded CI host.
        assert hole_s <= 1.5, (bed, hole_s)


def test_a_child_with_a_standby_is_replaced_by_it(tmp_path, monkeypatch) -> None:
    """children.Child: the spare imports the service and waits; after a kill -9 it becomes the
    service (a router here: the cheapest service that shows it is up by listening)."""
    monkeypatch.setattr(children_mod, "SPARE_AFTER_S", 0.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = service_env(endpoint)
    c = Child("router", ["router", "--listen", endpoint, "--log-level", "WARNING"], env,
              standby=True)  # fmt: skip
    try:
        c.start()
        first = c.proc.pid
        c.poll(time.monotonic())  # makes the spare
        spare = c.spare.pid
        wait_for(lambda: comm(spare) == "ks-standby", 60, what="the spare imported and waiting")
        os.kill(first, signal.SIGKILL)
        wait_for(lambda: c.proc.poll() is not None, 10, what="the child's death noticed")
        c.poll(time.monotonic())  # schedules the restart (at once: a spare is ready)
        wait_for(lambda: (c.poll(time.monotonic()), c.proc.pid == spare)[1], 10, what="restart")
        assert c.restarts == 1
        wait_for(lambda: comm(spare) == "ks-router", 10, what="the spare running the service")
        host, port = endpoint.removeprefix("tcp/").split(":")
        import socket

        def listening() -> bool:
            with socket.socket() as s:
                return s.connect_ex((host, int(port))) == 0

        wait_for(listening, 20, what="the replacement listening")
        wait_for(lambda: (c.poll(time.monotonic()), c.spare is not None)[1], 10, what="new spare")
        next_spare = c.spare.pid
    finally:
        stop_stage([c], timeout_s=10)
    assert not running(spare) and not running(next_spare) and c.spare is None
