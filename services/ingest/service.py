"""The ingest edge: a UDP socket in, Zenoh bundles out (the logic lives in `core.Ingest`)."""

from __future__ import annotations

import contextlib
import logging
import select
import threading
import time

import zenoh

from runtime.service import Faults, Periodic, Publishers, tune_gc
from schemas.config import load_clinic_config
from services.ingest.core import Ingest
from services.ingest.settings import IngestSettings
from services.ingest.udp import UdpSource

log = logging.getLogger("kinestream.ingest")


def main(conf: zenoh.Config, settings: IngestSettings, *, stop: threading.Event) -> int:
    """Receive, parse, account and publish until `stop` is set."""
    clinic = None
    if settings.allow_units == "assigned" and settings.config is not None:
        clinic = load_clinic_config(settings.config)
    ingest = Ingest(settings, clinic=clinic)
    udp = UdpSource(settings)
    host, port = udp.sock.getsockname()
    if udp.rcvbuf < settings.rcvbuf:
        log.warning(
            "SO_RCVBUF is %d bytes, not %d: raise net.core.rmem_max", udp.rcvbuf, settings.rcvbuf
        )
    cc = zenoh.CongestionControl
    congestion = cc.BLOCK if settings.block_on_congestion else cc.DROP
    faults = Faults(log)  # input must never stop the service, nor a failed report
    with contextlib.closing(udp), zenoh.open(conf) as session:
        pubs = Publishers(session, congestion=congestion, log=log)

        def report() -> None:
            ingest.stats.publish_errors = pubs.errors
            now = time.monotonic()
            pubs.put_all(ingest.report(now, t_ns=time.time_ns(), rx_dropped=udp.dropped()))

        print(
            f"ingest: listening on udp {host}:{port} (SO_RCVBUF {udp.rcvbuf} bytes), "
            f"site {settings.site}",
            flush=True,
        )
        health = Periodic(settings.health_period_s, start=ingest.started)
        tune_gc()
        while not stop.is_set():
            if select.select([udp], [], [], health.wait_s(time.monotonic(), most=0.25))[0]:
                batch = udp.drain(sensors=len(ingest.trackers))
                faults.call("processing a drain", lambda b=batch: pubs.put_all(ingest.process(*b)))
            if health.due(time.monotonic()):
                faults.call("health report", report)
        report()
        pubs.close()
    return 0
