"""The recorder's stop is bounded and files come first (issue 9: a 60 s run at 34 beds x 15
sensors once took 21.3 s to stop, past the recorder's 20 s grace, and the watchdog left all 34
files without footer).

The edge's drain of what is queued at a stop has a budget (`close(drain_s=)`); what is left
then is counted as the queue's loss, in every open session's end metadata. The stop events and
summaries are published only once every file has its footer, so a publication that blocks
cannot leave files torn. No Zenoh here: the edge gets a stand-in session.
"""

from __future__ import annotations

import json
import logging
import threading

import numpy as np

from recording.format import BATCH_ENCODING, META_SESSION_END
from recording.reader import is_complete, open_recording
from runtime.service import Faults, Inbox
from schemas import keys
from schemas.batches import IMU
from services.recorder.edge import Edge
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings
from tests.bundles_support import one
from tests.unit.test_recorder_loss import CFG2, SITE, T0


class _Session:
    """What the edge asks of a Zenoh session; `put` records what the files were like then."""

    def __init__(self, files) -> None:
        self.files = files  # () -> the recorder's session file paths
        self.puts: list[tuple[str, bool]] = []  # key, every file complete at that moment

    def declare_subscriber(self, key, callback):
        return self

    def undeclare(self) -> None:
        pass

    def put(self, key, payload, **kw) -> None:
        self.puts.append((key, all(is_complete(p) for p in self.files())))


def _edge(tmp_path, *, stop: threading.Event | None = None):
    rec = Recorder(RecorderSettings(site=SITE, data_dir=tmp_path), config=CFG2)
    session = _Session(lambda: [f for s in rec.sessions.values() for f in s.files]
                       + [p for p, _, _ in rec.closed_files])  # fmt: skip
    inbox = Inbox(1000)
    edge = Edge(session, rec, rec.settings, inbox=inbox, faults=Faults(logging.getLogger("t")),
                recovered=[], stop=stop)  # fmt: skip
    return rec, edge, inbox, session


def _item(bed: int, i: int) -> tuple:
    a = IMU.empty(2)
    a["t_host_ns"] = T0 + (2 * i + np.arange(2)) * 8_333_333
    a["seq"] = 2 * i + np.arange(2)
    return (None, keys.data(SITE, "raw", "0"), one(IMU, f"u{bed}", 0, a), T0 + i)


def _samples(path) -> int:
    """The raw samples in a file (each batch header's count)."""
    rs = open_recording(path)
    return sum(int.from_bytes(r.data[4:8], "little")
               for r in rs.records(topic=lambda t: t.endswith("/imu"))
               if r.encoding == BATCH_ENCODING)  # fmt: skip


def test_what_waits_past_the_drain_budget_is_counted_lost_and_the_files_are_whole(tmp_path):
    rec, edge, inbox, session = _edge(tmp_path)
    for bed in (1, 2):  # both sessions open
        inbox.put(_item(bed, 0))
    edge.take(timeout_s=0.1)
    assert sorted(rec.sessions) == ["bed-1", "bed-2"]
    for i in range(1, 301):
        inbox.put(_item(1 + i % 2, i))
    edge.close(drain_s=0.0)  # no time left: nothing more is written
    assert rec.queue_dropped == inbox.dropped == 300
    files = {p.parent.name: p for p, _, _ in rec.closed_files}
    for path in files.values():
        assert is_complete(path)
        assert _samples(path) == 2  # the first batch only
        loss = json.loads(open_recording(path).metadata[META_SESSION_END]["loss"])
        assert loss == {"queue_dropped/recorder": 300}
    # The start events at once; each bed's stop event and summary once every file had its
    # footer.
    assert [(k.rsplit("/", 1)[1], whole) for k, whole in session.puts] == [
        ("event", False), ("event", False),
        ("event", True), ("summary", True), ("event", True), ("summary", True),
    ]  # fmt: skip


def test_within_the_budget_everything_queued_is_written(tmp_path):
    stop = threading.Event()
    rec, edge, inbox, session = _edge(tmp_path, stop=stop)
    for i in range(300):
        inbox.put(_item(1 + i % 2, i))
    stop.set()  # the loop's take leaves what it took to the drain
    edge.take(timeout_s=0.1)
    assert rec.received == 0 and len(edge._left) == 300
    edge.close(drain_s=60.0)
    assert rec.queue_dropped == 0 and rec.received == 300
    files = {p.parent.name: p for p, _, _ in rec.closed_files}
    assert sorted(files) == ["bed-1", "bed-2"]
    for path in files.values():
        assert is_complete(path) and _samples(path) == 2 * 150
        assert json.loads(open_recording(path).metadata[META_SESSION_END]["loss"]) == {}
    assert [whole for _, whole in session.puts] == [False, False, True, True, True, True]
