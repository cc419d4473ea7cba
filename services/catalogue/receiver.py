"""The cloud's archive receiver on Zenoh: hears offers, asks every site for what waits, pulls
each file in ranges (resuming), verifies, files away, catalogues, then confirms to the clinic."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from runtime.transport import open_when_reachable
from schemas import keys
from schemas.archive import (
    ArchiveError,
    CloudHealth,
    CloudSite,
    ConfirmReply,
    Offer,
    OfferList,
    Receipt,
)
from schemas.messages import MessageDecodeError, from_bytes
from services.catalogue.archive import CloudArchive
from services.catalogue.rows import CatalogueError
from services.catalogue.settings import CloudSettings

log = logging.getLogger("kinestream.cloud")


class Receiver:
    def __init__(self, session: zenoh.Session, archive: CloudArchive, settings: CloudSettings):
        self.session = session
        self.archive = archive
        self.settings = settings
        self.sites = set(settings.sites)
        self.known_sites: set[str] = set(settings.sites)  # and every site heard offering
        self._cond = threading.Condition()
        self._queue: dict[tuple, Offer] = {}
        self._busy: set[tuple] = set()
        self._stop = threading.Event()
        self.confirmed = 0
        # per site, for health: archived, failures, last offer / archived (wall ns), last error
        self._site_stats: dict[str, dict] = {}
        self.catalogue_errors = 0
        self._sub = session.declare_subscriber(keys.any_site(keys.archive_offer), self._on_offers)
        self._workers = [
            threading.Thread(target=self._work, name=f"cloud-transfer-{i}", daemon=True)
            for i in range(settings.workers)
        ]
        for w in self._workers:
            w.start()

    # --- offers --------------------------------------------------------------------------------
    def _take(self, key: str, payload: bytes) -> None:
        try:
            lst = from_bytes(OfferList, payload)
        except MessageDecodeError as err:
            log.warning("cloud: invalid offer list on %s: %s", key, err)
            return
        if key.split("/")[1:2] != [lst.site]:
            # The ACL lets a clinic write under its own site only: the key is the proof.
            log.warning("cloud: offer list of site %r on %s ignored", lst.site, key)
            return
        with self._cond:
            if not self.sites or lst.site in self.sites:
                self.known_sites.add(lst.site)
                self._stat(lst.site)["last_offer_ns"] = time.time_ns()
            for o in lst.offers:
                if o.site != lst.site or (self.sites and o.site not in self.sites):
                    continue  # a site offers only its own files
                if o.key not in self._busy:
                    self._queue[o.key] = o
            self._cond.notify_all()

    def _on_offers(self, sample: zenoh.Sample) -> None:
        self._take(str(sample.key_expr), sample.payload.to_bytes())

    def poll(self) -> int:
        """Ask every site for its waiting files; returns how many answers came.

        Each known site (configured, or heard offering) is asked by its own key: a clinic
        router's ACL grants the cloud `kinestream/<site>/archive/**` per site, and a query on
        `kinestream/*/...` is wider than that and reaches nobody there. Without a configured
        list, a query on every site also finds clinics on an open link."""
        selectors = [keys.archive_pending(s) for s in sorted(self.known_sites)]
        if not self.sites:
            selectors.append(keys.any_site(keys.archive_pending))
        n = 0
        for sel in selectors:
            for reply in self.session.get(
                sel,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.settings.query_timeout_s,
            ):
                if reply.ok is not None:
                    n += 1
                    self._take(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
        return n

    # --- transfers -----------------------------------------------------------------------------
    def fetch(self, o: Offer, offset: int, size: int) -> bytes:
        key = keys.archive_file(o.site, o.bed, o.session_id)
        sel = f"{key}?offset={offset};size={size};sha256={o.sha256}"
        for reply in self.session.get(sel, timeout=self.settings.query_timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise ArchiveError(f"{o.site}: {reply.err.payload.to_string()}")
        raise ArchiveError(f"{o.site}/{o.bed}/{o.session_id}: no answer at offset {offset}")

    def confirm(self, o: Offer, receipt: Receipt) -> bool:
        key = keys.archive_confirm(o.site, o.bed, o.session_id)
        for reply in self.session.get(
            key, payload=receipt.to_bytes(), timeout=self.settings.query_timeout_s
        ):
            if reply.ok is not None:
                r = from_bytes(ConfirmReply, reply.ok.payload.to_bytes())
                if not r.ok:
                    log.warning("cloud: %s refused the receipt of %s: %s", o.site, key, r.reason)
                return r.ok
        return False

    def _work(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._queue and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    return
                k, o = next(iter(self._queue.items()))
                del self._queue[k]
                self._busy.add(k)
            try:
                t0 = time.monotonic()
                receipt = self.archive.transfer(
                    o, self.fetch, chunk_bytes=self.settings.chunk_bytes
                )
                dt = time.monotonic() - t0
                if self.confirm(o, receipt):
                    with self._cond:
                        self.confirmed += 1
                        st = self._stat(o.site)
                        st["archived"] += 1
                        st["last_archived_ns"] = time.time_ns()
                    log.info(
                        "cloud: %s/%s/%s archived and confirmed (%d bytes, %.2f s)",
                        o.site, o.bed, o.session_id, o.size, dt,
                    )  # fmt: skip
                else:
                    log.info("cloud: %s/%s/%s held; not confirmed yet", o.site, o.bed, o.session_id)
            except (ArchiveError, CatalogueError) as err:
                # The next offer or poll brings it back; a part file keeps what came.
                log.warning("cloud: not yet: %s", err)
                self._failed(o.site, err, catalogue=isinstance(err, CatalogueError))
            except Exception as err:
                log.exception("cloud: %s/%s/%s failed", o.site, o.bed, o.session_id)
                self._failed(o.site, err)
            finally:
                with self._cond:
                    self._busy.discard(k)

    def _stat(self, site: str) -> dict:
        # under self._cond
        return self._site_stats.setdefault(
            site, {"archived": 0, "failures": 0, "last_offer_ns": None, "last_archived_ns": None,
                   "last_error": ""},
        )  # fmt: skip

    def _failed(self, site: str, err: Exception, *, catalogue: bool = False) -> None:
        with self._cond:
            st = self._stat(site)
            st["failures"] += 1
            st["last_error"] = str(err)[:200]
            if catalogue:
                self.catalogue_errors += 1

    def health(self, *, catalogue_sessions: int | None) -> CloudHealth:
        a = self.archive
        partial = self.archive.root / ".partial"
        parts = sum(1 for _ in partial.glob("*/*/*.part")) if partial.is_dir() else 0
        with self._cond:
            queued: dict[str, int] = {}
            busy: dict[str, int] = {}
            for o in self._queue.values():
                queued[o.site] = queued.get(o.site, 0) + 1
            for k in self._busy:
                busy[k[0]] = busy.get(k[0], 0) + 1
            names = sorted(self.known_sites | set(self._site_stats) | set(queued) | set(busy))
            sites = [
                CloudSite(site=s, queued=queued.get(s, 0), busy=busy.get(s, 0), **self._stat(s))
                for s in names
            ]
            cat_errors = self.catalogue_errors
        return CloudHealth(
            site=self.settings.site,
            instance=self.settings.instance,
            t_ns=time.time_ns(),
            archived=a.archived,
            repeated=a.repeated,
            resumed=a.resumed,
            bytes_fetched=a.bytes_fetched,
            failures=a.failures,
            partial_files=parts,
            catalogue_sessions=catalogue_sessions,
            catalogue_errors=cat_errors,
            sites=sites,
        )

    def report(self, stop: threading.Event, *, every_s: float = 1.0) -> None:
        """Put the receiver's health every `every_s` until `stop`, under the cloud's own site
        (`kinestream status --site cloud` on the cloud); the catalogue is counted every 10 s
        and after each file archived."""
        key = keys.health(self.settings.site, "cloud", self.settings.instance)
        counted, last_count, archived = None, -1e9, -1
        while not stop.wait(every_s):
            try:
                if time.monotonic() - last_count >= 10.0 or self.archive.archived != archived:
                    last_count, archived = time.monotonic(), self.archive.archived
                    counted = self.archive.catalogue.count()
            except Exception as err:
                log.warning("cloud: cannot count the catalogue: %s", err)
                with self._cond:
                    self.catalogue_errors += 1
            try:
                self.session.put(
                    key,
                    self.health(catalogue_sessions=counted).to_bytes(),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            except Exception as err:  # a closing session
                log.debug("cloud: health not sent: %s", err)

    def idle(self) -> bool:
        with self._cond:
            return not self._queue and not self._busy

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for w in self._workers:
            w.join(timeout=self.settings.query_timeout_s + 5)
        self._sub.undeclare()


def main(conf: zenoh.Config, settings: CloudSettings, *, stop: threading.Event) -> int:
    from services.catalogue.db import Catalogue, default_url

    catalogue = Catalogue(settings.catalogue_url or default_url(settings.archive_dir))
    archive = CloudArchive(settings.archive_dir, catalogue, instance=settings.instance)
    session = open_when_reachable(conf, stop=stop, log=log)
    if session is None:
        catalogue.close()
        return 0
    with session:
        rx = Receiver(session, archive, settings)
        log.info("cloud: archiving into %s, catalogue %s", settings.archive_dir, catalogue.safe_url)
        done = threading.Event()
        reporter = threading.Thread(target=rx.report, args=(done,), daemon=True)
        reporter.start()
        while not stop.is_set():
            try:
                rx.poll()
            except Exception:
                log.exception("cloud: poll failed")
            stop.wait(settings.poll_every_s)
        done.set()
        reporter.join(timeout=15)
        rx.close()
    catalogue.close()
    log.info(
        "cloud: stopped; %d archived, %d repeated offers, %d resumed, %d bytes, %d failures",
        archive.archived, archive.repeated, archive.resumed, archive.bytes_fetched,
        archive.failures,
    )  # fmt: skip
    return 0
