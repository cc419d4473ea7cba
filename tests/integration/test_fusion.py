"""Real `kinestream fusion` processes on loopback: simulator -> ingest -> fusion for two beds,
calibrate/assign commands, and load sharing between two workers."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from schemas import bundles, keys
from schemas.batches import FLAG_CALIBRATED, IMU, ORIENTATION, SEGMENT
from schemas.config import parse_clinic_config
from schemas.messages import (
    AssignmentReply,
    Calibration,
    FusionHealth,
    SessionEvent,
    from_bytes,
)
from services.simulator.core import simulate_session
from tests.bundles_support import bundle
from tests.conftest import free_port, kinestream, routed, service_env, stop, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

SITE = "ftest"


class Collector:
    """Everything fusion publishes for the site."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.segments: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
        self.orientations: dict[tuple[str, str], list[np.ndarray]] = defaultdict(list)
        # (stage, owner, name) -> the fusion instances whose bundles carried that stream
        self.publishers: dict[tuple[str, str, str], set[str]] = defaultdict(set)
        self.calibrations: list[Calibration] = []
        self.events: list[SessionEvent] = []
        self.health: dict[str, FusionHealth] = {}  # the newest report of each instance
        self.reports: dict[str, list[FusionHealth]] = defaultdict(list)  # all, in order
        self.assignments: list[AssignmentReply] = []  # published on control/assignment/current
        self.ingest_health = 0
        self.sub = session.declare_subscriber(keys.site_all(SITE), self._on)

    def _on(self, s) -> None:
        key = str(s.key_expr)
        parts = keys.parse(key)
        payload = s.payload.to_bytes()
        with self.lock:
            if parts["scope"] == "data" and parts["stage"] in ("segment", "orientation"):
                stage = parts["stage"]
                to = self.segments if stage == "segment" else self.orientations
                for st in bundles.decode_streams(payload):
                    assert st.kind is (SEGMENT if stage == "segment" else ORIENTATION)
                    to[(st.owner, st.name)].append(st.samples.copy())
                    self.publishers[(stage, st.owner, st.name)].add(parts["instance"])
            elif parts["scope"] == "bed" and parts["leaf"] == "calibration":
                self.calibrations.append(from_bytes(Calibration, payload))
            elif parts["scope"] == "bed" and parts["leaf"] == "event":
                self.events.append(from_bytes(SessionEvent, payload))
            elif parts["scope"] == "health" and parts["service"] == "fusion":
                h = self.health[parts["instance"]] = from_bytes(FusionHealth, payload)
                self.reports[parts["instance"]].append(h)
            elif parts["scope"] == "health" and parts["service"] == "ingest":
                self.ingest_health += 1
            elif key == keys.assignment_current(SITE):
                self.assignments.append(from_bytes(AssignmentReply, payload))

    def segment(self, bed: str, seg: str) -> np.ndarray:
        with self.lock:
            parts = list(self.segments.get((bed, seg), []))
        return np.concatenate(parts) if parts else SEGMENT.empty(0)

    def assigned_beds(self) -> list[list[str]]:
        """The bed ids of every assignment fusion published, in order."""
        with self.lock:
            return [[b.id for b in a.config.beds] for a in self.assignments]

    def ok_calibrations(self) -> list[Calibration]:
        with self.lock:
            return [c for c in self.calibrations if c.ok]

    def segment_samples(self) -> int:
        with self.lock:
            return sum(len(a) for parts in self.segments.values() for a in parts)

    def settled(
        self, instances, *, since_ns: int, timeout: float = 20.0
    ) -> dict[str, FusionHealth]:
        """Once the input has stopped (host time `since_ns`): each instance's newest report,
        when its last two reports after `since_ns` count the same samples in and out (nothing
        was left to fuse between them)."""

        def still() -> dict[str, FusionHealth] | None:
            with self.lock:
                after = {i: [h for h in self.reports[i] if h.t_ns > since_ns] for i in instances}
            flow = lambda h: (h.samples_in, h.samples_out)  # noqa: E731
            if all(len(r) >= 2 and flow(r[-1]) == flow(r[-2]) for r in after.values()):
                return {i: r[-1] for i, r in after.items()}
            return None

        return wait_for(still, timeout, what=f"fusion {sorted(instances)} settled after the input")


@pytest.fixture
def procs():
    started: list = []
    yield started
    for p in started:
        out = stop(p)
        assert "Traceback" not in out, out


def write_config(tmp_path: Path, port: int) -> Path:
    cfg = tmp_path / "clinic.toml"
    p = kinestream(
        ["simulate", "--dry-run", "--units", "2", "--port", str(port), "--site", SITE,
         "--write-config", str(cfg)]
    )  # fmt: skip
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0 and cfg.exists(), out
    return cfg


def test_simulator_ingest_fusion_two_beds_calibrated_and_a_refusal(
    anchor, zsession, tmp_path, procs
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    cfg = write_config(tmp_path, port)
    col = Collector(zsession)
    env = service_env(anchor)
    procs.append(kinestream(["ingest", "-c", str(cfg)], env=env))
    procs.append(kinestream(["fusion", "-c", str(cfg)], env=env))
    assert wait_for(lambda: "0" in col.health and col.ingest_health > 0, timeout=30)
    # The route ingest -> fusion: a record of a unit no bed claims (a new one each time) until
    # fusion's health counts one (one publisher in ingest: what the simulator sends follows it).
    probes: list[str] = []

    def probed() -> bool:
        probes.append(f"probe-{len(probes)}")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(
                f"IMC1,{probes[-1]},0,0,1000,R,0,0,1,0,0,0,20,0,-40".encode(), ("127.0.0.1", port)
            )
        return bool(col.health["0"].unassigned_units)

    assert wait_for(probed, timeout=20, interval=0.2), f"no probe reached fusion: {col.health}"
    sim = kinestream(
        ["simulate", "--port", str(port), "--units", "2", "--duration", "12", "--seed", "4"],
        env=env,
    )
    procs.append(sim)
    # Auto-calibration: both beds, in the 5 s static pose.
    assert wait_for(lambda: len(col.ok_calibrations()) >= 2, timeout=20), col.calibrations
    beds = {c.bed: c for c in col.ok_calibrations()}
    assert set(beds) == {"bed-1", "bed-2"}
    assert all(c.trigger == "auto" and len(c.sensors) == 2 for c in beds.values())
    assert beds["bed-1"].reference == "right_forearm"
    assert beds["bed-2"].reference == "left_forearm"

    # During the flexions (the protocol moves from 5 s on): a command is refused, with why.
    def session_s() -> float:
        t = col.segment("bed-1", "right_forearm")["t_ns"]
        return (t[-1] - t[0]) / 1e9 if len(t) else 0.0

    assert wait_for(lambda: session_s() >= 7.0, timeout=20), session_s()  # the flexions
    cal = kinestream(
        ["calibrate", "-c", str(cfg), "--bed", "bed-1", "--duration", "1", "--timeout", "8"],
        env=env,
    )
    out, _ = cal.communicate(timeout=20)
    assert cal.returncode == 1, out
    assert "calibration refused: moved:" in out and "right_" in out and "°/s" in out, out
    sim_out, _ = sim.communicate(timeout=30)
    assert "simulate: sent" in sim_out
    t_sent = time.time_ns()
    refused = [c for c in col.calibrations if not c.ok]
    assert refused and refused[0].bed == "bed-1" and refused[0].reason.startswith("moved")
    assert {e.kind for e in col.events if e.bed == "bed-1"} >= {"calibrated", "calibration_refused"}
    # Segment orientations for both beds, every sample, calibrated from the calibration on:
    # once fusion has fused all it got and everything it published is here.
    h = col.settled(["0"], since_ns=t_sent)["0"]
    assert wait_for(lambda: col.segment_samples() == h.samples_out, timeout=10), (
        col.segment_samples(),
        h,
    )
    for bed, arm in (("bed-1", "right"), ("bed-2", "left")):
        t_cal = beds[bed].t_ns
        for seg in (f"{arm}_upper_arm", f"{arm}_forearm"):
            x = col.segment(bed, seg)
            assert 0.95 * 12 * 60 <= len(x) <= 12 * 60 + 1, (bed, seg, len(x))
            assert np.all(np.diff(x["t_ns"]) > 0)
            calibrated = (x["flags"] & FLAG_CALIBRATED) > 0
            assert calibrated[x["t_ns"] > t_cal + 200_000_000].all(), (bed, seg)
            assert not calibrated[x["t_ns"] < t_cal - 2_000_000_000].any(), (bed, seg)
            assert np.allclose(np.linalg.norm(x["quat"], axis=1), 1.0)
    assert h.samples_out >= 4 * 0.95 * 12 * 60 and h.decode_errors == 0
    # Unassigned: one sample of each probe from the first that found the route to the last.
    first = min(probes.index(u) for u in h.unassigned_units)
    assert set(h.unassigned_units) == set(probes[first:]), (probes, h)
    assert h.unassigned == len(probes) - first, (probes, h)
    # Each sensor's orientation stream beside its segment's, sample for sample.
    with col.lock:
        ori = {k: np.concatenate(v) for k, v in col.orientations.items()}
        seg = {k: np.concatenate(v) for k, v in col.segments.items()}
    assert len(ori) == len(seg) == 4
    assert sorted(len(x) for x in ori.values()) == sorted(len(x) for x in seg.values())
    assert {t for k in ori for t in col.publishers[("orientation", *k)]} == {"0"}


def imu_batches(sim, sensor: int, batch: int = 6) -> list[np.ndarray]:
    x = IMU.empty(sim.n)
    x["t_us"], x["seq"] = sim.t_us, np.arange(sim.n)
    x["acc"], x["gyr"], x["mag"] = sim.acc[sensor], sim.gyr[sensor], sim.mag[sensor]
    return [x[k : k + batch] for k in range(0, sim.n, batch)]


def play(zsession, units: dict[str, object], seconds: float) -> int:
    """Publish IMU batches as ingest would (receive time stamped now, every unit's streams of a
    drain in one bundle on its data key), at about real time; returns the batches per stream."""
    feeds = {(u, s): imu_batches(sim, s) for u, sim in units.items() for s in (0, 1)}
    pub = zsession.declare_publisher(keys.data(SITE, "raw", "0"))
    n = min(min(len(f) for f in feeds.values()), int(seconds * 10))
    t0 = time.monotonic()
    for k in range(n):
        streams = []
        for (unit, sensor), f in feeds.items():
            b = f[k].copy()
            b["t_host_ns"] = time.time_ns()
            streams.append((IMU, unit, sensor, b))
        pub.put(bundle(streams))
        time.sleep(max(0.0, t0 + (k + 1) * 0.1 - time.monotonic()))  # 6 samples per 100 ms
    return n


def test_assignment_changes_at_run_time(anchor, zsession, tmp_path, procs) -> None:
    cfg = write_config(tmp_path, 7700)
    col = Collector(zsession)
    env = service_env(anchor, KINESTREAM_FUSION_STATE_DIR=str(tmp_path / "state"))
    procs.append(kinestream(["fusion", "-c", str(cfg), "--no-auto-calibrate"], env=env))
    assert wait_for(lambda: "0" in col.health, timeout=30)
    # Published at start: the assignment in force, for services that follow it.
    assert wait_for(lambda: ["bed-1", "bed-2"] in col.assigned_beds(), timeout=10)
    # (`kinestream assign` asks until a worker answers: no wait for the queryable's route.)
    get = kinestream(["assign", "-c", str(cfg)], env=env)
    out, _ = get.communicate(timeout=20)
    assert get.returncode == 0 and "bed-1" in out and "imocap-sim01/1 -> left_forearm" in out, out
    # bed-2 leaves, bed-3 takes its unit as a right arm.
    new = tmp_path / "new.toml"
    text = cfg.read_text().replace('"bed-2"', '"bed-3"').replace("left_", "right_")
    new.write_text(text)
    put = kinestream(["assign", "--set", str(new)], env=env)
    out, _ = put.communicate(timeout=20)
    assert put.returncode == 0 and "bed-3" in out and "bed-2" not in out, out
    assert wait_for(lambda: any(e.kind == "assignment" for e in col.events), timeout=5)
    # The change is published: a subscriber learns it without asking.
    assert wait_for(lambda: col.assigned_beds()[-1:] == [["bed-1", "bed-3"]], timeout=5)
    # A bad replacement is refused with the field named, and changes nothing.
    bad = {"site": SITE, "beds": [{"id": "bed-x", "patient": "Jane Doe"}]}
    replies = list(zsession.get(keys.assignment_set(SITE), payload=json.dumps(bad), timeout=5))
    r = from_bytes(AssignmentReply, replies[0].ok.payload.to_bytes())
    assert not r.ok and "beds[0].patient" in r.reason
    assert [b.id for b in r.config.beds] == ["bed-1", "bed-3"]
    # The read key is read-only: a good configuration sent there changes nothing either.
    other = parse_clinic_config({"site": SITE, "beds": [{"id": "bed-4", "patient": "p-004"}]})
    replies = list(zsession.get(keys.assignment(SITE), payload=other.model_dump_json(), timeout=5))
    r = from_bytes(AssignmentReply, replies[0].ok.payload.to_bytes())
    assert not r.ok and "read-only" in r.reason and keys.assignment_set(SITE) in r.reason
    assert [b.id for b in r.config.beds] == ["bed-1", "bed-3"]
    assert col.assigned_beds()[-1] == ["bed-1", "bed-3"]
    sims = {
        "imocap-sim01": simulate_session(seed=8, duration_s=3.0),
        "nobody": simulate_session(seed=9, duration_s=3.0),
    }
    assert routed(zsession, keys.data(SITE, "raw", "0")), "fusion's raw-data subscription"
    n = play(zsession, sims, 2.5)
    assert wait_for(lambda: len(col.segment("bed-3", "right_forearm")) >= 100, timeout=10)
    assert len(col.segment("bed-2", "left_forearm")) == 0
    # The unclaimed unit's samples were counted, every one, and not published.
    assert wait_for(lambda: col.health["0"].unassigned == 2 * 6 * n, timeout=5), col.health["0"]
    assert col.health["0"].unassigned_units == ["nobody"]
    with col.lock:
        assert not [k for k in col.segments if k[0] not in ("bed-1", "bed-3")]
    # The removed bed has no calibrate queryable any more.
    cal = kinestream(["calibrate", "--site", SITE, "--bed", "bed-2", "--timeout", "2"], env=env)
    out, _ = cal.communicate(timeout=20)
    assert cal.returncode == 1 and "no fusion worker answered" in out, out
    # A restarted fusion (same clinic file, same state directory) keeps the new assignment.
    assert "Traceback" not in stop(procs[0])
    # The old process publishes the assignment only at start and on a change: none in flight.
    with col.lock:
        col.assignments.clear()
    t_restart = time.time_ns()  # a report stamped later is the new process's
    procs.append(kinestream(["fusion", "-c", str(cfg), "--no-auto-calibrate"], env=env))
    assert wait_for(lambda: col.health["0"].t_ns > t_restart, timeout=30), col.health["0"]
    assert wait_for(lambda: col.assigned_beds() == [["bed-1", "bed-3"]], timeout=10)
    get = kinestream(["assign", "-c", str(cfg)], env=env)
    out, _ = get.communicate(timeout=20)
    assert get.returncode == 0 and "bed-3" in out and "bed-2" not in out, out


def test_two_workers_share_the_beds(anchor, zsession, tmp_path, procs) -> None:
    from runtime.settings import worker_of

    beds = [f"bed-{i}" for i in range(1, 7)]
    lines = [f'site = "{SITE}"', "auto_calibrate = false"]
    for i, b in enumerate(beds):
        lines += [
            "[[beds]]", f'id = "{b}"', f'patient = "p-{i}"',
            "[[beds.sensors]]", f'unit = "u{i}"', "sensor = 0", 'segment = "right_upper_arm"',
            "[[beds.sensors]]", f'unit = "u{i}"', "sensor = 1", 'segment = "right_forearm"',
        ]  # fmt: skip
    cfg = tmp_path / "six.toml"
    cfg.write_text("\n".join(lines) + "\n")
    col = Collector(zsession)
    env = service_env(anchor)
    for w in ("0", "1"):
        procs.append(
            kinestream(
                ["fusion", "-c", str(cfg), "--workers", "2", "--worker", w, "--instance", w],
                env=env,
            )
        )
    assert wait_for(lambda: {"0", "1"} <= set(col.health), timeout=30)
    # The routes to both workers: each bed's command subscriber lives on its owner only, and
    # each worker declares it after its raw-data subscriber (in order, on the same links).
    assert routed(
        zsession, keys.data(SITE, "raw", "0"), *(keys.session_command(SITE, b) for b in beds)
    ), "both workers' subscriptions"
    sims = {f"u{i}": simulate_session(seed=40 + i, duration_s=2.0) for i in range(6)}
    sims["stray"] = simulate_session(seed=39, duration_s=2.0)  # no bed claims it
    n = play(zsession, sims, 1.5)
    t_sent = time.time_ns()
    assert n == 15
    assert wait_for(lambda: all(len(col.segment(b, "right_forearm")) >= 60 for b in beds), 10)
    owners = {b: worker_of(b, 2) for b in beds}
    assert set(owners.values()) == {0, 1}
    final = col.settled(["0", "1"], since_ns=t_sent)
    for w in (0, 1):
        mine = sum(1 for b in beds if owners[b] == w)
        h = final[str(w)]
        # Each worker heard every unit and kept its own beds' sensors, every sample of them.
        assert h.sensors == 2 * mine and h.samples_in == 2 * mine * n * 6, h
        assert h.decode_errors == 0, h
    # Worker 0 alone counts the unit no bed claims (every worker hears it): none twice.
    assert final["0"].unassigned == 2 * n * 6 and final["0"].unassigned_units == ["stray"]
    assert final["1"].unassigned == 0 and final["1"].unassigned_units == []
    # Each bed's segments and its units' orientations come from its own worker only.
    with col.lock:
        pubs = dict(col.publishers)
    for i, b in enumerate(beds):
        for seg in ("right_upper_arm", "right_forearm"):
            assert pubs[("segment", b, seg)] == {str(owners[b])}, (b, seg)
        for sensor in ("0", "1"):
            assert pubs[("orientation", f"u{i}", sensor)] == {str(owners[b])}, (b, sensor)
    assert not [k for k in pubs if k[1] == "stray"]
