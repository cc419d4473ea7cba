"""The sessions page: a bed's recordings under `<data>/<site>/<bed>/<session>.mcap`, and their
report, CSV and OpenSim exports, made on demand by the `kinestream report` / `export` commands
(run as subprocesses: the console never imports another service)."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import sys
from datetime import UTC, datetime
from pathlib import Path

from recording.format import REPROCESSED_SUFFIX
from schemas import keys
from schemas.errors import KinestreamError

TOOL_TIMEOUT_S = 180.0
_STAMP_RE = re.compile(r"^(\d{8}T\d{6}Z)")


class RecordingUnavailable(KinestreamError):
    """A session file is missing, or its report or export could not be made."""


class Recordings:
    def __init__(self, *, data_dir: Path, cache_dir: Path, site: str) -> None:
        self.data_dir, self.cache_dir, self.site = Path(data_dir), Path(cache_dir), site

    def _bed_dir(self, bed: str) -> Path:
        return (
            self.data_dir / keys.check_id(self.site, what="site") / keys.check_id(bed, what="bed")
        )

    def file(self, bed: str, session: str) -> Path:
        """The recording of one session; ids are checked so no path can leave the bed's dir."""
        p = self._bed_dir(bed) / f"{keys.check_id(session, what='session')}.mcap"
        if not p.is_file():
            raise RecordingUnavailable(f"no recording {session} of bed {bed}")
        return p

    def out_dir(self, bed: str) -> Path:
        return self.cache_dir / self.site / keys.check_id(bed, what="bed")

    def list(self, bed: str) -> list[dict]:
        """Newest first: id, start (UTC, from the id), size, whether report/CSV exist."""
        d = self._bed_dir(bed)
        out = []
        for p in _recordings(d):
            sid = p.stem
            m = _STAMP_RE.match(sid)
            started = None
            if m:
                t = datetime.strptime(m.group(1), "%Y%m%dT%H%M%SZ").replace(tzinfo=UTC)
                started = t.isoformat().replace("+00:00", "Z")
            st = p.stat()
            o = self.out_dir(bed)
            out.append(
                {
                    "session": sid,
                    "started": started,
                    "size_bytes": st.st_size,
                    "modified": datetime.fromtimestamp(st.st_mtime, UTC).isoformat(),
                    "report": (o / f"{sid}.report.html").is_file(),
                    "csv": (o / f"{sid}.csv").is_file(),
                    "torn": (d / f"{sid}.mcap.torn").exists(),
                    # `kinestream reprocess` wrote a recomputed copy beside it (listed with it).
                    "reprocessed": (d / f"{sid}{REPROCESSED_SUFFIX}").is_file(),
                    "validation": validation_of(d / f"{sid}.validation.json"),
                }
            )
        return out

    def open_sessions(self, beds: list[str]) -> dict[str, str | None]:
        """bed -> the session the recorder is writing now (None: not recording)."""
        locked = _write_locked()
        out: dict[str, str | None] = {}
        for bed in beds:
            out[bed] = None
            d = self._bed_dir(bed)
            for p in _recordings(d):
                with contextlib.suppress(OSError):
                    st = p.stat()
                    if (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino) in locked:
                        out[bed] = p.stem
                        break
        return out

    async def report(self, bed: str, session: str) -> tuple[Path, Path]:
        """PNG and HTML report (made once, again if the recording changed since)."""
        src = self.file(bed, session)
        o = self.out_dir(bed)
        png, html = o / f"{session}.report.png", o / f"{session}.report.html"
        if not _fresh(html, src) or not png.is_file():
            o.mkdir(parents=True, exist_ok=True)
            await _kinestream("report", str(src), "--out", str(o))
        if not html.is_file():
            raise RecordingUnavailable(f"the report of {session} was not written")
        return png, html

    async def csv(self, bed: str, session: str) -> Path:
        src = self.file(bed, session)
        out = self.out_dir(bed) / f"{session}.csv"
        if not _fresh(out, src):
            out.parent.mkdir(parents=True, exist_ok=True)
            await _kinestream("export", str(src), "--csv", str(out))
        return out

    async def opensim(self, bed: str, session: str, ext: str) -> Path:
        """The OpenSim joint angles (.mot) or segment orientations (.sto) of a session."""
        src = self.file(bed, session)
        d = self.out_dir(bed) / "opensim"
        out = d / f"{session}.{ext}"
        if not _fresh(out, src):
            d.mkdir(parents=True, exist_ok=True)
            await _kinestream("export", str(src), "--opensim", str(d))
        if not out.is_file():
            raise RecordingUnavailable(f"session {session} has no OpenSim .{ext} (no data for it)")
        return out


def _recordings(d: Path) -> list[Path]:
    """A bed directory's session files, newest first; a reprocessed copy belongs to its
    original's entry, not one of its own (its name is no session id)."""
    if not d.is_dir():
        return []
    return sorted(
        (p for p in d.glob("*.mcap") if not p.name.endswith(REPROCESSED_SUFFIX)), reverse=True
    )


def validation_of(path: Path) -> list[dict] | None:
    """RMSE against optical capture per motion, from `kinestream validate`'s JSON beside the
    recording (None: the session was not validated, or the file is unreadable)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return [
            {"motion": str(a["motion"]), "rmse_deg": float(a["rmse_deg"]), "n": int(a["n"])}
            for a in doc["agreement"]
            if a.get("rmse_deg") is not None
        ]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write_locked() -> set[tuple[int, int, int]]:
    """(major, minor, inode) of every file some process holds an exclusive flock on: the
    recorder's open session files (services/recorder/writer.py locks each file it writes).
    Read from /proc/locks, so the console never takes a lock that could race the recorder."""
    out = set()
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK" and f[3] == "WRITE":
            with contextlib.suppress(ValueError):
                maj, mnr, ino = f[5].split(":")
                out.add((int(maj, 16), int(mnr, 16), int(ino)))
    return out


def _fresh(out: Path, src: Path) -> bool:
    return out.is_file() and out.stat().st_mtime >= src.stat().st_mtime


async def _kinestream(*args: str) -> str:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "services.cli", *args,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )  # fmt: skip
    try:
        out, _ = await asyncio.wait_for(proc.communicate(), TOOL_TIMEOUT_S)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise RecordingUnavailable(
            f"kinestream {args[0]} took longer than {TOOL_TIMEOUT_S:.0f} s"
        ) from None
    text = out.decode(errors="replace").strip()
    if proc.returncode != 0:
        raise RecordingUnavailable(
            f"kinestream {args[0]} failed: {text.splitlines()[-1] if text else proc.returncode}"
        )
    return text
