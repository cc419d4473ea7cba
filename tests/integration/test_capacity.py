"""A short high-rate burst through the whole `kinestream run`: nothing lost (issue 9).

The sender and its pre-encoded datagrams are `benchmarks/capacity.py`'s (the benchmark ramps
the same load far higher and times it; here only counts are checked): every datagram sent is
received by ingest, every raw sample is in its bed's MCAP file, every frame after the bed's
calibration has its joint angles, live on Zenoh and recorded (so does every frame before).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from recording.reader import ScanResult, scan
from runtime.transport import ZenohSettings
from runtime.transport import open_session as open_zenoh
from schemas import bundles, keys
from schemas.messages import IngestHealth, from_bytes
from tests.benchmarks_support import benchmark
from tests.conftest import free_port, kinestream, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]
BEDS = 24  # x 2 sensors x 120 Hz = 5,760 samples/s, 2,880 datagrams/s
SECONDS = 12.0  # the 5 s still pose (calibration), then movement


class Live:
    """Joint samples per (bed, joint) and the newest ingest health report, as published."""

    def __init__(self, session, site: str) -> None:
        self.joints: dict[tuple[str, str], list[np.ndarray]] = {}
        self.ingest: IngestHealth | None = None
        self.services: set[str] = set()
        self._lock = threading.Lock()
        session.declare_subscriber(keys.data_any(site, "joint"), self._on_joint)
        session.declare_subscriber(keys.health_any(site), self._on_health)

    def _on_joint(self, sample) -> None:
        with self._lock:
            for s in bundles.decode_streams(sample.payload.to_bytes()):
                self.joints.setdefault((s.owner, s.name), []).append(s.samples["t_ns"].copy())

    def _on_health(self, sample) -> None:
        service = keys.parse(str(sample.key_expr))["service"]
        with self._lock:
            self.services.add(service)
            if service == "ingest":
                self.ingest = from_bytes(IngestHealth, sample.payload.to_bytes())

    def joint_t(self, bed: str, joint: str) -> np.ndarray:
        with self._lock:
            parts = self.joints.get((bed, joint), [])
            return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def test_a_high_rate_burst_loses_nothing(tmp_path: Path) -> None:
    cap = benchmark("capacity")
    shape = cap.make_shape("arm")
    udp = free_port(kind=2)
    clinic = tmp_path / "clinic.toml"
    clinic.write_text(cap.clinic_toml(shape, BEDS, port=udp))
    wire = cap.build_wire(shape, BEDS, cycle_s=12, n_patterns=4, seed=5)
    wire_path = tmp_path / "wire.npz"
    cap.save_wire(wire, wire_path)
    anchor = f"tcp/127.0.0.1:{free_port()}"
    data = tmp_path / "data"
    watch = open_zenoh(ZenohSettings(connect=[anchor]))
    run = kinestream(
        ["run", "--config", str(clinic), "--data", str(data), "--connect", anchor,
         "--log-level", "WARNING"]
    )  # fmt: skip
    try:
        live = Live(watch, cap.SITE)
        services = {"ingest", "fusion", "kinematics", "recorder"}
        assert wait_for(lambda: services <= live.services, timeout=60), live.services
        sender = cap.Sender(wire_path, udp, SECONDS, tmp_path / "sent.json")
        sender.go()
        sent = sender.result(timeout_s=SECONDS + 60)
        assert sent["failed"] == 0 and sent["records"] == BEDS * 2 * round(SECONDS * 120)
        # Ingest received every record (its counters, summed over the sensors).
        assert wait_for(
            lambda: (
                live.ingest is not None
                and sum(s.received for s in live.ingest.sensors) == sent["records"]
            ),
            timeout=30,
        ), live.ingest
        h = live.ingest
        assert h.rx_dropped == 0 and sum(s.lost for s in h.sensors) == 0 and not h.rejected
        # The joints of the frames sent after each bed's calibration (frames_after maps the
        # unit clock to the session clock with the recorded orientations), live on Zenoh.
        # Wait until every joint sample of the last frames is out, then stop and count.
        last_ns = sent["t_end_wall_ns"]
        assert wait_for(
            lambda: all(
                len(t := live.joint_t(cap.bed_id(b), "right_elbow")) and t.max() >= last_ns - 2e8
                for b in range(BEDS)
            ),
            timeout=30,
        )
    finally:
        out = stop(run, timeout=60)
        watch.close()
    print(out)  # all of it on a failure (an assertion message's repr is cut short)
    assert "Traceback" not in out, out
    calibrated = 0
    for b in range(BEDS):
        bed = cap.bed_id(b)
        rec = cap.read_recordings(data / cap.SITE / bed)
        assert rec.torn == 0 and rec.files >= 1, (bed, _why_torn(data / cap.SITE / bed), out)
        unit = cap.unit_id(b)
        per_sensor = sent["records_per_unit"][b] // 2
        assert rec.raw == {(unit, 0): per_sensor, (unit, 1): per_sensor}, bed
        if rec.calibration_ns is None:
            continue
        calibrated += 1
        # Every frame sent has its joint angles (kinematics computes them before the
        # calibration too, with the nominal mounts), live on Zenoh and recorded, each once.
        n_frames = sent["frames_per_unit"][b]
        got_rec = np.sort(rec.joints["right_elbow"])
        got_live = np.sort(live.joint_t(bed, "right_elbow"))
        assert len(got_rec) == n_frames == per_sensor, bed
        assert np.array_equal(got_rec, got_live), bed
        assert len(np.unique(got_rec)) == n_frames, bed
    assert calibrated == BEDS  # the still pose calibrates every bed


def _why_torn(bed_dir: Path) -> dict[str, tuple[str, int, int]]:
    """Each torn file of a bed: why reading stopped, where, and the file's size."""
    out = {}
    for path in sorted(bed_dir.glob("*.mcap")):
        res = ScanResult()
        for _ in scan(path, result=res):
            pass
        if res.torn:
            out[path.name] = (res.error, res.good_bytes, path.stat().st_size)
    return out
