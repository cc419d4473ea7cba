"""The recorder edge's handlers, run by the service's one loop (service.py): the site
subscription, the assignment asked of fusion, the inbox handed to the `Intake`, the ticks, the
health report, the drain at a stop; and the recovery sweep in a thread of its own.

Zenoh callbacks only append to the inbox; the loop hands each message to the `Intake`, so file
I/O never blocks Zenoh's threads and one thread owns every file. Fusion publishes the sensor
assignment in force on a key of the site (`intake`); a recorder started after fusion asks for
it (`ask_assignment`) after subscribing.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from runtime.service import Faults, Inbox
from runtime.transport import ask
from schemas import keys
from services.recorder.intake import REPLY, Intake, health_message
from services.recorder.recorder import Recorder
from services.recorder.recover import sweep
from services.recorder.settings import RecorderSettings

log = logging.getLogger("kinestream.recorder")
DRAIN = 4096  # messages handled between two tick checks
# At a stop, what waits is written for at most this long (s), then the files are closed: the
# process has 20 s in all (app.py's grace; past it the watchdog ends it and every open file is
# left without footer), and a backlog of bundles (up to max_queue) can take longer than that.
STOP_DRAIN_S = 10.0
_STOP_EVERY = 64  # messages handled between two looks at the stop event or the drain's clock


class Edge:
    """One recorder's Zenoh side around its `Recorder`; made, it has subscribed to the whole
    site and set the recorder's `publish` (never back into this process)."""

    def __init__(
        self,
        session: Any,
        rec: Recorder,
        settings: RecorderSettings,
        *,
        inbox: Inbox,
        faults: Faults,
        recovered: list[Path],
        stop: threading.Event | None = None,
    ) -> None:
        """stop: set, the loop's `take` leaves what it took to the (bounded) drain of `close`."""
        self.session, self.rec, self.settings = session, rec, settings
        self.inbox, self.faults, self.recovered = inbox, faults, recovered
        self.stop = stop
        self._left: list[tuple] = []  # taken, not handled: a stop came (for `close`)
        self.intake = Intake(rec)
        self.health_key = keys.health(settings.site, "recorder", settings.instance)
        self._sub = session.declare_subscriber(keys.site_all(settings.site), inbox.callback())
        remote = zenoh.Locality.REMOTE
        rec.publish = lambda key, payload: session.put(key, payload, allowed_destination=remote)

    def ask_assignment(self) -> None:
        """Ask fusion for the assignment in force, in a thread, until it answers: a get right
        after opening may find no route to its queryable yet, and the next publication could
        be long after. Called after the subscription, so no publication falls between the
        answer and it."""
        on_reply, site = self.inbox.callback(REPLY), self.settings.site

        def asking() -> None:
            with contextlib.suppress(Exception):  # the session may close under it at a stop
                for reply in ask(self.session, keys.assignment(site), timeout_s=10.0):
                    if reply.ok is not None:
                        on_reply(reply.ok)

        threading.Thread(target=asking, name="assignment", daemon=True).start()

    def take(self, *, timeout_s: float) -> None:
        """Hand what waits (at most `DRAIN` messages) to the recorder; behind, the derived
        viewer channels give way first, the lossless ones go on."""
        rec, inbox = self.rec, self.inbox
        rec.shed_viewer = inbox.qsize() > self.settings.shed_viewer_above
        rec.queue_dropped = inbox.dropped
        self._handle(inbox.take(DRAIN, timeout_s=timeout_s))  # bounded: chunks close on time

    def _handle(self, items: list[tuple]) -> None:
        stop = self.stop
        for i in range(0, len(items), _STOP_EVERY):
            if stop is not None and stop.is_set():  # the drain (bounded) takes the rest
                self._left += items[i:]
                return
            self._handle_all(items[i : i + _STOP_EVERY])

    def _handle_all(self, items: list[tuple]) -> None:
        for item in items:  # no payload on any key may stop the recording
            self.faults.call("recording a message", self.intake, item, about=item[1])

    def tick(self) -> None:
        """Chunks closed on time, idle sessions ended; a bug in one session's flush must not
        stop the others."""
        self.faults.call("recorder tick", self.rec.tick)
        self.rec.refusals.flush()  # refusals summed since their reason's last log line

    def report(self) -> None:
        inbox = self.inbox
        h = health_message(self.rec, self.settings, t_ns=time.time_ns(), queued=inbox.qsize(),
                   recovered=len(self.recovered), dropped=inbox.dropped,
                   failures=self.faults.total)  # fmt: skip
        self.rec.publish(self.health_key, h.to_bytes())

    def close(self, *, drain_s: float = STOP_DRAIN_S) -> None:
        """Files first: whatever happens to the session afterwards, they are complete. What is
        queued is written for at most `drain_s`; what is left then, and what still arrives, is
        not (the drain must end, data flowing or not, and the files must get their footers
        within the process's grace): it is counted as the queue's (`queue_dropped`, in every
        open session's loss)."""
        inbox, rec = self.inbox, self.rec
        inbox.close()
        deadline = time.monotonic() + drain_s
        items, self._left = self._left, []
        while items or (items := inbox.take(DRAIN)):
            for i in range(0, len(items), _STOP_EVERY):
                if time.monotonic() >= deadline:
                    left = len(items) - i
                    while more := inbox.take(DRAIN):
                        left += len(more)
                    inbox.dropped += left
                    log.warning("stopping: %d queued messages not written (the drain had %g s)",
                                left, drain_s)  # fmt: skip
                    items = []
                    break
                self._handle_all(items[i : i + _STOP_EVERY])
            items = []
        rec.queue_dropped = inbox.dropped
        rec.close("shutdown")
        self._sub.undeclare()


def start_sweeper(settings: RecorderSettings, stop: threading.Event) -> list[Path]:
    """The recovery sweep in a thread until `stop` (none if `recover_after_s` is 0); returns the
    list it appends the files it made whole to."""
    done: list[Path] = []
    if settings.recover_after_s > 0:
        args = (settings, stop, done)
        threading.Thread(target=_sweeper, args=args, name="recover", daemon=True).start()
    return done


def _sweeper(settings: RecorderSettings, stop: threading.Event, done: list[Path]) -> None:
    """Make the torn files of a killed recorder whole (`recover.sweep`), off the loop thread."""
    site_dir = Path(settings.data_dir) / settings.site
    known: dict[Path, float] = {}  # files already judged: read once, not every sweep
    while not stop.wait(settings.recover_every_s):
        try:
            dirs = [d for d in site_dir.iterdir() if d.is_dir()] if site_dir.is_dir() else []
            if settings.beds:
                dirs = [d for d in dirs if d.name in settings.beds]
            done += [p for p, _ in sweep(dirs, older_than_s=settings.recover_after_s, known=known)]
        except Exception:  # a sweep must never stop recording
            log.exception("recovery sweep failed; trying again later")
