"""The recorder's Zenoh edge: one subscriber on the whole site, one loop that writes.

Zenoh callbacks only append (key, payload, receive time) to a deque; the loop drains it into
`Recorder.handle`, so file I/O never blocks Zenoh's threads and one thread owns every file.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from queue import SimpleQueue

from schemas import keys
from schemas.config import ClinicConfig, load_clinic_config
from schemas.messages import AssignmentReply, RecorderHealth
from services.recorder.recorder import Recorder
from services.recorder.recover import sweep
from services.recorder.settings import RecorderSettings

log = logging.getLogger("kinestream.recorder")
_TICK_S = 0.05  # flush/idle check period; chunk_period_s is the guarantee, this the resolution
_DRAIN = 4096  # samples handled between two tick checks
_HEALTH_S = 1.0


def _query_assignment(session, site: str) -> ClinicConfig | None:
    """GET the run-time assignment from fusion (None if nobody answers)."""
    for reply in session.get(keys.assignment(site), timeout=2.0):
        ok = getattr(reply, "ok", None)
        if ok is None:
            continue
        data = ok.payload.to_bytes()
        try:
            return ClinicConfig.model_validate_json(data)
        except ValueError:
            try:
                rep = AssignmentReply.model_validate_json(data)
            except ValueError:
                continue
            if rep.config is not None:
                return rep.config
    return None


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


def _dispatch(rec: Recorder, key: str, payload: bytes, recv_ns: int) -> None:
    """A bundle of live data, or any other message of the site."""
    parts = key.split("/")  # kinestream/<site>/data/<stage>/<instance>: schemas.keys.data
    if len(parts) == 5 and parts[2] == "data":
        rec.handle_bundle(parts[3], payload, recv_ns)
    else:
        rec.handle(key, payload, recv_ns)


def _health(
    rec: Recorder, settings: RecorderSettings, queued: int, recovered: int, dropped: int
) -> RecorderHealth:
    return RecorderHealth(
        site=settings.site,
        instance=settings.instance,
        t_ns=time.time_ns(),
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
    )


def main(conf, settings: RecorderSettings, *, stop: threading.Event | None = None) -> int:
    import zenoh

    stop = stop or threading.Event()
    config = load_clinic_config(settings.config) if settings.config is not None else None
    rec = Recorder(settings, config=config)
    queue: deque = deque()
    refresh = threading.Event()
    rec.on_assignment_event = refresh.set

    closing = threading.Event()  # set on the way out: what arrives after is not drained

    dropped = [0]  # messages refused because the queue was full (raw loss)
    limit = settings.max_queue

    def on_sample(sample) -> None:
        if closing.is_set():
            return
        if len(queue) >= limit:  # bounded: a stalled disk must not exhaust memory
            dropped[0] += 1
            return
        queue.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(keys.site_all(settings.site), on_sample)
        remote = zenoh.Locality.REMOTE  # not back into our own subscriber
        rec.publish = lambda key, payload: session.put(key, payload, allowed_destination=remote)
        pending: SimpleQueue = SimpleQueue()  # assignments from the refresher thread

        def refresher() -> None:
            # Fusion holds the assignment in force, which may differ from the clinic file (a
            # run-time one, restored after a restart: services/fusion/state.py). Ask it on an
            # assignment event, every 2 s until it first answers, then every 30 s anyway (a
            # fusion that restarted with a restored assignment announces nothing).
            last, answered = -1e9, False
            while not stop.is_set():
                due = time.monotonic() - last > (30.0 if answered else 2.0)
                if refresh.wait(0.2) or due:
                    refresh.clear()
                    last = time.monotonic()
                    try:
                        cfg = _query_assignment(session, settings.site)
                    except Exception as err:  # a failed query must not stop recording
                        log.warning("assignment query failed: %s", err)
                        continue
                    answered = answered or cfg is not None
                    # Another site's, or an empty one (a fusion started without a clinic
                    # file, waiting for `assign --set`), would route nothing: keep ours.
                    ours = cfg is not None and cfg.site == settings.site and bool(cfg.beds)
                    if ours and cfg != rec.config:
                        pending.put(cfg)

        threading.Thread(target=refresher, name="assignment", daemon=True).start()
        recovered: list[Path] = []
        if settings.recover_after_s > 0:
            threading.Thread(
                target=_sweeper, args=(settings, stop, recovered), name="recover", daemon=True
            ).start()
        log.info(
            "recording site %s (beds: %s) into %s",
            settings.site,
            ", ".join(settings.beds) or "all",
            settings.data_dir,
        )
        print(f"recorder ready: site {settings.site} -> {settings.data_dir}", flush=True)
        last_tick = last_health = 0.0
        failures = 0  # messages whose handling raised (a bug: logged, counted, skipped)
        health_key = keys.health(settings.site, "recorder", settings.instance)
        while not stop.is_set():
            n = min(len(queue), _DRAIN)  # bounded, so chunks still close on time under load
            # Behind: the derived viewer channels give way first, the lossless ones go on.
            rec.shed_viewer = len(queue) > settings.shed_viewer_above
            rec.queue_dropped = dropped[0]
            for _ in range(n):
                item = queue.popleft()
                try:
                    _dispatch(rec, *item)
                except Exception:  # no payload on any key may stop the recording
                    failures += 1
                    if failures <= 10 or failures % 1000 == 0:
                        log.exception("message on %s not recorded (%d so far)", item[0], failures)
            if not pending.empty():
                cfg = None
                while not pending.empty():  # the newest wins
                    cfg = pending.get_nowait()
                rec.set_config(cfg)
            now = time.monotonic()
            if now - last_tick >= _TICK_S:
                try:
                    rec.tick()
                except Exception:  # a bug in one session's flush must not stop the others
                    log.exception("recorder tick failed; continuing")
                last_tick = now
            if now - last_health >= _HEALTH_S:
                last_health = now
                health = _health(rec, settings, len(queue), len(recovered), dropped[0])
                rec.publish(health_key, health.to_bytes())
            if not n:
                stop.wait(0.005)
        # Files first: whatever happens to the session afterwards, they are complete. What is
        # queued is written; what still arrives is not (the drain must end, data flowing or not).
        closing.set()
        while queue:
            item = queue.popleft()
            try:
                _dispatch(rec, *item)
            except Exception:
                log.exception("message on %s not recorded", item[0])
        rec.close("shutdown")
        sub.undeclare()
    for path, n, reason in rec.closed_files:
        print(f"recorded {n} messages -> {path} ({reason})", flush=True)
    for err in rec.errors[:20]:
        print(f"error: {err}", flush=True)
    return 1 if rec.errors else 0
