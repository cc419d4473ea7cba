"""The clinic side of the archive, without Zenoh: which session files are closed and whole,
what to offer, the bytes of a file, the cloud's confirmation and retention.

A file is closed when no process holds its lock (the recorder flock()s every file it writes)
and it ends with an MCAP footer; it is offered only once `recording` reads it whole and
it carries the recorder's session metadata. A torn file (a recorder killed mid-session) that has
not changed for `settle_s` is first made whole by the recorder's own recovery, run as
`kinestream recover FILE` (the damaged original stays as FILE.torn and is never offered).

Confirmed files get a sidecar `<file>.archived` (the cloud's Receipt JSON plus the clinic's
time); they are never offered again, and deleted only by an explicit retention setting.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from recording.format import META_SESSION, REPROCESSED_SUFFIX
from recording.reader import RecordingError, ScanResult, is_complete, scan
from schemas import keys
from schemas.archive import ArchiveError, Offer, Receipt

log = logging.getLogger("kinestream.archive")

SIDECAR = ".archived"


def sidecar(path: Path) -> Path:
    return path.with_name(path.name + SIDECAR)


@contextlib.contextmanager
def try_lock(path: Path, *, exclusive: bool = False):
    """Yield an open file holding a shared (or exclusive) lock, or None if a writer holds it."""
    with open(path, "rb") as f:
        try:
            fcntl.flock(f.fileno(), (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except OSError:
            yield None
            return
        try:
            yield f
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def recover_with_cli(path: Path) -> None:
    """The recorder's recovery, as a process: `kinestream recover FILE` (in place, keeps .torn)."""
    done = subprocess.run(
        [sys.executable, "-m", "services.cli", "recover", str(path)],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    if done.returncode != 0:
        raise ArchiveError(f"kinestream recover {path} failed: {done.stderr.strip()[-500:]}")


@dataclass
class _Known:
    mtime_ns: int
    size: int
    offer: Offer | None  # None: not offerable (unreadable, foreign); judged once per mtime


class ClinicArchive:
    """Closed session files of one site's data directory and their archive state."""

    def __init__(
        self,
        data_dir: str | Path,
        *,
        site: str,
        settle_s: float = 10.0,
        recover: Callable[[Path], None] = recover_with_cli,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.site = keys.check_id(site, what="site")
        self.root = Path(data_dir) / site
        self.settle_s = settle_s
        self._recover = recover
        self._wall_ns = wall_ns
        self._lock = threading.Lock()
        self._known: dict[Path, _Known] = {}
        self.recovered: list[Path] = []
        self.confirmed = 0
        self.last_confirmed_ns: int | None = None
        self.refused = 0  # files judged not offerable (unreadable whole, another session's)

    # --- finding closed files ------------------------------------------------------------------
    def _path(self, bed: str, session_id: str) -> Path:
        keys.check_id(bed, what="bed")
        keys.check_id(session_id, what="session")
        return self.root / bed / f"{session_id}.mcap"

    def scan(self, *, on_new: Callable[[Offer], None] | None = None) -> list[Offer]:
        """Look at every session file once more; returns the offers that are new (`on_new`
        hears each as soon as it is judged: a long first scan need not finish first)."""
        new: list[Offer] = []
        if not self.root.is_dir():
            return new
        now_s = self._wall_ns() * 1e-9
        seen: set[Path] = set()
        for path in sorted(self.root.glob("*/*.mcap")):
            if path.name.endswith(REPROCESSED_SUFFIX):
                continue  # derived from its original's raw data (which is archived): not a session
            seen.add(path)
            try:
                offer = self._judge(path, now_s)
            except Exception as err:  # one bad file must not stop the others
                log.warning("archive: cannot judge %s: %s", path, err)
                continue
            if offer is not None:
                new.append(offer)
                if on_new is not None:
                    on_new(offer)
        with self._lock:
            for gone in set(self._known) - seen:
                del self._known[gone]
        return new

    def _judge(self, path: Path, now_s: float) -> Offer | None:
        if sidecar(path).exists():
            with self._lock:
                self._known.pop(path, None)
            return None
        st = path.stat()
        with self._lock:
            k = self._known.get(path)
        if k is not None and (k.mtime_ns, k.size) == (st.st_mtime_ns, st.st_size):
            return None  # judged already, unchanged
        if not is_complete(path):
            if now_s - st.st_mtime_ns * 1e-9 < self.settle_s:
                return None  # maybe just created, or a live file: look again later
            with try_lock(path, exclusive=True) as held:
                if held is None:
                    return None  # a live recorder writes it (or recovers it right now)
                log.warning("archive: %s is torn; recovering it before it is sent", path)
                self._recover(path)
            self.recovered.append(path)
            st = path.stat()
        offer = None
        with try_lock(path) as held:
            if held is None:
                return None  # live
            if not is_complete(path):
                return None  # recovered meanwhile, or being written: next scan
            res = ScanResult()
            try:
                for _ in scan(path, result=res):
                    pass
            except RecordingError as err:
                res.torn, res.error = True, str(err)
            info = res.metadata.get(META_SESSION, {})
            want = (self.site, path.parent.name, path.stem)
            got = (info.get("site"), info.get("bed"), info.get("session_id"))
            if res.torn:
                self.refused += 1
                log.warning("archive: %s is not readable whole (%s); not sent", path, res.error)
            elif got != want:
                self.refused += 1
                log.warning("archive: %s holds session %s, not %s; not sent", path, got, want)
            else:
                with open(path, "rb") as f:
                    sha = hashlib.file_digest(f, "sha256").hexdigest()
                st2 = path.stat()
                if (st2.st_mtime_ns, st2.st_size) == (st.st_mtime_ns, st.st_size):
                    offer = Offer(
                        site=self.site,
                        bed=path.parent.name,
                        session_id=path.stem,
                        sha256=sha,
                        size=st.st_size,
                        closed_ns=st.st_mtime_ns,
                    )
                else:
                    return None  # changed while hashed: next scan
        with self._lock:
            self._known[path] = _Known(st.st_mtime_ns, st.st_size, offer)
        return offer

    def pending(self) -> list[Offer]:
        """Every closed, whole file the cloud has not confirmed, oldest first."""
        with self._lock:
            found = [k.offer for k in self._known.values() if k.offer is not None]
        return sorted(found, key=lambda o: (o.closed_ns, o.bed, o.session_id))

    def _offer(self, bed: str, session_id: str) -> Offer | None:
        with self._lock:
            k = self._known.get(self._path(bed, session_id))
        return k.offer if k is not None else None

    # --- serving and confirming ----------------------------------------------------------------
    def read(self, bed: str, session_id: str, *, offset: int, size: int, sha256: str) -> bytes:
        """Bytes [offset, offset+size) of an offered file whose checksum is still `sha256`."""
        offer = self._offer(bed, session_id)
        if offer is None:
            raise ArchiveError(f"{bed}/{session_id}: not offered here (archived or unknown)")
        if offer.sha256 != sha256:
            raise ArchiveError(f"{bed}/{session_id}: changed (sha256 now {offer.sha256})")
        if offset < 0 or size <= 0 or offset > offer.size:
            raise ArchiveError(f"{bed}/{session_id}: bad range {offset}+{size} of {offer.size}")
        path = self._path(bed, session_id)
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(min(size, offer.size - offset))

    def confirm(self, receipt: Receipt) -> tuple[bool, str]:
        """The cloud holds the file: write the sidecar (once) if the receipt is for this file."""
        if receipt.site != self.site:
            return False, f"receipt for site {receipt.site}, this is {self.site}"
        path = self._path(receipt.bed, receipt.session_id)
        side = sidecar(path)
        if side.exists():
            try:
                same = json.loads(side.read_text()).get("sha256") == receipt.sha256
            except ValueError:
                same = False
            return same, "" if same else "archived already with another checksum"
        offer = self._offer(receipt.bed, receipt.session_id)
        if offer is None:
            return False, "not offered here"
        if (offer.sha256, offer.size) != (receipt.sha256, receipt.size):
            return False, f"checksum or size differ from the file here (sha256 {offer.sha256})"
        doc = receipt.model_dump(mode="json") | {"confirmed_ns": self._wall_ns()}
        tmp = side.with_name(side.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, side)
        with self._lock:
            self._known.pop(path, None)
            self.confirmed += 1
            self.last_confirmed_ns = doc["confirmed_ns"]
        log.info(
            "archive: %s/%s confirmed by the cloud (%s)",
            receipt.bed,
            receipt.session_id,
            receipt.cloud,
        )
        return True, ""

    # --- retention -----------------------------------------------------------------------------
    def expire(self, *, retention_days: float) -> list[Path]:
        """Delete archived files confirmed more than `retention_days` ago (0: never). The
        sidecar stays, as the record that the cloud has the file."""
        if retention_days <= 0 or not self.root.is_dir():
            return []
        limit_ns = self._wall_ns() - int(retention_days * 86_400e9)
        gone = []
        for side in sorted(self.root.glob(f"*/*.mcap{SIDECAR}")):
            path = side.with_name(side.name.removesuffix(SIDECAR))
            try:
                doc = json.loads(side.read_text())
                if int(doc["confirmed_ns"]) > limit_ns or not path.exists():
                    continue
                if path.stat().st_size != int(doc["size"]):
                    log.warning("archive: %s changed after it was archived; kept", path)
                    continue
                path.unlink()
                gone.append(path)
            except (OSError, ValueError, KeyError) as err:
                log.warning("archive: retention of %s: %s", path, err)
        return gone
