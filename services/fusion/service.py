"""The fusion edge: Zenoh in and out around the pure `FusionEngine` (services/fusion/engine.py).

Zenoh callbacks only enqueue (bounded, drops counted); one thread hands every ingest bundle to
the engine, runs a pass as soon as its queue is empty (a big clinic's passes are spaced by
`pass_wait_per_sensor_s`), runs the timers every `process_interval_s`, publishes two bundles
per pass, answers queries and reports health. Every worker subscribes to every ingest bundle
of the site and keeps its own beds' sensors.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import queue
import threading
import time
from typing import Any

import zenoh

from runtime.transport import declare_publisher
from schemas import keys
from schemas.config import ClinicConfig, load_clinic_config, parse_clinic_config
from schemas.errors import KinestreamError
from schemas.messages import (
    AssignmentReply,
    CalibrateRequest,
    SessionCommand,
    from_bytes,
)
from services.fusion import state
from services.fusion.engine import (
    BatchesOut,
    CalibrationOut,
    EventOut,
    FusionEngine,
)
from services.fusion.settings import FusionSettings

log = logging.getLogger("kinestream.fusion")
_DRAIN_MAX = 5000  # queue items handled before a pass at the latest
_LEAVES = ("imu", "quat", "euler")


def tune_gc() -> None:
    """Process-wide GC settings for a fusion process, once set up: every full collection
    rescans all long-lived objects (the imported libraries alone: ~30 ms here), and a pass
    allocates thousands of short-lived containers; so freeze the start-up heap out of the
    collector and collect the young generation less often."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 10)


def initial_config(settings: FusionSettings, *, digest: str | None = None) -> ClinicConfig:
    """The clinic file, or an empty assignment (set later with `kinestream assign --set`);
    a run-time assignment saved in `state_dir` replaces either while the file is unchanged
    (`digest`: `state.file_digest` of the clinic file, computed once by the caller)."""
    if settings.state_dir is not None:
        base = digest if digest is not None else state.file_digest(settings.config)
        saved = state.load_assignment(
            settings.state_dir, site=settings.site, instance=settings.instance, base=base,
        )  # fmt: skip
        if saved is not None:
            log.info("assignment restored from %s (set at run time)", settings.state_dir)
            return saved
    if settings.config is not None:
        return load_clinic_config(settings.config)
    return ClinicConfig(site=settings.site)


class FusionEdge:
    def __init__(self, session: zenoh.Session, settings: FusionSettings) -> None:
        self.session, self.settings, self.site = session, settings, settings.site
        self._config_digest = state.file_digest(settings.config)  # before anything reads it
        self.engine = FusionEngine(initial_config(settings, digest=self._config_digest), settings)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.queue_dropped = 0  # bundles refused because the queue was full
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._bed_decls: dict[str, list[Any]] = {}  # bed -> calibrate queryable, command sub
        self._cal_bytes: dict[str, tuple[Any, bytes]] = {}  # bed -> (calibration, its JSON)
        self._assign_q = session.declare_queryable(
            keys.assignment(self.site), lambda q: self.q.put(("assign", q))
        )
        # Every worker hears every unit (one bundle per ingest drain) and keeps its beds'.
        self._data_sub = session.declare_subscriber(keys.data_any(self.site, "raw"), self._on_data)
        self._out_keys = (
            keys.data(self.site, "orientation", settings.instance),
            keys.data(self.site, "segment", settings.instance),
        )
        self._follow_assignment()

    # --- declarations following the assignment ----------------------------------------------
    def _follow_assignment(self) -> None:
        a = self.engine.assignment
        for b in set(self._bed_decls) - set(a.beds):
            for d in self._bed_decls.pop(b):
                d.undeclare()
        for b in set(a.beds) - set(self._bed_decls):
            self._bed_decls[b] = [
                self.session.declare_queryable(
                    keys.bed_calibrate(self.site, b), lambda q, b=b: self.q.put(("cal", b, q))
                ),
                self.session.declare_subscriber(
                    keys.session_command(self.site, b),
                    lambda s, b=b: self.q.put(("cmd", b, s.payload.to_bytes())),
                ),
            ]

    def _on_data(self, sample: zenoh.Sample) -> None:
        if self.q.qsize() >= self.settings.max_queue:  # bounded; counted, a problem in status
            self.queue_dropped += 1
            return
        self.q.put(("data", sample.payload.to_bytes(), time.time_ns()))

    # --- handling ----------------------------------------------------------------------------
    def handle(self, item: tuple) -> None:
        what = item[0]
        if what == "data":
            self.engine.handle_bundle(item[1], now_ns=item[2])  # counts what it drops
        elif what == "cal":
            _, bed, query = item
            try:
                p = query.payload
                req = (
                    CalibrateRequest() if p is None else from_bytes(CalibrateRequest, p.to_bytes())
                )
            except KinestreamError as err:
                query.reply_err(str(err))
                query.drop()
                return
            self.engine.request_calibration(bed, req, now_ns=time.time_ns(), token=(bed, query))
        elif what == "cmd":
            _, bed, payload = item
            try:
                cmd = from_bytes(SessionCommand, payload)
            except KinestreamError as err:
                log.warning("bad session command for %s: %s", bed, err)
                return
            self.engine.session_command(bed, cmd.action, now_ns=time.time_ns())
        elif what == "assign":
            self._assign(item[1])

    def _assign(self, query: zenoh.Query) -> None:
        key = keys.assignment(self.site)
        reply = AssignmentReply(ok=True, config=self.engine.config)
        p = query.payload
        if p is not None and len(p.to_bytes()):
            try:
                config = parse_clinic_config(json.loads(p.to_bytes()), source="assignment request")
                changed = self.engine.set_config(config, now_ns=time.time_ns())
                self._follow_assignment()
                self._save_assignment(config)
                log.info("assignment replaced; beds changed: %s", sorted(changed) or "none")
                reply = AssignmentReply(ok=True, config=config)
            except Exception as err:  # a bad request must not stop the service
                reply = AssignmentReply(ok=False, reason=str(err), config=self.engine.config)
        query.reply(key, reply.to_bytes())
        query.drop()

    def _save_assignment(self, config: ClinicConfig) -> None:
        d = self.settings.state_dir
        if d is None:
            return
        try:
            state.save_assignment(
                d, site=self.site, instance=self.settings.instance, config=config,
                base=self._config_digest,
            )  # fmt: skip
        except OSError as err:
            log.warning("cannot save the assignment in %s (a restart reverts it): %s", d, err)

    # --- output ----------------------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = declare_publisher(self.session, key)
        return pub

    def put(self, key: str, payload: bytes) -> None:
        try:
            self.publisher(key).put(payload)
        except Exception as err:
            log.warning("publish on %s failed: %s", key, err)

    def _put_batches(self, o: BatchesOut) -> None:
        """One pass's orientation and segment batches as two bundles."""
        ori, seg = o.bundles()
        self.put(self._out_keys[0], ori)
        self.put(self._out_keys[1], seg)

    def publish(self) -> None:
        site = self.site
        for o in self.engine.drain_batches():
            if isinstance(o, BatchesOut):
                self._put_batches(o)
            elif isinstance(o, CalibrationOut):
                payload = o.msg.to_bytes()
                self.put(keys.bed_calibration(site, o.msg.bed), payload)
                if o.token is not None:
                    bed, query = o.token
                    with contextlib.suppress(Exception):  # the asker may have gone
                        query.reply(keys.bed_calibrate(site, bed), payload)
                        query.drop()
                log.info(
                    "bed %s: calibration %s%s",
                    o.msg.bed,
                    "ok" if o.msg.ok else "refused: ",
                    "" if o.msg.ok else o.msg.reason,
                )
            elif isinstance(o, EventOut):
                self.put(keys.bed_event(site, o.msg.bed), o.msg.to_bytes())

    def restore_state(self) -> None:
        d = self.settings.state_dir
        if d is None:
            return
        for bed in list(self.engine.beds):
            saved = state.load(
                d, site=self.site, bed=bed, now_ns=time.time_ns(),
                max_pause_s=self.settings.session_idle_s,
            )  # fmt: skip
            if saved is not None and self.engine.restore(saved[0], last_data_ns=saved[1]):
                log.info("bed %s: calibration restored from %s", bed, d)

    def save_state(self) -> None:
        d = self.settings.state_dir
        if d is None:
            return
        for bed_id, bed in self.engine.beds.items():
            cal = bed.calibration
            if cal is not None and cal.ok and bed.last_data_ns:
                text = self._cal_bytes.get(bed_id)
                if text is None or text[0] is not cal:  # serialised once per calibration
                    text = self._cal_bytes[bed_id] = (cal, cal.to_bytes())
                try:
                    state.save(
                        d, site=self.site, bed=bed_id, calibration=text[1],
                        last_data_ns=bed.last_data_ns,
                    )  # fmt: skip
                except OSError as err:
                    log.warning("cannot save calibration state in %s: %s", d, err)

    def report(self) -> None:
        h = self.engine.health(time.time_ns(), queue_dropped=self.queue_dropped)
        self.put(keys.health(self.site, "fusion", self.settings.instance), h.to_bytes())

    def close(self) -> None:
        decls_all = [*self._bed_decls.values(), [self._assign_q, self._data_sub]]
        for decls in decls_all:
            for d in decls:
                with contextlib.suppress(Exception):
                    d.undeclare()
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()


def main(conf: zenoh.Config, settings: FusionSettings, *, stop: threading.Event) -> int:
    """Fuse, calibrate and publish until `stop` is set."""
    with zenoh.open(conf) as session:
        edge = FusionEdge(session, settings)
        edge.restore_state()
        tune_gc()
        a = edge.engine.assignment
        print(
            f"fusion: site {settings.site}, worker {settings.worker}/{settings.workers}, "
            f"{len(a.beds)} beds, {len(a.slots)} sensors, filter {settings.mode}, "
            f"auto-calibrate {edge.engine.auto}",
            flush=True,
        )
        interval = settings.process_interval_s
        next_tick = next_health = next_pass = time.monotonic()
        while not stop.is_set():
            # Event-driven: a pass once the queue is empty, over everything that came; after a
            # pass over many sensors the next waits a little (pass_wait_per_sensor_s each, at
            # most max_pass_wait_s), so that a big clinic's passes carry several samples per
            # sensor: the cost of a pass is mostly per sensor, not per sample.
            due = next_tick if not edge.engine.has_input else min(next_tick, next_pass)
            try:
                item = edge.q.get(timeout=max(0.0, min(due - time.monotonic(), 0.25)))
            except queue.Empty:
                item = None
            n = 0
            while item is not None:
                try:
                    edge.handle(item)
                except Exception:  # input must never stop the service
                    log.exception("error handling input; continuing")
                n += 1
                try:
                    item = edge.q.get_nowait() if n < _DRAIN_MAX else None
                except queue.Empty:
                    item = None
            now = time.monotonic()
            try:
                if now >= next_tick:  # timers: stale buffers, calibrations, auto-calibration
                    next_tick = now + interval
                    sensors = edge.engine.tick(time.time_ns())
                elif edge.engine.has_input and now >= next_pass:
                    sensors = edge.engine.process(time.time_ns())
                else:
                    sensors = 0
                if sensors:
                    wait = min(sensors * settings.pass_wait_per_sensor_s, settings.max_pass_wait_s)
                    next_pass = now + wait
            except Exception:
                log.exception("error in the processing pass; continuing")
            edge.publish()
            if now >= next_health:
                next_health = now + settings.health_interval_s
                edge.report()
                edge.save_state()
        edge.report()
        edge.save_state()  # a restart right after a stop keeps the beds' calibrations
        edge.close()
    return 0
