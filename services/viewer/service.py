"""Zenoh edge of the viewer: subscribe to a site's bed keys and feed the rerun scene.

Zenoh callbacks only queue; the main thread decodes and logs (`feed.process`), so the scene
needs no locking and a slow viewer never blocks Zenoh.
"""

from __future__ import annotations

import logging
import threading
import time

from runtime.service import Inbox
from schemas import keys
from services.viewer.feed import process
from services.viewer.scene import Scene
from services.viewer.settings import ViewerSettings

log = logging.getLogger("kinestream.viewer")
_MAX_QUEUE = 200_000  # samples waiting at most (a view may lose some; memory is bounded)


def main(conf, settings: ViewerSettings, *, scene: Scene, stop: threading.Event) -> dict:
    """Run until `stop` is set or `settings.duration_s` elapses; returns counters."""
    import zenoh

    inbox = Inbox(_MAX_QUEUE)
    bed = keys.check_id(settings.bed, what="bed") if settings.bed else "*"
    if settings.all_sites:
        sites = ["*"]  # the cloud: every site its router hears
    else:
        sites = [keys.check_id(s, what="site") for s in settings.sites or [settings.site]]
    many = settings.all_sites or len(sites) > 1
    selectors = [
        keys.any_site(key_of, site)
        for site in sites
        for key_of in (
            lambda s: keys.bed_any(s, bed),
            lambda s: keys.data_any(s, "segment"),
            lambda s: keys.data_any(s, "joint"),
        )
    ]
    stats = {"samples": 0, "shown": 0, "errors": 0}
    deadline = None if settings.duration_s is None else time.monotonic() + settings.duration_s
    with zenoh.open(conf) as session:
        for selector in selectors:
            session.declare_subscriber(selector, inbox.callback())
        log.info("viewer subscribed to %s", ", ".join(selectors))
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            _show(scene, inbox, stats, wait_s=0.05, only=settings.bed, sites=many)
        inbox.close()  # what already arrived when asked to stop is still shown
        _show(scene, inbox, stats, only=settings.bed, sites=many)
    stats["dropped"] = inbox.dropped
    return stats


def _show(
    scene: Scene,
    inbox: Inbox,
    stats: dict,
    *,
    wait_s: float = 0.0,
    most: int = 500,
    only: str | None = None,
    sites: bool = False,
) -> None:
    """Show everything queued (up to `most` samples at a time, joined per key), waiting up to
    `wait_s` for the first."""
    while items := inbox.take(most, timeout_s=wait_s):
        wait_s = 0.0
        res = process(
            scene, [(key, payload) for _, key, payload, _ in items], only=only, sites=sites
        )
        stats["samples"] += len(items)
        stats["shown"] += res["shown"]
        stats["errors"] += res["errors"]
