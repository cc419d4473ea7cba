"""The archive's contract between a clinic's sender (`kinestream archive`) and the cloud's
receiver (`kinestream cloud`): the messages on `schemas.keys.archive_*` and both sides' health.

The cloud pulls; the clinic only answers and announces, so the transfer fits the per-site access
control as it is (docs/deployment.md): a clinic publishes and answers on its own subtree only,
the cloud subscribes and queries every site and never publishes into one.

    kinestream/<site>/archive/offer                    put by the clinic: an OfferList (new files)
    kinestream/<site>/archive/pending                  queryable (clinic): the OfferList of every
                                                       closed file not yet confirmed
    kinestream/<site>/archive/file/<bed>/<session>     queryable (clinic): bytes of the file,
                                                       `?offset=N;size=M;sha256=H`
    kinestream/<site>/archive/confirm/<bed>/<session>  queryable (clinic): the cloud's Receipt as
                                                       query payload; replies a ConfirmReply
    kinestream/<site>/health/archive/<instance>        the sender's ArchiveHealth, once a second
    kinestream/<cloud site>/health/cloud/<instance>    the receiver's CloudHealth, once a second

Exactly once: a file is identified by (site, bed, session, sha256); the cloud keeps one copy
and one catalogue row per identity, and answers a repeated offer with the same receipt.
"""

from __future__ import annotations

from pydantic import Field

from schemas import keys
from schemas.errors import KinestreamError
from schemas.messages import Message

SCOPE = "archive"


class ArchiveError(KinestreamError):
    """A transfer step failed (file unknown or changed, link down, checksum mismatch)."""


def parse_file_key(key: str) -> tuple[str, str, str]:
    """`kinestream/<site>/archive/{file,confirm}/<bed>/<session>` -> (site, bed, session)."""
    parts = str(key).split("/")
    if len(parts) != 6 or parts[0] != keys.ROOT or parts[2] != SCOPE:
        raise ArchiveError(f"not an archive file key: {key!r}")
    site, bed, session = parts[1], parts[4], parts[5]
    for v, what in ((site, "site"), (bed, "bed"), (session, "session")):
        try:
            keys.check_id(v, what=what)
        except ValueError as err:
            raise ArchiveError(str(err)) from None
    return site, bed, session


class Offer(Message):
    """A closed, whole session file a clinic holds until the cloud confirms it."""

    site: str
    bed: str
    session_id: str
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    size: int = Field(ge=0)
    closed_ns: int  # the file's mtime: when the recorder closed it (or recovery rewrote it)

    @property
    def key(self) -> tuple[str, str, str, str]:
        return (self.site, self.bed, self.session_id, self.sha256)


class OfferList(Message):
    site: str
    instance: str
    t_ns: int
    offers: list[Offer]


class Receipt(Message):
    """The cloud's word that it holds the file whole (checksum verified) and catalogued."""

    site: str
    bed: str
    session_id: str
    sha256: str
    size: int
    archive_path: str  # relative to the archive: <site>/<bed>/<session>.mcap
    catalogue_id: int
    archived_ns: int  # when the cloud first had it whole
    cloud: str  # the cloud receiver's instance


class ConfirmReply(Message):
    ok: bool
    reason: str = ""


# --- health: what `kinestream status` shows of the archive ---------------------------------------
class ArchiveHealth(Message):
    """The clinic's sender, once a second on `keys.health(site, "archive", instance)`."""

    site: str
    instance: str
    t_ns: int
    pending_files: int  # closed, whole files the cloud has not confirmed yet
    pending_bytes: int
    oldest_pending_ns: int | None = None  # close time of the oldest waiting file
    confirmed: int = 0  # files the cloud confirmed since this sender started
    served_bytes: int = 0  # bytes of files served to the cloud since start
    last_served_ns: int | None = None  # when the cloud last fetched a range (wall clock)
    last_confirmed_ns: int | None = None  # when the cloud last confirmed a file
    recovered: int = 0  # torn files made whole before they were offered
    refused: int = 0  # files not sent: not readable whole, or another site's or session's
    errors: int = 0  # scans that failed
    last_error: str = ""


class CloudSite(Message):
    """What the cloud's receiver knows of one site."""

    site: str
    queued: int = 0  # offered files waiting for a transfer slot
    busy: int = 0  # files being transferred now
    archived: int = 0  # files archived and catalogued since the receiver started
    failures: int = 0  # transfers given up for now (link down, checksum): tried again later
    last_offer_ns: int | None = None  # when the site last answered or announced (wall clock)
    last_archived_ns: int | None = None
    last_error: str = ""


class CloudHealth(Message):
    """The cloud's receiver, once a second on `keys.health(<its site>, "cloud", instance)`."""

    site: str  # the cloud's own site id (not a clinic's)
    instance: str
    t_ns: int
    archived: int
    repeated: int  # offers of files already held: answered with the receipt only
    resumed: int  # transfers that went on from a part file
    bytes_fetched: int
    failures: int
    partial_files: int  # part files waiting to be resumed
    catalogue_sessions: int | None = None  # rows in the catalogue (None: not counted yet)
    catalogue_errors: int = 0
    sites: list[CloudSite] = Field(default_factory=list)


# The optional services' health (a site runs them or not): `keys.health(site, <service>, i)`.
ARCHIVE_HEALTH: dict[str, type[Message]] = {"archive": ArchiveHealth, "cloud": CloudHealth}
