"""Round trip through every service as real processes on loopback (issue 5):

simulator -> ingest -> fusion -> kinematics -> recorder, stop, read back; CSV export equals the
joint-angle messages; replay of a recording through a second pipeline reproduces its angles.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recording.reader import open_recording
from runtime.transport import ZenohSettings
from runtime.transport import open_session as open_zenoh
from schemas import batches, keys
from schemas.joints import split_joint_id
from schemas.messages import SessionCommand
from tests.bundles_support import per_stream
from tests.conftest import cli, free_port, stop
from tests.integration.pipeline_support import Clinic, Tap
from tests.unit.test_export import read_csv

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
DURATION_S = "22"  # static pose, auto-calibration and the first flexions


def _by_topic(items: list[tuple[str, bytes]], kind: batches.BatchKind) -> dict[str, np.ndarray]:
    """The `kind` streams of the bundles tapped (data keys), per stream topic (as recorded)."""
    parts: dict[str, list[np.ndarray]] = {}
    for key, payload in items:
        for topic, arr in per_stream(key, payload):
            if arr.dtype == kind.dtype:
                parts.setdefault(topic, []).append(arr)
    return {k: np.concatenate(v) for k, v in parts.items()}


def _record(clinic: Clinic, *, replay_of: Path | None = None) -> dict:
    """Run the clinic's pipeline, feed it (simulator or replay), stop it; return the taps."""
    anchor = f"tcp/127.0.0.1:{free_port()}"
    host = open_zenoh(ZenohSettings(listen=[anchor], connect=[]))
    watch = open_zenoh(ZenohSettings(connect=[anchor]))
    try:
        raw = Tap(watch, keys.data_any(clinic.site, "raw"))
        joints = Tap(watch, keys.data_any(clinic.site, "joint"))
        health = Tap(watch, keys.health_any(clinic.site))
        clinic.start(anchor)
        clinic.wait_ready(health)
        if replay_of is None:
            res = cli(*clinic.sim_args("--duration", DURATION_S), timeout=90)
        else:
            res = cli(
                "replay", str(replay_of), "--from", "raw", "--speed", "4",
                "--site", clinic.site, "--no-progress", "--connect", anchor, timeout=90,
            )  # fmt: skip
        assert res.returncode == 0, res.stdout + res.stderr
        clinic.wait_drained(health)
        stopped = len(health.snapshot())
        for bed in clinic.clinic.beds:
            cmd = SessionCommand(action="stop").to_bytes()
            watch.put(keys.session_command(clinic.site, bed.id), cmd)
        clinic.wait_closed(health, since=stopped)  # after the summary, up to 2 s later
    finally:
        out = stop(clinic.run, timeout=60) if clinic.run else ""
        watch.close()
        host.close()
    assert clinic.run.returncode == 0, out
    return {"raw": raw.snapshot(), "joints": joints.snapshot(), "log": out}


# The live functional calibration switches in at a repetition's end, which its detector places
# to within a sample or two depending on how the stream was batched; the replay check compares
# the static-calibrated pipeline, which is deterministic in data time.
STATIC_ONLY = {"KINESTREAM_KINEMATICS_FUNCTIONAL": "false"}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Clinic, dict]:
    clinic = Clinic(tmp_path_factory.mktemp("roundtrip"), site="roundtrip", env=STATIC_ONLY)
    return clinic, _record(clinic)


def test_one_recording_per_bed_holds_every_sample_ingest_published(recorded) -> None:
    clinic, taps = recorded
    files = clinic.recordings()
    assert sorted(f.parent.name for f in files) == ["bed-1", "bed-2"], taps["log"]
    published = _by_topic(taps["raw"], batches.IMU)
    assert len(published) == 4  # 2 units x 2 sensors
    in_files: dict[str, np.ndarray] = {}
    for f in files:
        in_files.update(open_recording(f).batch_arrays(batches.IMU))
    assert set(in_files) == set(published)
    for topic, sent in published.items():
        got = in_files[topic]
        assert len(sent) > 1000  # 22 s at 60 Hz
        # Every sample, in order, bit for bit.
        assert got.tobytes() == sent.tobytes(), topic


def test_joint_angles_are_recorded_and_export_to_csv_exactly(recorded, tmp_path) -> None:
    clinic, taps = recorded
    published = _by_topic(taps["joints"], batches.JOINT)
    assert {keys.parse(k)["name"] for k in published} == {"right_elbow", "left_elbow"}
    for f in clinic.recordings():
        session = open_recording(f)
        recorded_joints = session.batch_arrays(batches.JOINT)
        assert len(recorded_joints) == 1
        (topic, arr), = recorded_joints.items()  # fmt: skip
        assert arr.tobytes() == published[topic].tobytes()
        # The calibrated elbow reaches the protocol's ~90° flexions.
        assert np.nanmax(np.degrees(arr["angles"][:, 0])) > 80

        out = tmp_path / f"{f.parent.name}.csv"
        res = cli("export", str(f), "--csv", str(out))
        assert res.returncode == 0, res.stderr
        header, table = read_csv(out.read_text())
        side, joint = split_joint_id(keys.parse(topic)["name"])
        assert header[0] == "t_s"
        # The session start: the recorder's, or the first sample if that is earlier (a sample's
        # session time is its estimated sampling instant, before it reached the recorder).
        t0 = min(int(session.start_ns()), int(arr["t_ns"][0]))
        np.testing.assert_allclose(table[:, 0], (arr["t_ns"] - t0) * 1e-9, atol=1e-6)
        for k, column in enumerate(joint.columns(side)):
            np.testing.assert_allclose(
                table[:, header.index(column)], np.degrees(arr["angles"][:, k]), atol=1e-6
            )


def test_replay_through_a_second_pipeline_reproduces_the_joint_angles(recorded, tmp_path) -> None:
    clinic, _ = recorded
    original = next(f for f in clinic.recordings() if f.parent.name == "bed-1")
    replica = Clinic(tmp_path, site="replayed", seed=clinic.seed, env=STATIC_ONLY)
    taps = _record(replica, replay_of=original)
    files = [f for f in replica.recordings() if f.parent.name == "bed-1"]
    assert len(files) == 1, taps["log"]
    (_, before), = open_recording(original).batch_arrays(batches.JOINT).items()  # fmt: skip
    (_, after), = open_recording(files[0]).batch_arrays(batches.JOINT).items()  # fmt: skip
    # Same samples on the same session timeline (the clock is re-estimated from the recorded
    # receive times, so sub-millisecond differences are allowed), same angles.
    assert len(after) == len(before)
    assert np.abs(after["t_ns"] - before["t_ns"]).max() < 1_000_000
    diff = np.degrees(np.abs(before["angles"][:, :2] - after["angles"][:, :2]))
    assert np.nanmax(diff) < 0.1, np.argwhere(diff >= 0.1)[:5]
