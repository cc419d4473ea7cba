"""Zenoh edge of `kinestream kinematics`: subscribe, hand bytes to the `Engine`, publish.

Subscriptions (site-wide; beds outside this worker's share are ignored by the engine): every
fusion worker's segment bundles (`keys.data_any(site, "segment")`), with `keys.bed_leaf_any`
every bed's calibrations
(`keys.bed_calibration`: a new static calibration resets the functional estimate) and session
commands (`keys.session_command`: stop publishes the analytics summary). Zenoh callbacks
only enqueue; one thread runs the engine, so the pure core needs no locks.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import zenoh

from schemas import keys
from services.kinematics.engine import Engine
from services.kinematics.settings import KinematicsSettings

log = logging.getLogger("kinestream.kinematics")

TICK_S = 0.05  # timeouts and periodic work run at least this often
PROCESS_S = 0.02  # under load, joint angles are computed at least this often


def main(
    conf: zenoh.Config, settings: KinematicsSettings, *, stop: threading.Event | None = None
) -> int:
    """Run until `stop` is set (SIGINT/SIGTERM in `app.run`)."""
    stop = stop or threading.Event()
    site = settings.site
    engine = Engine(settings)
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    dropped = [0]

    def enqueue(kind: str):
        def put(s) -> None:
            if inbox.qsize() >= settings.max_queue:  # bounded; counted, a problem in status
                dropped[0] += 1
                return
            inbox.put((kind, str(s.key_expr), s.payload.to_bytes()))

        return put

    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(keys.data_any(site, "segment"), enqueue("segment")),
            session.declare_subscriber(
                keys.bed_leaf_any(site, "calibration"), enqueue("calibration")
            ),
            session.declare_subscriber(keys.bed_leaf_any(site, "command"), enqueue("command")),
        ]
        pubs: dict[str, zenoh.Publisher] = {}

        def put(out: list[tuple[str, bytes]]) -> None:
            for key, payload in out:
                pub = pubs.get(key)
                if pub is None:
                    pub = pubs[key] = session.declare_publisher(key)
                pub.put(payload)

        log.info(
            "kinematics %s on site %s (worker %d/%d, beds %s)",
            settings.instance,
            site,
            settings.worker,
            settings.workers,
            ",".join(settings.beds) or "all",
        )
        print(f"kinematics ready on site {site}", flush=True)
        next_tick = last_process = time.monotonic()
        while not stop.is_set():
            try:
                kind, key, payload = inbox.get(timeout=TICK_S)
            except queue.Empty:
                kind = None
            now = time.time_ns()
            if kind == "segment":
                engine.on_segments(payload, now_ns=now)
                # Compute once the inbox is drained (or every PROCESS_S under load): a backlog
                # goes through as a few large batches instead of many small ones.
                if inbox.empty() or time.monotonic() - last_process >= PROCESS_S:
                    put(engine.process(now_ns=now))
                    last_process = time.monotonic()
            elif kind == "calibration":
                engine.on_calibration(key, payload)
            elif kind == "command":
                put(engine.on_command(key, payload, now_ns=now))
            if time.monotonic() >= next_tick:
                next_tick = time.monotonic() + TICK_S
                engine.queue_dropped = dropped[0]
                put(engine.tick(now_ns=now, behind=inbox.qsize() > settings.shed_analytics_above))
        for sub in subs:
            sub.undeclare()
    return 0
