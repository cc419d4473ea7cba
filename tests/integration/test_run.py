"""`kinestream run` and `kinestream demo` as real processes (issue 6)."""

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
from tests.conftest import ROOT, free_port, stop, wait_for
from tests.integration.pipeline_support import Clinic, Tap

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def children_of(pid: int) -> dict[int, str]:
    """pid -> command line of every live process whose parent is `pid`."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
                out[int(entry.name)] = cmd
        except (OSError, ValueError, IndexError):
            continue
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is not a running process.
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class Arrivals:
    """Monotonic arrival times of segment batches: the streams of the bundles on a key
    expression, each stream of a bundle one batch."""

    def __init__(self, session, key_expr: str) -> None:
        self.times: list[float] = []
        self.calibrated: list[bool] = []  # every sample of the batch carries FLAG_CALIBRATED
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample) -> None:
        streams = bundles.decode_streams(sample.payload.to_bytes())
        with self._lock:
            for st in streams:
                self.times.append(time.monotonic())
                self.calibrated.append(
                    st.kind is batches.SEGMENT
                    and bool(np.all(st.samples["flags"] & batches.FLAG_CALIBRATED))
                )

    def after(self, t: float) -> list[float]:
        with self._lock:
            return [x for x in self.times if x > t]

    def calibrated_after(self, t: float) -> list[bool]:
        with self._lock:
            return [c for x, c in zip(self.times, self.calibrated, strict=True) if x > t]


def test_run_restarts_a_killed_fusion_and_sigint_leaves_no_process(tmp_path) -> None:
    clinic = Clinic(tmp_path, site="runtest", units=1)
    anchor = f"tcp/127.0.0.1:{free_port()}"
    host = open_zenoh(ZenohSettings(listen=[anchor], connect=[]))
    watch = open_zenoh(ZenohSettings(connect=[anchor]))
    sim = None
    try:
        health = Tap(watch, keys.health_any(clinic.site))
        segments = Arrivals(watch, keys.data_any(clinic.site, "segment"))
        run = clinic.start(anchor)
        clinic.wait_ready(health)
        kids = children_of(run.pid)
        names = sorted(c.split("services.cli ")[1].split()[0] for c in kids.values())
        assert names == ["console", "fusion", "ingest", "kinematics", "recorder"]

        sim = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *clinic.sim_args("--duration", "20")],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
        )
        assert wait_for(lambda: len(segments.after(0)) > 50, 20), "no segment data"
        # `kinestream status` sees every service report, and nothing wrong.
        st = subprocess.run(
            [sys.executable, "-m", "services.cli", "status", "--site", clinic.site,
             "--connect", anchor, "--wait", "2.5"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert st.returncode == 0, st.stdout + st.stderr
        listed = [ln.split()[0] for ln in st.stdout.splitlines() if ln.startswith("  ")]
        # The console `kinestream run` starts reports too (optional in status: listed last).
        assert listed == ["ingest", "fusion", "kinematics", "recorder", "console"], st.stdout
        assert st.stdout.rstrip().endswith("ok")
        # Killed after the auto-calibration (5 s static pose) and a state save (every second):
        # each bed's calibration in fusion's state directory (`kinestream run`: <data>/.state).
        assert wait_for(lambda: any(segments.calibrated_after(0)), 20), "never calibrated"
        state = clinic.data / ".state" / clinic.site
        saved = [state / f"{b.id}.json" for b in clinic.clinic.beds] + [state / "last-data.0.json"]
        assert wait_for(lambda: all(p.exists() for p in saved), 10), "calibrations not saved"
        fusion = next(p for p, c in kids.items() if " fusion " in f"{c} ")
        t_kill = time.monotonic()
        os.kill(fusion, signal.SIGKILL)
        # Data flows again: segments from the restarted fusion process (past in-flight ones).
        assert wait_for(lambda: segments.after(t_kill + 0.1), 10), "fusion never came back"
        back_after_s = segments.after(t_kill + 0.1)[0] - t_kill
        # How soon is a figure of benchmarks/faults.py (a loaded host stretches it), not a
        # test assertion: here the restarted process must deliver, calibrated, and no other.
        print(f"fusion killed; segment data again after {back_after_s:.2f} s")
        # The restarted fusion kept the session's calibration (no new still pose needed).
        assert all(segments.calibrated_after(t_kill + 0.1)[:20])
        new = children_of(run.pid)
        assert fusion not in new and len(new) == 5
        sim.wait(timeout=60)

        everyone = set(children_of(run.pid))
        run.send_signal(signal.SIGINT)
        run.wait(timeout=40)
        assert run.returncode == 0
        assert not [p for p in everyone if alive(p)], "a child survived SIGINT"
        st = subprocess.run(
            [sys.executable, "-m", "services.cli", "status", "--site", clinic.site,
             "--connect", anchor, "--wait", "1.5"],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert st.returncode == 1 and "no fusion is running" in st.stdout, st.stdout
        # The recorder closed its file on the way out: it is whole (has a summary section).
        files = clinic.recordings()
        assert files and not open_recording(files[-1]).torn
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
        if clinic.run is not None:
            stop(clinic.run, timeout=60)
        watch.close()
        host.close()


@pytest.mark.timeout(300)
def test_demo_records_both_patients_and_writes_exports_and_reports(tmp_path) -> None:
    out = tmp_path / "demo"
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--out", str(out), "--duration", "30"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "[5/5]" in res.stdout
    files = sorted((out / "data").rglob("*.mcap"))
    assert [f.parent.name for f in files] == ["bed-1", "bed-2"]
    sides = {}
    for f in files:
        t_ns, angles = open_recording(f).joint_angles()
        side = "right" if "right_elbow_flexion_deg" in angles else "left"
        flexion = angles[f"{side}_elbow_flexion_deg"]
        assert len(t_ns) > 900  # 30 s at 60 Hz, after calibration
        assert np.nanmax(flexion) > 80  # the flexions to ~90°
        sides[f.parent.name] = side
        topic = next(iter(open_recording(f).batch_arrays(batches.JOINT)))
        assert keys.parse(topic)["bed"] == f.parent.name
    assert sides == {"bed-1": "right", "bed-2": "left"}
    for bed in ("bed-1", "bed-2"):
        csv = (out / "exports" / f"{bed}.csv").read_text().splitlines()
        assert csv[0].startswith("t_s,") and len(csv) > 900
        pngs = list((out / "reports" / bed).glob("*.png"))
        assert pngs and pngs[0].stat().st_size > 20_000
        assert list((out / "reports" / bed).glob("*.html"))
    assert "Elbow flexion-extension" in res.stdout  # the validation table
