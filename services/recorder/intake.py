"""What the recorder's loop does with each message the site subscription brings, and the
recorder's health report (pure: no Zenoh; the edge is edge.py).

The sensor assignment in force (which may differ from the clinic file: a run-time one, restored
after a restart) is what fusion publishes on `keys.assignment_current` at start and on every
change; that key is part of the site, so it arrives in order with the data it routes. A
recorder started after fusion missed that publication: the edge asks for it, and the reply comes
in tagged `REPLY`; a publication, being newer, wins over it.
"""

from __future__ import annotations

import logging

from schemas import keys
from schemas.messages import RecorderHealth
from services.recorder.recorder import Recorder
from services.recorder.sessions import assignment_from
from services.recorder.settings import RecorderSettings

log = logging.getLogger("kinestream.recorder")
REPLY = "assignment reply"  # the tag of the start query's answers


class Intake:
    """Hands one inbox item `(tag, key, payload, receive ns)` to the recorder: an assignment
    to `set_config`, a bundle of live data to `handle_bundle`, any other message to `handle`."""

    def __init__(self, rec: Recorder) -> None:
        self.rec = rec
        self.current_key = keys.assignment_current(rec.site)
        self.published = False  # a publication came (newer than any reply to the start query)

    def __call__(self, item: tuple) -> None:
        tag, key, payload, recv_ns = item
        if key == self.current_key or tag == REPLY:
            if tag == REPLY and self.published:
                return
            self.published = self.published or tag != REPLY
            config = assignment_from(payload, site=self.rec.site)
            if config is not None and config != self.rec.config:
                self.rec.set_config(config)
                log.info("sensor assignment from fusion: beds %s", [b.id for b in config.beds])
            return
        parts = key.split("/")  # kinestream/<site>/data/<stage>/<instance>: schemas.keys.data
        if len(parts) == 5 and parts[2] == "data":
            self.rec.handle_bundle(parts[3], payload, recv_ns)
        else:
            self.rec.handle(key, payload, recv_ns)


def health_message(
    rec: Recorder, settings: RecorderSettings, *, t_ns: int, queued: int, recovered: int,
    dropped: int, failures: int = 0,
) -> RecorderHealth:  # fmt: skip
    """The recorder's health report: `queued` messages waiting in the edge's inbox,
    `dropped` the inbox refused, `recovered` files the sweep made whole, `failures` the
    edge's handler calls that raised (`rejected["error"]`)."""
    rejected = dict(rec.rejected)
    if failures:
        rejected["error"] = failures
    return RecorderHealth(
        site=settings.site,
        instance=settings.instance,
        t_ns=t_ns,
        received=rec.received,
        unrouted=rec.unrouted,
        decode_errors=rec.decode_errors,
        open_sessions=len(rec.sessions),
        closed_files=len(rec.closed_files),
        write_errors=rec.write_errors,
        failing_beds=rec.failing,
        held_bytes=rec.held_bytes,
        not_written=rec.not_written,
        queue=queued,
        recovered_files=recovered,
        queue_dropped=dropped,
        viewer_shed=rec.viewer_shed,
        rejected=dict(sorted(rejected.items())),
    )
