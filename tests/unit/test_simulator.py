"""Device simulator: truth trajectory, sensor physics, IMC1 text, impairments, output files."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
import socket
import subprocess
import sys
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.config import load_clinic_config
from schemas.quat import to_rotation
from services.cli import main as cli_main
from services.simulator.core import MOUNT_NOMINAL_DEG, G, SimSession, simulate_session
from services.simulator.impair import plan_impairments
from services.simulator.motive import R_MB
from services.simulator.wire import SEQ_MOD, format_frames
from tests.conftest import ROOT, SHARED

P = np.diag([1.0, 1.0, -1.0])
# A tiny IMC1 record matcher for these tests (the real parser belongs to ingest).
RECORD = re.compile(
    r"^IMC1,(?P<unit>[A-Za-z0-9_-]{1,32}),(?P<sensor>\d{1,2}),(?P<seq>\d+),(?P<t_us>\d+),"
    r"(?P<kind>[RQES]),(?P<values>.+)$"
)
NUMBER = re.compile(r"^-?\d+(\.\d+)?(e[-+]?\d+)?$")


def parse(line: str) -> dict:
    m = RECORD.match(line)
    assert m, line
    d = m.groupdict()
    if d["kind"] != "S":
        fields = d["values"].split(",")
        assert all(NUMBER.match(f) for f in fields), line
        d["values"] = np.array([float(f) for f in fields])
    return d


@pytest.fixture(scope="module")
def right() -> SimSession:
    return simulate_session(arm="right", rate_hz=60.0, seed=7)


@pytest.fixture(scope="module")
def left() -> SimSession:
    return simulate_session(arm="left", rate_hz=60.0, seed=7)


def elbow_angles(s: SimSession) -> np.ndarray:
    """(N, 3) ZXY degrees recomputed from sensor quats and the true mounts (docs convention)."""
    r_ea = [to_rotation(s.sensor_quat[i]) * to_rotation(s.mount_true[i]).inv() for i in (0, 1)]
    m = (r_ea[0].inv() * r_ea[1]).as_matrix()
    if s.arm == "left":
        m = P @ m @ P
    return np.rad2deg(Rotation.from_matrix(m).as_euler("ZXY"))


# --- truth trajectory --------------------------------------------------------------------------


def test_protocol_truth_angles(right: SimSession) -> None:
    flex = right.angles["right_elbow_flexion_deg"]
    pron = right.angles["right_forearm_pronation_deg"]
    static = right.t_s < 5.0
    assert np.all(right.phase[static] == "static")
    assert np.all(flex[static] == 0.0) and np.all(pron[static] == 0.0)
    assert 60.0 <= right.t_s[-1] <= 75.0
    counts = Counter(e for e, _, _ in right.reps)
    assert counts == {"flexion_90": 5, "flexion_max": 5, "pronation": 5}
    for exercise, t0, t1 in right.reps:
        inside = (right.t_s >= t0) & (right.t_s <= t1)
        assert np.all(right.phase[inside] == exercise)
        f, p = flex[inside], pron[inside]
        if exercise == "flexion_90":
            assert 85.0 <= f.max() <= 95.0 and abs(f[0]) < 1.0 and abs(f[-1]) < 1.0
        elif exercise == "flexion_max":
            assert 135.0 <= f.max() <= 145.0
        else:
            assert np.all(np.abs(f - 90.0) <= 5.0)  # elbow at 90 ± 5 (paper section 3.2)
            assert 70.0 <= p.max() <= 80.0 and -85.0 <= p.min() <= -75.0
    assert set(np.unique(right.phase)) == {
        "static",
        "flexion_90",
        "flexion_max",
        "pronation",
        "transition",
    }
    # The end is static at 0 again.
    assert right.phase[-1] == "static" and flex[-1] == 0.0 and pron[-1] == 0.0


def test_duration_truncates_and_clock(right: SimSession) -> None:
    s = simulate_session(seed=7, duration_s=3.0, rate_hz=30.0, clock_drift_ppm=50.0)
    assert s.n == 91 and s.t_s[-1] == pytest.approx(3.0 / (1 + 50e-6))
    assert s.reps == []
    # The unit clock ticks exactly 1/rate on its own clock; true time runs 50 ppm slower.
    assert np.all(np.diff(s.t_us) >= 33333) and np.all(np.diff(s.t_us) <= 33334)
    np.testing.assert_allclose(s.unit_time_to_true(s.t_us), s.t_s, atol=1e-6)
    assert s.t_us.dtype == np.int64
    # Same seed, same trajectory whatever the rate and arm.
    np.testing.assert_allclose(
        right.angles["right_elbow_flexion_deg"][:180:2], s.angles["right_elbow_flexion_deg"][:90]
    )


@pytest.mark.parametrize("arm", ["right", "left"])
def test_sensor_quats_and_true_mounts_reproduce_truth(arm: str, right, left) -> None:
    s = right if arm == "right" else left
    e = elbow_angles(s)
    assert np.abs(e[:, 0] - s.angles[f"{arm}_elbow_flexion_deg"]).max() < 1e-6
    assert np.abs(e[:, 2] - s.angles[f"{arm}_forearm_pronation_deg"]).max() < 1e-6
    assert np.abs(e[:, 1]).max() < 1e-6  # no carrying angle in the model
    # The true mounts differ from the nominal ones by the misalignment (3° default).
    nominal = Rotation.from_euler("XYZ", MOUNT_NOMINAL_DEG, degrees=True)
    mis = np.rad2deg((to_rotation(s.mount_true) * nominal.inv()).magnitude())
    np.testing.assert_allclose(mis, 3.0, atol=1e-9)


def test_left_arm_is_the_mirror_image(right, left) -> None:
    """Same seed: the left forearm's position in the body frame mirrors the right one's."""
    from services.simulator.body import body_frame_facing

    def in_body(s: SimSession) -> np.ndarray:
        return body_frame_facing(np.deg2rad(s.heading_deg)).inv().apply(s.sensor_pos[1])

    a = simulate_session(arm="right", seed=3, sway_deg=0.0)
    b = simulate_session(arm="left", seed=3, sway_deg=0.0)
    pa, pb = in_body(a), in_body(b)
    np.testing.assert_allclose(pa[:, :2], pb[:, :2], atol=1e-9)
    np.testing.assert_allclose(pa[:, 2], -pb[:, 2], atol=1e-9)
    # At maximal flexion the forearm sensor is in front of the elbow, for both arms.
    k = np.argmax(a.angles["right_elbow_flexion_deg"])
    assert pa[k, 0] > 0.1 and pb[k, 0] > 0.1


# --- sensor physics ----------------------------------------------------------------------------


def test_signals_at_rest(right: SimSession) -> None:
    rest = right.t_s < 4.9
    n = rest.sum()
    for i in (0, 1):
        acc_norm = np.linalg.norm(right.acc[i, rest], axis=1)
        assert abs(acc_norm.mean() - G) < 0.01
        # +1 g along the axis pointing up, in the sensor frame.
        up_s = to_rotation(right.sensor_quat[i, 0]).inv().apply([0, 0, 1.0])
        np.testing.assert_allclose(right.acc[i, rest].mean(0) / G, up_s, atol=2e-3)
        # Gyroscope = bias (0.5 °/s) + white noise (0.01 rad/s).
        assert np.linalg.norm(right.gyro_bias[i]) == pytest.approx(np.deg2rad(0.5))
        np.testing.assert_allclose(
            right.gyr[i, rest].mean(0), right.gyro_bias[i], atol=4 * 0.01 / np.sqrt(n)
        )
        assert right.gyr[i, rest].std(0) == pytest.approx([0.01] * 3, rel=0.2)
        mag_norm = np.linalg.norm(right.mag[i, rest], axis=1).mean()
        assert mag_norm == pytest.approx(np.hypot(25.0, 40.0), abs=0.1)


def test_gyro_and_acc_match_the_motion() -> None:
    s = simulate_session(seed=11, rate_hz=120.0, noise=0.0, gyro_bias_dps=0.0)
    dt = np.diff(s.t_s)[:, None]
    for i in (0, 1):
        r = to_rotation(s.sensor_quat[i])
        omega_fd = (r[:-1].inv() * r[1:]).as_rotvec() / dt
        # Sample k reports the mean rate over (t_{k-1}, t_k] (the MPU's low-pass, half a
        # sample of delay): integrating it reproduces the orientation exactly.
        assert np.abs(omega_fd - s.gyr[i, 1:]).max() < 1e-6  # rad/s, peaks are ~3.5 rad/s
        # Specific force rotated to ENU minus gravity = d²p/dt² of the sensor's position.
        f_e = r.apply(s.acc[i]) - [0, 0, G]
        p = s.sensor_pos[i]
        a_fd = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt[1:] ** 2
        assert np.abs(a_fd - f_e[1:-1]).max() < 0.05
    assert np.abs(s.gyr[1]).max() > 2.0  # the forearm really moves
    # The motion is real: the forearm's specific force departs from 1 g during the reps.
    assert np.abs(np.linalg.norm(s.acc[1], axis=1) - G).max() > 1.0
    assert np.rad2deg(np.linalg.norm(s.gyr[1], axis=1)).max() > 100.0


def test_mag_disturbance() -> None:
    clean = simulate_session(seed=5, noise=0.0)
    dist = simulate_session(seed=5, noise=0.0, mag_disturbance=True)
    assert 0 < dist.mag_disturbed.sum() < dist.n / 2
    delta = np.linalg.norm(dist.mag[0] - clean.mag[0], axis=1)
    assert delta[~dist.mag_disturbed].max() < 1e-9
    assert 19.0 < delta.max() <= 20.0 + 1e-9
    np.testing.assert_allclose(dist.acc, clean.acc)


# --- IMC1 wire text ----------------------------------------------------------------------------


def test_wire_kind_r_units_and_seq(right: SimSession) -> None:
    start = (SEQ_MOD - 50, 12)
    w = format_frames(right, unit="imocap-sim00", kind="R", seq_start=start)
    recs = [parse(line) for lines in w.lines for line in lines]
    data = [r for r in recs if r["kind"] == "R"]
    status = [r for r in recs if r["kind"] == "S"]
    assert len(data) == 2 * right.n
    assert len(status) == int(np.ceil(right.n / 60))
    assert all(len(w.payload(d)) <= 1472 for d in range(len(w.lines)))
    assert all(s["sensor"] == "0" and "rate=60" in s["values"] for s in status)
    for i in (0, 1):
        v = np.stack([r["values"] for r in data if r["sensor"] == str(i)])
        np.testing.assert_allclose(v[:, :3] * G, right.acc[i], rtol=1e-5, atol=1e-5 * G)
        np.testing.assert_allclose(np.deg2rad(v[:, 3:6]), right.gyr[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(v[:, 6:], right.mag[i], rtol=1e-5, atol=1e-4)
        t_us = [int(r["t_us"]) for r in data if r["sensor"] == str(i)]
        assert t_us == right.t_us.tolist()
        # seq +1 per record of this sensor (status records included), wrapping at 2^32.
        seqs = np.array([int(r["seq"]) for r in recs if r["sensor"] == str(i)])
        assert seqs[0] == start[i] and np.all(seqs < SEQ_MOD)
        assert np.all(np.diff(seqs) % SEQ_MOD == 1)
    assert (w.sensors.sum(0) == [right.n + len(status), right.n]).all()


@pytest.mark.parametrize("kind", ["Q", "E"])
def test_wire_orientation_kinds(kind: str, left: SimSession) -> None:
    w = format_frames(left, unit="u1", kind=kind, rng=np.random.default_rng(0))
    data = [parse(line) for lines in w.lines for line in lines]
    data = [r for r in data if r["kind"] == kind]
    for i in (0, 1):
        v = np.stack([r["values"] for r in data if r["sensor"] == str(i)])
        if kind == "Q":
            assert v.shape[1] == 4
            assert np.abs(np.linalg.norm(v, axis=1) - 1.0).max() < 1e-3
            r = to_rotation(v)
        else:
            assert v.shape[1] == 3
            r = Rotation.from_euler("ZYX", v, degrees=True)
        err = np.rad2deg((r * to_rotation(left.sensor_quat[i]).inv()).magnitude())
        assert 0.1 < np.sqrt(np.mean(err**2)) < 0.6  # small on-board-filter error
        assert err.max() < 2.0


def test_impairment_plan_counts() -> None:
    rng = np.random.default_rng(1)
    plan = plan_impairments(20_000, loss=0.1, dup=0.05, reorder=0.05, rng=rng)
    n_sent = len(plan.order)
    assert n_sent == (~plan.dropped).sum() + plan.duplicated.sum()
    assert set(plan.order.tolist()) == set(np.flatnonzero(~plan.dropped).tolist())
    assert not (plan.dropped & (plan.duplicated | plan.reordered)).any()
    assert plan.dropped.mean() == pytest.approx(0.1, abs=0.01)
    assert plan.duplicated.mean() == pytest.approx(0.05 * 0.9, abs=0.01)
    # A reordered datagram arrives exactly one place after its successor.
    uniq = plan.order[np.r_[True, plan.order[1:] != plan.order[:-1]]]
    pos = {d: k for k, d in enumerate(uniq.tolist())}
    for d in np.flatnonzero(plan.reordered)[:200]:
        later = uniq[pos[d] - 1]
        assert later > d and pos[d] >= 1
    late = sum(1 for k in range(1, len(uniq)) if uniq[k] < uniq[:k].max())
    assert late == plan.reordered.sum()
    none = plan_impairments(100, rng=rng)
    assert none.order.tolist() == list(range(100))


# --- the command and its files -----------------------------------------------------------------


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory) -> tuple[Path, str]:
    """One dry run's files (each test may run alone) and what it printed."""
    d = tmp_path_factory.mktemp("sim")
    args = ["simulate", "--dry-run", "--units", "2", "--rate", "60", "--duration", "20"]
    args += ["--loss", "0.05", "--dup", "0.05", "--reorder", "0.05", "--seed", "4"]
    args += ["--truth", str(d / "truth.npz"), "--motive", str(d / "take.csv")]
    args += ["--sent-log", str(d / "sent.txt"), "--summary-json", str(d / "summary.json")]
    args += ["--write-config", str(d / "clinic.toml"), "--site", "clinic-sim", "--port", "7711"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli_main(args) == 0
    return d, out.getvalue()


def test_summary_matches_sent_log(dry_run) -> None:
    d, out = dry_run
    summary = json.loads((d / "summary.json").read_text())
    lines = (d / "sent.txt").read_text().splitlines()
    assert f"{summary['datagrams']} datagrams, {summary['records']} records" in out
    assert len(lines) == summary["records"]
    recs = [parse(line) for line in lines]
    assert [u["unit"] for u in summary["units"]] == ["imocap-sim00", "imocap-sim01"]
    assert [u["arm"] for u in summary["units"]] == ["right", "left"]
    for u in summary["units"]:
        for s in u["sensors"]:
            key = (u["unit"], str(s["sensor"]))
            mine = [(r["seq"], r["kind"]) for r in recs if (r["unit"], r["sensor"]) == key]
            copies = Counter(mine)
            assert s["generated"] == s["sent_unique"] + s["dropped"]
            assert s["sent_unique"] == len(copies)
            assert s["duplicated"] == len(mine) - len(copies)
            assert s["dropped"] > 0 and s["duplicated"] > 0 and s["reordered"] > 0
            # Generated: one record per frame (plus status records on sensor 0).
            assert s["generated"] == 20 * 60 + 1 + s["status"]
            assert s["status"] == (21 if s["sensor"] == 0 else 0)
            # Late records: behind the newest seq seen (seq wraps, so unwrap first).
            seqs = np.unwrap(np.array([int(q) for q, _ in mine], dtype=float), period=SEQ_MOD)
            first = np.r_[True, np.diff(seqs) != 0]  # ignore back-to-back duplicates
            behind = seqs[first] < np.maximum.accumulate(seqs[first])
            assert behind.sum() == s["reordered"]
    # The truth file: per-unit keys and the protocol truth.
    truth = np.load(d / "truth.npz")
    assert truth["units"].tolist() == ["imocap-sim00", "imocap-sim01"]
    assert str(truth["imocap-sim01/arm"]) == "left"
    assert truth["imocap-sim01/left_elbow_flexion_deg"].shape == truth["imocap-sim01/t_s"].shape
    assert truth["imocap-sim00/segment_quat/right_forearm"].shape[1] == 4
    assert 0.0 <= float(truth["imocap-sim00/motive_t0_s"]) < 0.5


def test_written_config_loads(dry_run) -> None:
    d, _ = dry_run
    clinic = load_clinic_config(d / "clinic.toml")
    assert clinic.site == "clinic-sim" and clinic.auto_calibrate
    assert clinic.ingest == {"host": "127.0.0.1", "port": 7711}
    assert [(b.id, b.patient) for b in clinic.beds] == [("bed-1", "p-001"), ("bed-2", "p-002")]
    s = clinic.beds[1].sensors
    assert [(x.unit, x.sensor, x.segment) for x in s] == [
        ("imocap-sim01", 0, "left_upper_arm"),
        ("imocap-sim01", 1, "left_forearm"),
    ]
    assert s[0].mount_deg == (0, 0, 90) and s[1].mount_deg == (180, 0, 90)


def _header(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return [row for _, row in zip(range(7), csv.reader(f), strict=False)]


def test_motive_csv_layout_and_content(dry_run) -> None:
    d, _ = dry_run
    path = d / "take.csv"
    sample = SHARED / "data/optitrack/sample_optitrack_take.csv"
    ours = _header(path)
    if sample.is_file():
        ref = _header(sample)
        assert ours[0][0::2] == ref[0][0::2]  # the same metadata keys, in the same order
        assert ours[1] == ref[1] == []
        assert ours[6][:2] == ref[6][:2] == ["Frame", "Time"]
        # A rigid body's 8 columns look exactly like the sample's.
        for row in (2, 5, 6):
            assert ours[row][2:10] == ref[row][2:10]
        for f in (path, sample):  # CRLF line ends, as Motive writes them
            assert all(line.endswith(b"\r") for line in f.read_bytes().split(b"\n")[:9])
    names = ours[3]
    bodies = ["imocap-sim00:upper_arm", "imocap-sim00:forearm"]
    bodies += ["imocap-sim01:upper_arm", "imocap-sim01:forearm"]
    assert [names[2 + 8 * k] for k in range(4)] == bodies
    data = np.loadtxt(path, delimiter=",", skiprows=7)
    assert data.shape[1] == 2 + 8 * 4
    np.testing.assert_allclose(np.diff(data[:, 1]), 1 / 120, atol=1e-6)
    assert data[0, 1] == 0.0
    quats = [data[:, 2 + 8 * k : 6 + 8 * k] for k in range(4)]
    for q in quats:
        assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-5
    # Right arm at -X, left arm (of the second patient) at +X of its patient's origin.
    assert data[0, 6] < 0 and data[0, 6 + 16] > 1.5
    # Optical elbow angles agree with the IMU truth once the time offset is applied.
    truth = np.load(d / "truth.npz")
    for k, u in enumerate(["imocap-sim00", "imocap-sim01"]):
        arm = str(truth[f"{u}/arm"])
        rel = Rotation.from_quat(quats[2 * k]).inv() * Rotation.from_quat(quats[2 * k + 1])
        m = (R_MB.inv() * rel * R_MB).as_matrix()
        if arm == "left":
            m = P @ m @ P
        e = np.rad2deg(Rotation.from_matrix(m).as_euler("ZXY"))
        t_s = data[:, 1] - float(truth[f"{u}/motive_t0_s"])
        flex = np.interp(t_s, truth[f"{u}/t_s"], truth[f"{u}/{arm}_elbow_flexion_deg"])
        pron = np.interp(t_s, truth[f"{u}/t_s"], truth[f"{u}/{arm}_forearm_pronation_deg"])
        inside = (t_s > 0.1) & (t_s < truth[f"{u}/t_s"][-1] - 0.1)
        # Interpolating a 60 Hz truth bounds the agreement, plus ~0.1° optical noise.
        assert np.abs(e[inside, 0] - flex[inside]).max() < 1.0
        assert np.abs(e[inside, 2] - pron[inside]).max() < 1.0
        assert np.sqrt(np.mean((e[inside, 0] - flex[inside]) ** 2)) < 0.3


def test_simulate_sends_udp_to_loopback(tmp_path: Path) -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    port = rx.getsockname()[1]
    got: list[bytes] = []
    done = threading.Event()

    def receive() -> None:
        while True:
            try:
                got.append(rx.recv(2048))
            except TimeoutError:
                if done.is_set():
                    return

    thread = threading.Thread(target=receive)
    thread.start()
    summary_path = tmp_path / "summary.json"
    try:
        proc = subprocess.run(
            [
                *(sys.executable, "-m", "services.cli", "simulate", "--speed", "max"),
                *("--duration", "3", "--port", str(port), "--summary-json", str(summary_path)),
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        done.set()
        thread.join(timeout=10)
        rx.close()
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(summary_path.read_text())
    # 2 units x (181 frames + 4 status datagrams).
    assert summary["datagrams"] == 2 * (3 * 60 + 1 + 4)
    assert len(got) == summary["datagrams"]
    records = [parse(line) for g in got for line in g.decode("ascii").split("\n")]
    assert len(records) == summary["records"]
    assert {r["unit"] for r in records} == {"imocap-sim00", "imocap-sim01"}
    assert f"simulate: sent {summary['datagrams']} datagrams" in proc.stdout
