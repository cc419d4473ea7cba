"""The archive's wire format: keys and messages between a clinic's sender and the cloud.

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

Exactly once: a file is identified by (site, bed, session, sha256); the cloud keeps one copy
and one catalogue row per identity, and answers a repeated offer with the same receipt.
The keys are `schemas.keys.archive_*`.
"""

from __future__ import annotations

import hashlib

from pydantic import Field

from schemas import keys
from schemas.errors import KinestreamError
from schemas.messages import Message

SCOPE = "archive"


class ArchiveError(KinestreamError):
    """A transfer step failed (file unknown or changed, link down, checksum mismatch)."""


def sha256_file(path, *, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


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
