"""The clinic's archive sender on Zenoh: queryables for the pending list, file ranges and the
cloud's confirmation, and an offer put whenever a file becomes ready (docs/cloud.md)."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from runtime.transport import open_when_reachable
from schemas import keys
from schemas.archive import (
    ArchiveError,
    ArchiveHealth,
    ConfirmReply,
    OfferList,
    Receipt,
    parse_file_key,
)
from schemas.messages import from_bytes
from services.archive.clinic import ClinicArchive
from services.archive.settings import ArchiveSettings

log = logging.getLogger("kinestream.archive")


class Sender:
    def __init__(self, session: zenoh.Session, clinic: ClinicArchive, settings: ArchiveSettings):
        self.session = session
        self.clinic = clinic
        self.settings = settings
        self.site = settings.site
        self.served_bytes = 0
        self.last_served_ns: int | None = None
        self.errors = 0  # failed scans
        self.last_error = ""
        self._lock = threading.Lock()
        self._decls = [
            session.declare_queryable(keys.archive_pending(self.site), self._on_pending),
            session.declare_queryable(keys.archive_file_any(self.site), self._on_file),
            session.declare_queryable(keys.archive_confirm_any(self.site), self._on_confirm),
        ]
        # session.put, not a declared publisher: behind the role ACL the archive's session never
        # hears the cloud's subscription (declare_subscriber does not reach it), and a
        # publisher that sees no subscriber drops its puts.
        self._offer_key = keys.archive_offer(self.site)

    def _list(self, offers) -> bytes:
        return OfferList(
            site=self.site, instance=self.settings.instance, t_ns=time.time_ns(), offers=offers
        ).to_bytes()

    def _on_pending(self, q: zenoh.Query) -> None:
        try:
            q.reply(keys.archive_pending(self.site), self._list(self.clinic.pending()[:1000]))
        finally:
            q.drop()

    def _on_file(self, q: zenoh.Query) -> None:
        try:
            _, bed, session_id = parse_file_key(str(q.key_expr))
            p = q.parameters
            size = min(int(p.get("size") or 0), self.settings.max_chunk_bytes)
            data = self.clinic.read(
                bed, session_id, offset=int(p.get("offset") or 0), size=size,
                sha256=p.get("sha256") or "",
            )  # fmt: skip
            q.reply(q.key_expr, data)
            with self._lock:
                self.served_bytes += len(data)
                self.last_served_ns = time.time_ns()
        except (ArchiveError, ValueError) as err:
            q.reply_err(str(err))
        finally:
            q.drop()

    def _on_confirm(self, q: zenoh.Query) -> None:
        try:
            receipt = from_bytes(Receipt, q.payload.to_bytes() if q.payload else b"")
            ok, why = self.clinic.confirm(receipt)
            q.reply(q.key_expr, ConfirmReply(ok=ok, reason=why).to_bytes())
        except Exception as err:  # a bad receipt is refused, the sender goes on
            q.reply(q.key_expr, ConfirmReply(ok=False, reason=str(err)).to_bytes())
        finally:
            q.drop()

    def announce(self, offers) -> None:
        if offers:
            self.session.put(self._offer_key, self._list(offers))

    def health(self) -> ArchiveHealth:
        pending = self.clinic.pending()
        with self._lock:
            served, last_served = self.served_bytes, self.last_served_ns
        return ArchiveHealth(
            site=self.site,
            instance=self.settings.instance,
            t_ns=time.time_ns(),
            pending_files=len(pending),
            pending_bytes=sum(o.size for o in pending),
            oldest_pending_ns=min((o.closed_ns for o in pending), default=None),
            confirmed=self.clinic.confirmed,
            served_bytes=served,
            last_served_ns=last_served,
            last_confirmed_ns=self.clinic.last_confirmed_ns,
            recovered=len(self.clinic.recovered),
            refused=self.clinic.refused,
            errors=self.errors,
            last_error=self.last_error,
        )

    def report(self, stop: threading.Event, *, every_s: float = 1.0) -> None:
        """Put this sender's health every `every_s` until `stop` (a session put, as the offers:
        `kinestream status` of the site, here or on the cloud, shows it)."""
        key = keys.health(self.site, "archive", self.settings.instance)
        while not stop.wait(every_s):
            try:
                self.session.put(
                    key, self.health().to_bytes(), congestion_control=zenoh.CongestionControl.DROP
                )
            except Exception as err:  # a closing session: the next report, or the end
                log.debug("archive: health not sent: %s", err)

    def close(self) -> None:
        for d in self._decls:
            d.undeclare()


def main(conf: zenoh.Config, settings: ArchiveSettings, *, stop: threading.Event) -> int:
    clinic = ClinicArchive(settings.data_dir, site=settings.site, settle_s=settings.settle_s)
    session = open_when_reachable(conf, stop=stop, log=log)
    if session is None:
        return 0
    with session:
        sender = Sender(session, clinic, settings)
        log.info("archive: offering the closed sessions of %s", clinic.root)
        done = threading.Event()
        reporter = threading.Thread(target=sender.report, args=(done,), daemon=True)
        reporter.start()
        last_offer = last_expire = -1e9  # both at once on start
        while not stop.is_set():
            try:
                new = clinic.scan(on_new=lambda o: sender.announce([o]))
                if new:
                    log.info("archive: %d new file(s) offered to the cloud", len(new))
                if time.monotonic() - last_offer >= settings.offer_every_s:
                    last_offer = time.monotonic()
                    sender.announce(clinic.pending()[:1000])
                if time.monotonic() - last_expire >= 60.0:  # days matter, not seconds
                    last_expire = time.monotonic()
                    for gone in clinic.expire(retention_days=settings.retention_days):
                        log.info(
                            "archive: %s deleted (retention %g days)", gone, settings.retention_days
                        )
            except Exception as err:  # the next scan tries again
                sender.errors += 1
                sender.last_error = str(err)[:200]
                log.exception("archive: scan failed")
            stop.wait(settings.scan_every_s)
        done.set()
        reporter.join(timeout=5)
        sender.close()
    log.info(
        "archive: stopped; %d file(s) confirmed, %d bytes served, %d waiting",
        clinic.confirmed, sender.served_bytes, len(clinic.pending()),
    )  # fmt: skip
    return 0
