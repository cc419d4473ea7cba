"""What the sender and the receiver share on Zenoh: opening a session that waits for its router."""

from __future__ import annotations

import logging
import threading

import zenoh


def open_when_reachable(
    conf: zenoh.Config, *, stop: threading.Event, log: logging.Logger, retry_s: float = 1.0
) -> zenoh.Session | None:
    """`zenoh.open`, again every `retry_s` while the router cannot be reached (a client that
    starts before its router, or a WAN down at start); None if `stop` is set first."""
    warned = False
    while not stop.is_set():
        try:
            return zenoh.open(conf)
        except zenoh.ZError as err:
            if not warned:
                log.warning(
                    "cannot reach the Zenoh router yet (%s); trying every %g s", err, retry_s
                )
                warned = True
        stop.wait(retry_s)
    return None
