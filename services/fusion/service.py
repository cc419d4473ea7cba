"""The fusion edge: Zenoh in and out around the pure `FusionEngine` (engine.py).

Callbacks only enqueue (bounded, drops counted). One thread hands every ingest bundle to the
engine, runs a pass once the queue is empty (spaced by `pass_wait_per_sensor_s` per sensor of
the last one) and the timers every `process_interval_s`, publishes, answers queries and reports
health (the handlers: edge.py).
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from runtime.service import Faults, Inbox, Periodic, tune_gc
from services.fusion.edge import Edge
from services.fusion.engine import FusionEngine
from services.fusion.settings import FusionSettings
from services.fusion.state import Store

log = logging.getLogger("kinestream.fusion")
_DRAIN_MAX = 5000  # queue items handled before a pass at the latest


def main(conf: zenoh.Config, settings: FusionSettings, *, stop: threading.Event) -> int:
    """Fuse, calibrate and publish until `stop` is set."""
    store = Store(settings)
    engine = FusionEngine(store.config(), settings)
    inbox, faults = Inbox(settings.max_queue), Faults(log)
    with zenoh.open(conf) as session:
        edge = Edge(session, engine, store, settings, inbox=inbox, faults=faults, log=log)
        store.restore(engine, now_ns=time.time_ns())
        edge.follow_assignment()
        tune_gc()
        a = engine.assignment
        print(
            f"fusion: site {settings.site}, worker {settings.worker}/{settings.workers}, "
            f"{len(a.beds)} beds, {len(a.slots)} sensors, filter {settings.mode}, "
            f"auto-calibrate {engine.auto}",
            flush=True,
        )
        ticks, health = Periodic(settings.process_interval_s), Periodic(settings.health_interval_s)
        next_pass = time.monotonic()
        while not stop.is_set():
            due = min(ticks.next, next_pass) if engine.has_input else ticks.next
            wait = max(0.0, min(due - time.monotonic(), 0.25))
            for item in inbox.take(_DRAIN_MAX, timeout_s=wait):
                faults.call("input", edge.handle, *item)  # input must never stop the service
            now, sensors = time.monotonic(), 0
            try:
                if ticks.due(now):  # timers: stale buffers, calibrations, auto-calibration
                    sensors = engine.tick(time.time_ns())
                elif engine.has_input and now >= next_pass:
                    sensors = engine.process(time.time_ns())
            except Exception:  # counted in no sample: logged, and the next pass goes on
                log.exception("error in the processing pass; continuing")
            if sensors:  # the next pass waits for more samples per sensor
                wait = sensors * settings.pass_wait_per_sensor_s
                next_pass = now + min(wait, settings.max_pass_wait_s)
            edge.publish()
            if health.due(now):
                edge.report()
        edge.report()  # a restart right after a stop keeps the beds' calibrations
        edge.close()
    return 0
