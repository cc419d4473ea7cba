"""A live `kinestream recorder` whose disk (a tmpfs of its own) fills up and then frees (issue 11,
finding 8): the beds keep their sessions, every sample sent is on disk once the space is back,
the file before the error is readable and then made whole by the recovery sweep, and health says
so while it lasts."""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import threading
import time
from pathlib import Path

import pytest

from recording.reader import is_complete, open_recording
from schemas import keys
from schemas.batches import HEADER_SIZE, JOINT
from schemas.messages import RecorderHealth
from tests.bundles_support import bundle
from tests.conftest import cli, kinestream, service_env, stop, wait_for
from tests.integration.test_recorder import JNT, SITE, _batch, _clinic, _publishers

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]
BEDS = {"bed-1": "right_elbow", "bed-2": "left_elbow"}


@pytest.fixture
def small_disk(tmp_path: Path):
    """A 3 MB tmpfs mounted for this test (root only)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {res.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(path: Path) -> int:
    """Write `path` until the filesystem is full; returns the bytes written."""
    n = 0
    with open(path, "wb", buffering=0) as f:
        block = b"\0" * 65536
        while True:
            try:
                n += f.write(block)
            except OSError as err:
                assert err.errno == errno.ENOSPC
                break
    return n


class Health:
    """The recorder's health reports as they arrive; `wait(pred)` blocks on the next ones."""

    def __init__(self, session) -> None:
        self.last: RecorderHealth | None = None
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(keys.health(SITE, "recorder", "0"), self._on)

    def _on(self, sample) -> None:
        h = RecorderHealth.model_validate_json(sample.payload.to_bytes())
        with self._cv:
            self.last = h
            self._cv.notify_all()

    def wait(self, pred, timeout: float) -> RecorderHealth:
        with self._cv:
            assert self._cv.wait_for(lambda: self.last is not None and pred(self.last), timeout), (
                f"health never got there: {self.last}"
            )
            return self.last


def _on_disk(bed_dir: Path, key: str) -> tuple[list[Path], bytes]:
    files = sorted(bed_dir.glob("*.mcap"), key=lambda p: (len(p.name), p.name))
    data = b"".join(
        r.data[HEADER_SIZE:]
        for p in files
        for r in open_recording(p).records(topic=lambda t: t == key)
    )
    return files, data


def test_a_disk_that_fills_then_frees_keeps_every_sample(tmp_path, small_disk, anchor, zsession):
    data = small_disk / "data"
    env = service_env(
        anchor,
        KINESTREAM_RECORDER_RETRY_EVERY_S="0.3",
        KINESTREAM_RECORDER_RECOVER_AFTER_S="0.5",
        KINESTREAM_RECORDER_RECOVER_EVERY_S="0.5",
    )
    args = ["recorder", "--config", str(_clinic(tmp_path)), "--data-dir", str(data)]
    proc = kinestream([*args, "--chunk-period", "0.2"], env=env)
    try:
        health = Health(zsession)
        pub = _publishers(zsession, [JNT])[JNT]
        sent: dict[str, list[bytes]] = {b: [] for b in BEDS}
        phase = {"i": 0}
        stop_sending = threading.Event()

        def send() -> None:  # 100 bundles/s, each one joint sample per bed
            t0 = time.time_ns()
            while not stop_sending.is_set():
                i = phase["i"]
                streams = []
                for k, (bed, joint) in enumerate(BEDS.items()):
                    x = _batch(JOINT, 2 * i + k, 1, t0)
                    streams.append((JOINT, bed, joint, x))
                    sent[bed].append(x.tobytes())
                pub.put(bundle(streams))
                phase["i"] = i + 1
                time.sleep(0.01)  # the pace of a live clinic, not a wait for anything

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        h = health.wait(lambda h: h.open_sessions == 2, 20)
        assert h.write_errors == 0 and h.failing_beds == []
        filler = small_disk / "filler"
        _fill(filler)
        # Full: both beds fail, the data waits in memory, health says so while it lasts.
        h = health.wait(lambda h: sorted(h.failing_beds) == ["bed-1", "bed-2"], 20)
        assert h.write_errors >= 2 and h.open_sessions == 2
        errors_full, sent_when_full = h.write_errors, phase["i"]
        # Retried (each bed every 0.3 s), while a second of data more waits in memory.
        assert wait_for(lambda: phase["i"] > sent_when_full + 100, 20)
        h = health.wait(lambda h: h.write_errors >= errors_full + 4 and h.held_bytes > 0, 20)
        assert sorted(h.failing_beds) == ["bed-1", "bed-2"]
        # `kinestream status` names it as a problem while it lasts.
        st = cli("status", "--site", SITE, "--connect", anchor, "--wait", "2.5", timeout=60)
        assert st.returncode == 1, st.stdout
        assert "recorder 0: cannot write the files of 2 beds (bed-1, bed-2; disk full?)" in (
            st.stdout
        ), st.stdout
        filler.unlink()
        h = health.wait(lambda h: h.failing_beds == [] and h.held_bytes == 0, 20)
        errors = h.write_errors
        freed_at = phase["i"]
        assert wait_for(lambda: phase["i"] > freed_at + 100, 20)  # one more second of data
        # The file before the error is made whole by the sweep, once the room is back.
        firsts = [min((data / SITE / b).glob("*.mcap"), key=lambda p: len(p.name)) for b in BEDS]
        assert wait_for(lambda: all(is_complete(p) for p in firsts), 20), firsts
        stop_sending.set()
        sender.join(5)
        n = phase["i"]
        health.wait(lambda h: h.received >= n, 20)  # the last bundle reached the recorder
        out = stop(proc)
        assert proc.returncode == 1, out  # it reports the errors it had
        assert "No space left on device" in out, out
        for bed, joint in BEDS.items():
            files, got = _on_disk(data / SITE / bed, keys.bed_joint(SITE, bed, joint))
            assert len(files) >= 2, files  # the file before the error, and its part(s)
            assert all(not open_recording(p).torn for p in files), files
            assert got == b"".join(sent[bed]), (
                f"{bed}: {len(got) // JOINT.dtype.itemsize} of {len(sent[bed])} samples"
            )
        print(f"disk full then freed: {errors} write errors, {phase['i']} samples per bed kept")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        with contextlib.suppress(OSError):
            os.unlink(small_disk / "filler")
