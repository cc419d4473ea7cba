"""The recorder until `stop`: one subscriber on the whole site, one loop that writes (the
handlers: edge.py), the recovery sweep in a thread of its own."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from runtime.service import Faults, Inbox, Periodic, tune_gc
from schemas.config import load_clinic_config
from services.recorder.edge import Edge, start_sweeper
from services.recorder.recorder import Recorder
from services.recorder.settings import RecorderSettings

log = logging.getLogger("kinestream.recorder")
_TICK_S = 0.05  # flush/idle check period; chunk_period_s is the guarantee, this the resolution
_HEALTH_S = 1.0


def main(conf: zenoh.Config, settings: RecorderSettings, *, stop: threading.Event) -> int:
    """Record until `stop` is set; 1 if a file could not be written."""
    site = settings.site
    config = load_clinic_config(settings.config) if settings.config is not None else None
    rec = Recorder(settings, config=config)
    # Bounded: a stalled disk must not exhaust memory.
    inbox, faults = Inbox(settings.max_queue), Faults(log)
    with zenoh.open(conf) as session:
        recovered = start_sweeper(settings, stop)
        edge = Edge(
            session, rec, settings, inbox=inbox, faults=faults, recovered=recovered, stop=stop
        )
        edge.ask_assignment()
        log.info("recording site %s (beds: %s) into %s",
                 site, ", ".join(settings.beds) or "all", settings.data_dir)  # fmt: skip
        print(f"recorder ready: site {site} -> {settings.data_dir}", flush=True)
        tick, report = Periodic(_TICK_S), Periodic(_HEALTH_S)
        tune_gc()
        while not stop.is_set():
            edge.take(timeout_s=0.005)
            now = time.monotonic()
            if tick.due(now):
                edge.tick()
            if report.due(now):
                edge.report()
        edge.close()
    for path, n, reason in rec.closed_files:
        print(f"recorded {n} messages -> {path} ({reason})", flush=True)
    for err in rec.errors[:20]:
        print(f"error: {err}", flush=True)
    return 1 if rec.errors else 0
