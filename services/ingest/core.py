"""One ingest process's receive state without sockets or Zenoh: datagrams in, (key, payload) out.

Per drain: parse, drop duplicates (the trackers), count, bundle every stream of the drain in one
message and each unit's status as its own; per health period, the `IngestHealth` report and the
warnings that are due. The edge (service.py) reads the socket and publishes what comes out.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from schemas import keys
from schemas.config import ClinicConfig
from schemas.messages import UnitStatus
from services.ingest.batcher import bundle
from services.ingest.health import DrainRejectLog, IngestStats
from services.ingest.protocol import parse_datagrams
from services.ingest.settings import IngestSettings
from services.ingest.sources import SourceFilter, allowed_units
from services.ingest.tracker import TrackerSet

log = logging.getLogger("kinestream.ingest")

Out = list[tuple[str, bytes]]


class Ingest:
    """Trackers, statistics and rejection log of one process; `clinic` for
    `allow_units = "assigned"`; `mono` the monotonic clock (s) of eviction and uptime."""

    def __init__(
        self,
        settings: IngestSettings,
        *,
        clinic: ClinicConfig | None = None,
        mono: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings, self.site = settings, settings.site
        self.trackers = TrackerSet(
            window=settings.window,
            max_sensors=settings.max_sensors,
            evict_idle_s=settings.evict_idle_s,
            allow_units=allowed_units(settings.allow_units, clinic=clinic),
        )
        self.sources = (
            SourceFilter(settings.allow_sources) if settings.allow_sources is not None else None
        )
        self.stats = IngestStats()
        self.rejects = DrainRejectLog(period_s=settings.reject_log_period_s)
        self._data_key = keys.data(self.site, "raw", settings.instance)
        self._health_key = keys.health(self.site, "ingest", settings.instance)
        self._mono = mono
        self._drops_logged = 0
        self._evicted_logged = self._resyncs_logged = 0
        self.started = mono()

    def process(self, datagrams: list[bytes], t_host: list[int], sources: list[tuple]) -> Out:
        """One drain: parse, drop duplicates, one bundle of every stream, then status."""
        blocked: set[int] = set()
        if self.sources is not None:
            ok = self.sources.allowed
            blocked = {d for d, a in enumerate(sources) if not ok(a[0])}
        parsed = parse_datagrams(datagrams, t_host_ns=t_host, blocked=blocked)
        duplicates = self.trackers.apply(parsed, now_s=self._mono())
        self.stats.add(parsed, valid=parsed.accepted + duplicates)
        if parsed.rejected:
            self.rejects.add(parsed, sources=[f"{a[0]}:{a[1]}" for a in sources])
        out: Out = []
        batch = bundle(parsed, max_batch=self.settings.max_batch)  # the drain in one message
        if len(batch):
            out.append((self._data_key, batch.finish()))
        for r in parsed.status:
            msg = UnitStatus(
                site=self.site,
                unit=r.unit,
                t_host_ns=r.t_host_ns,
                t_us=r.t_us,
                seq=r.seq,
                fields=r.fields,
            )
            out.append((keys.unit_status(self.site, r.unit), msg.to_bytes()))
        return out

    def report(self, now: float, *, t_ns: int, rx_dropped: int = -1) -> Out:
        """The health message, and the warnings that are due logged; `rx_dropped` the
        datagrams the host dropped unread since start (-1: unknown)."""
        for line in self.rejects.lines(now):
            log.warning(line)
        if rx_dropped > self._drops_logged:
            log.warning(
                "the host dropped %d datagrams: ingest cannot keep up (too much load, or too "
                "few cores for this clinic)", rx_dropped - self._drops_logged,
            )  # fmt: skip
            self._drops_logged = rx_dropped
        tr = self.trackers
        if tr.evicted > self._evicted_logged:
            log.warning(
                "forgot %d idle sensor(s) to make room in the sensor table (max_sensors %d)",
                tr.evicted - self._evicted_logged, tr.max_sensors,
            )  # fmt: skip
            self._evicted_logged = tr.evicted
        resyncs = tr.resyncs()
        if resyncs > self._resyncs_logged:
            log.warning(
                "%d seq jump(s) too large to be loss: counted as resyncs, not lost samples",
                resyncs - self._resyncs_logged,
            )
        self._resyncs_logged = resyncs
        health = self.stats.report(
            site=self.site,
            instance=self.settings.instance,
            t_ns=t_ns,
            uptime_s=now - self.started,
            trackers=self.trackers,
            rx_dropped=rx_dropped,
        )
        return [(self._health_key, health.to_bytes())]
