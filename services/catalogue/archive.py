"""The cloud side of the archive, without Zenoh: resume, verify, file away, catalogue.

`CloudArchive.transfer(offer, fetch)` brings one offered file into
`<archive>/<site>/<bed>/<session>.mcap`: bytes go to `<archive>/.partial/...<sha256>.part`
and a transfer cut by a link drop or a restart of either side resumes at the part's length;
the whole file must match the offer's SHA-256 and size before it is moved into place (an
atomic rename) and catalogued. An offer the catalogue already holds (same site, bed, session,
checksum) is answered with the same receipt and nothing is fetched: exactly once.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

from schemas.archive import ArchiveError, Offer, Receipt
from services.catalogue.db import Catalogue, Stored
from services.catalogue.read import read_row, sha256_file

log = logging.getLogger("kinestream.cloud")

# fetch(offer, offset, size) -> up to `size` bytes of the file from `offset` (raises on failure)
Fetch = Callable[[Offer, int, int], bytes]


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class CloudArchive:
    def __init__(
        self,
        archive_dir: str | Path,
        catalogue: Catalogue,
        *,
        instance: str = "cloud",
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.root = Path(archive_dir)
        self.catalogue = catalogue
        self.instance = instance
        self._wall_ns = wall_ns
        self._lock = threading.Lock()
        # counters
        self.archived = 0  # files added to the archive and the catalogue
        self.repeated = 0  # offers of files already held: receipt only
        self.resumed = 0  # transfers that went on from a part file
        self.bytes_fetched = 0
        self.failures = 0

    def final_path(self, o: Offer) -> Path:
        return self.root / o.site / o.bed / f"{o.session_id}.mcap"

    def part_path(self, o: Offer) -> Path:
        return self.root / ".partial" / o.site / o.bed / f"{o.session_id}.{o.sha256}.part"

    def _receipt(self, o: Offer, s: Stored) -> Receipt:
        return Receipt(
            site=o.site,
            bed=o.bed,
            session_id=o.session_id,
            sha256=o.sha256,
            size=s.row.file_size,
            archive_path=s.archive_path,
            catalogue_id=s.id,
            archived_ns=s.archived_ns,
            cloud=self.instance,
        )

    def held(self, o: Offer) -> Receipt | None:
        """The receipt of a file the archive already holds whole and catalogued."""
        s = self.catalogue.find(o.key)
        return self._receipt(o, s) if s is not None else None

    def _destination(self, o: Offer) -> Path:
        """Where the file goes: its place, unless that holds other bytes under the same
        session id (never overwritten): then beside it, named by its checksum."""
        final = self.final_path(o)
        if final.exists() and not (
            final.stat().st_size == o.size and sha256_file(final) == o.sha256
        ):
            alt = final.with_name(f"{o.session_id}.{o.sha256[:12]}.mcap")
            log.warning("%s exists with other bytes: this file goes to %s", final, alt.name)
            return alt
        return final

    def transfer(self, o: Offer, fetch: Fetch, *, chunk_bytes: int = 1 << 20) -> Receipt:
        """Archive and catalogue one offered file (see the module doc). Raises ArchiveError if a
        chunk cannot be had (the part file stays for the next try) or the bytes do not match
        (the part is dropped)."""
        done = self.held(o)
        if done is not None:
            with self._lock:
                self.repeated += 1
            return done
        dest = self._destination(o)
        if not (dest.exists() and dest.stat().st_size == o.size and sha256_file(dest) == o.sha256):
            self._fetch(o, fetch, dest, chunk_bytes=chunk_bytes)
        row = read_row(dest, sha256=o.sha256)
        if (row.site, row.bed, row.session_id) != (o.site, o.bed, o.session_id):
            raise ArchiveError(
                f"{dest}: the file holds {row.site}/{row.bed}/{row.session_id}, not the offer's "
                f"{o.site}/{o.bed}/{o.session_id}"
            )
        rel = dest.relative_to(self.root).as_posix()
        sid, added = self.catalogue.add(row, archive_path=rel, archived_ns=self._wall_ns())
        with self._lock:
            if added:
                self.archived += 1
            else:
                self.repeated += 1
        s = self.catalogue.find(o.key)
        assert s is not None and s.id == sid
        return self._receipt(o, s)

    def _fetch(self, o: Offer, fetch: Fetch, dest: Path, *, chunk_bytes: int) -> None:
        part = self.part_path(o)
        part.parent.mkdir(parents=True, exist_ok=True)
        offset = part.stat().st_size if part.exists() else 0
        if offset > o.size:
            part.unlink()
            offset = 0
        if offset:
            with self._lock:
                self.resumed += 1
            log.info(
                "%s/%s/%s: resuming at %d of %d bytes", o.site, o.bed, o.session_id, offset, o.size
            )
        with open(part, "ab") as f:
            while offset < o.size:
                try:
                    data = fetch(o, offset, min(chunk_bytes, o.size - offset))
                except ArchiveError:
                    with self._lock:
                        self.failures += 1
                    raise
                if not data:
                    with self._lock:
                        self.failures += 1
                    raise ArchiveError(f"{o.site}/{o.bed}/{o.session_id}: empty chunk at {offset}")
                f.write(data)
                f.flush()  # the part's length is what a resume starts from
                offset += len(data)
                with self._lock:
                    self.bytes_fetched += len(data)
            os.fsync(f.fileno())
        got, size = sha256_file(part), part.stat().st_size
        if size != o.size or got != o.sha256:
            part.unlink()
            with self._lock:
                self.failures += 1
            raise ArchiveError(
                f"{o.site}/{o.bed}/{o.session_id}: sha256 {got} of {size} bytes does not match "
                f"the offer ({o.sha256}, {o.size} bytes); fetching anew"
            )
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(part, dest)
        _fsync_dir(dest.parent)
