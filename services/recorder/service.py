"""The recorder's Zenoh edge: one subscriber on the whole site, one loop that writes.

Zenoh callbacks only append to the inbox; the loop hands each message to the `Intake`, so file
I/O never blocks Zenoh's threads and one thread owns every file. Fusion publishes the sensor
assignment in force on a key of the site (`intake`); a recorder started after fusion asks
for it once, with a get on `keys.assignment` after subscribing.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

import zenoh

from runtime.service import Faults, Inbox, Periodic
from runtime.transport import ask
from schemas import keys
from schemas.config import load_clinic_config
from services.recorder.intake import REPLY, Intake, health
from services.recorder.recorder import Recorder
from services.recorder.recover import sweep
from services.recorder.settings import RecorderSettings
from services.recorder.writer import SessionWriter

log = logging.getLogger("kinestream.recorder")
_TICK_S = 0.05  # flush/idle check period; chunk_period_s is the guarantee, this the resolution
_DRAIN = 4096  # samples handled between two tick checks
_HEALTH_S = 1.0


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


def main(conf: zenoh.Config, settings: RecorderSettings, *, stop: threading.Event) -> int:
    """Record until `stop` is set; 1 if a file could not be written."""
    site = settings.site
    rec = Recorder(
        settings,
        config=load_clinic_config(settings.config) if settings.config is not None else None,
        open_writer=lambda path: SessionWriter(
            path,
            compression=settings.compression,
            zstd_level=settings.zstd_level,
            chunk_period_s=settings.chunk_period_s,
            fsync=settings.fsync,
            clock=time.monotonic,
        ),
    )
    inbox = Inbox(settings.max_queue)  # bounded: a stalled disk must not exhaust memory
    intake = Intake(rec)
    faults = Faults(log)  # no payload on any key may stop the recording
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(keys.site_all(site), inbox.callback())
        remote = zenoh.Locality.REMOTE  # not back into our own subscriber
        rec.publish = lambda key, payload: session.put(key, payload, allowed_destination=remote)
        on_reply = inbox.callback(REPLY)

        def ask_assignment() -> None:
            # Asked again until fusion answers: a get right after opening may find no route
            # to its queryable yet, and the next publication could be long after.
            with contextlib.suppress(Exception):  # the session may close under it at a stop
                for reply in ask(session, keys.assignment(site), timeout_s=10.0):
                    if reply.ok is not None:
                        on_reply(reply.ok)

        # After the subscription, so no publication falls between the answer and it.
        threading.Thread(target=ask_assignment, name="assignment", daemon=True).start()
        recovered: list[Path] = []
        if settings.recover_after_s > 0:
            args = (settings, stop, recovered)
            threading.Thread(target=_sweeper, args=args, name="recover", daemon=True).start()
        log.info("recording site %s (beds: %s) into %s",
                 site, ", ".join(settings.beds) or "all", settings.data_dir)  # fmt: skip
        print(f"recorder ready: site {site} -> {settings.data_dir}", flush=True)
        tick, report = Periodic(_TICK_S), Periodic(_HEALTH_S)
        health_key = keys.health(site, "recorder", settings.instance)
        while not stop.is_set():
            # Behind: the derived viewer channels give way first, the lossless ones go on.
            rec.shed_viewer = inbox.qsize() > settings.shed_viewer_above
            rec.queue_dropped = inbox.dropped
            items = inbox.take(_DRAIN, timeout_s=0.005)  # bounded: chunks close on time
            for item in items:
                faults.call("recording a message", intake, item, about=item[1])
            now = time.monotonic()
            if tick.due(now):  # a bug in one session's flush must not stop the others
                faults.call("recorder tick", rec.tick)
                rec.refusals.flush()  # refusals summed since their reason's last log line
            if report.due(now):
                h = health(rec, settings, t_ns=time.time_ns(), queued=inbox.qsize(),
                           recovered=len(recovered), dropped=inbox.dropped,
                           failures=faults.total)  # fmt: skip
                rec.publish(health_key, h.to_bytes())
        # Files first: whatever happens to the session afterwards, they are complete. What is
        # queued is written; what still arrives is not (the drain must end, data flowing or not).
        inbox.close()
        while items := inbox.take(_DRAIN):
            for item in items:
                faults.call("recording a message", intake, item, about=item[1])
        rec.close("shutdown")
        sub.undeclare()
    for path, n, reason in rec.closed_files:
        print(f"recorded {n} messages -> {path} ({reason})", flush=True)
    for err in rec.errors[:20]:
        print(f"error: {err}", flush=True)
    return 1 if rec.errors else 0
