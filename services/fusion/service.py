"""The fusion edge: Zenoh in and out around the pure `FusionEngine` (engine.py).

Callbacks only enqueue (bounded, drops counted). One thread hands every ingest bundle to the
engine, runs a pass once the queue is empty (spaced by `pass_wait_per_sensor_s` per sensor of
the last one) and the timers every `process_interval_s`, publishes, answers queries
(control.py), reports health and saves state (state.py).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import threading
import time
from typing import Any

import zenoh

from runtime.service import Faults, Inbox, Periodic, Publishers
from schemas import keys
from services.fusion import control
from services.fusion.engine import CalibrationOut, FusionEngine
from services.fusion.outputs import publications
from services.fusion.settings import FusionSettings
from services.fusion.state import Store

log = logging.getLogger("kinestream.fusion")
_DRAIN_MAX = 5000  # queue items handled before a pass at the latest


def tune_gc() -> None:
    """Freeze the start-up heap out of the collector, collect young objects less often (a pass
    allocates thousands of short-lived containers)."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 10)


def main(conf: zenoh.Config, settings: FusionSettings, *, stop: threading.Event) -> int:
    """Fuse, calibrate and publish until `stop` is set."""
    site, store = settings.site, Store(settings)
    engine = FusionEngine(store.config(), settings)
    inbox, faults = Inbox(settings.max_queue), Faults(log)
    with zenoh.open(conf) as session:
        pubs = Publishers(session, log=log)
        per_bed: dict[str, list[Any]] = {}  # bed -> its calibrate queryable, command subscriber

        def asked(what: str, bed: str | None = None):  # a queryable's callback: enqueue
            return lambda q: inbox.put(((what, bed), None, q, 0))

        def follow_assignment() -> None:  # declarations per bed; the assignment announced
            for b in set(per_bed) - set(engine.assignment.beds):
                for d in per_bed.pop(b):
                    d.undeclare()
            for b in set(engine.assignment.beds) - set(per_bed):
                per_bed[b] = [
                    session.declare_queryable(keys.bed_calibrate(site, b), asked("cal", b)),
                    session.declare_subscriber(
                        keys.session_command(site, b), inbox.callback(("cmd", b))
                    ),
                ]
            pubs.put(keys.assignment_current(site), control.current(engine).to_bytes())

        def handle(tag: Any, key: str | None, payload: Any, now_ns: int) -> None:
            if tag == "data":
                return engine.handle_bundle(payload, now_ns=now_ns)  # counts what it drops
            (what, bed), q = tag, payload
            if what == "cmd":  # a session command (start, stop) for the bed
                return control.session_command(engine, bed, payload, now_ns=time.time_ns())
            body = q.payload.to_bytes() if q.payload is not None else b""
            if what == "cal":
                why = control.calibrate(engine, bed, body, now_ns=time.time_ns(), token=(bed, q))
                if why:
                    q.reply_err(why)
                    q.drop()
                return  # else answered with the calibration (below)
            a = control.answer(engine, what, body, now_ns=time.time_ns())
            if a.changed is not None:
                log.info("assignment replaced; beds changed: %s", sorted(a.changed) or "none")
                store.save_assignment(engine.config)
                follow_assignment()
            q.reply(a.key, a.reply.to_bytes())
            q.drop()

        def publish() -> None:
            for o in engine.drain_batches():
                for key, payload in publications(o, site=site, instance=settings.instance):
                    pubs.put(key, payload)
                if isinstance(o, CalibrationOut) and o.token is not None:
                    bed, q = o.token
                    with contextlib.suppress(Exception):  # the asker may have gone
                        q.reply(keys.bed_calibrate(site, bed), o.msg.to_bytes())
                        q.drop()

        def report() -> None:
            h = engine.health(time.time_ns(), queue_dropped=inbox.dropped, failures=faults.total)
            engine.refusals.flush()  # refusals summed since their reason's last log line
            pubs.put(keys.health(site, "fusion", settings.instance), h.to_bytes())
            store.save(engine)

        decls = [
            session.declare_queryable(keys.assignment(site), asked("get")),
            session.declare_queryable(keys.assignment_set(site), asked("set")),
            session.declare_subscriber(keys.data_any(site, "raw"), inbox.callback("data")),
        ]
        store.restore(engine, now_ns=time.time_ns())
        follow_assignment()
        tune_gc()
        a = engine.assignment
        print(
            f"fusion: site {site}, worker {settings.worker}/{settings.workers}, {len(a.beds)} "
            f"beds, {len(a.slots)} sensors, filter {settings.mode}, auto-calibrate {engine.auto}",
            flush=True,
        )
        ticks, health = Periodic(settings.process_interval_s), Periodic(settings.health_interval_s)
        next_pass = time.monotonic()
        while not stop.is_set():
            due = min(ticks.next, next_pass) if engine.has_input else ticks.next
            wait = max(0.0, min(due - time.monotonic(), 0.25))
            for item in inbox.take(_DRAIN_MAX, timeout_s=wait):
                faults.call("input", handle, *item)  # input must never stop the service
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
            publish()
            if health.due(now):
                report()
        report()  # a restart right after a stop keeps the beds' calibrations
        inbox.close()
        for d in [*decls, *(d for ds in per_bed.values() for d in ds)]:
            with contextlib.suppress(Exception):
                d.undeclare()
        pubs.close()
    return 0
