"""`kinestream recover FILE [--out FILE]`: make a truncated MCAP file whole again.

A recorder killed with `kill -9` (or a power cut) leaves a file without summary and footer,
possibly ending inside a chunk. This reads it linearly (the non-seeking reader), keeps every
whole chunk, drops the torn tail and writes a complete file with summary and indexes.
Without --out the file is rewritten in place and the damaged original kept as FILE.torn.

`sweep` does that by itself for a running recorder: every torn file of its bed directories
that no process holds open (a recorder locks each file it writes) and that has not changed for
a while is recovered in place.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType, Writer

from recording.reader import RecordingError, ScanResult, is_complete, scan

log = logging.getLogger("kinestream.recorder")


@dataclass
class RecoverStats:
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    torn: bool = False
    error: str = ""
    good_bytes: int = 0
    size: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)


def recover(src: str | Path, dst: str | Path, *, compression: str = "zstd") -> RecoverStats:
    """Copy every readable record of `src` into a new, complete MCAP `dst`."""
    src, dst = Path(src), Path(dst)
    stats = RecoverStats(size=src.stat().st_size if src.exists() else 0)
    res = ScanResult()
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
        compression, CompressionType.NONE
    )
    with open(dst, "wb") as out:
        w = Writer(out, compression=comp, chunk_size=4 * 1024 * 1024)
        w.start(profile="", library="kinestream-recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}

        def on_record(rec: object) -> None:
            if isinstance(rec, Schema) and rec.id not in schema_ids:
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_ids:
                channel_ids[rec.id] = w.register_channel(
                    rec.topic,
                    rec.message_encoding,
                    schema_ids.get(rec.schema_id, 0),
                    dict(rec.metadata),
                )
                stats.channels += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
                stats.metadata += 1
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                stats.attachments += 1

        for _, ch, msg in scan(src, on_record=on_record, result=res):
            w.add_message(
                channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence
            )
            stats.messages += 1
            stats.per_topic[ch.topic] = stats.per_topic.get(ch.topic, 0) + 1
        w.finish()
    stats.torn, stats.error, stats.good_bytes = res.torn, res.error, res.good_bytes
    return stats


def recover_in_place(src: Path) -> tuple[RecoverStats, Path]:
    """Rewrite `src` whole; the damaged original is kept as `src`.torn (returned)."""
    dst = src.with_name(src.name + ".recovering")
    stats = recover(src, dst)
    backup = src.with_name(src.name + ".torn")
    os.replace(src, backup)
    os.replace(dst, src)
    return stats, backup


def sweep(
    dirs: list[Path],
    *,
    older_than_s: float,
    now: float | None = None,
    known: dict[Path, float] | None = None,
) -> list[tuple[Path, RecoverStats]]:
    """Recover, in place, every torn `*.mcap` in `dirs` that nobody writes: not changed for
    `older_than_s` and not locked by a live recorder (we hold its lock while recovering).

    `known`: path -> mtime of files already judged (complete, recovered or unrecoverable),
    kept by the caller between sweeps so that each file is read once, not every sweep. A file
    that cannot be recovered (not MCAP at all) is logged once and left as it is.
    """
    now = time.time() if now is None else now
    known = {} if known is None else known
    done = []
    for d in dirs:
        for path in sorted(Path(d).glob("*.mcap")):
            try:
                mtime = path.stat().st_mtime
                if known.get(path) == mtime or now - mtime < older_than_s:
                    continue
                if is_complete(path):
                    known[path] = mtime
                    continue
                if shutil.disk_usage(path.parent).free < 2 * path.stat().st_size:
                    continue  # no room for the copy (a full disk): the next sweep looks again
                with open(path, "rb") as f:
                    try:
                        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                    except OSError:
                        continue  # a live recorder writes it
                    stats, _ = recover_in_place(path)
                known[path] = path.stat().st_mtime
            except Exception as err:  # one bad file must not stop the sweep of the others
                with contextlib.suppress(OSError):
                    path.with_name(path.name + ".recovering").unlink()
                if not isinstance(err, OSError):  # a disk full now may have room later
                    with contextlib.suppress(OSError):
                        known[path] = path.stat().st_mtime
                log.warning("cannot recover %s: %s", path, err)
                continue
            log.warning(
                "recovered %s: %d messages kept, torn tail dropped (original: %s.torn)",
                path, stats.messages, path.name,
            )  # fmt: skip
            done.append((path, stats))
    return done


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the truncated .mcap file")
    p.add_argument("--out", "-o", help="write the whole file here (default: rewrite in place)")
    p.add_argument("--force", action="store_true", help="rewrite even a file that is complete")


def run(args: argparse.Namespace) -> int:
    src = Path(args.file)
    if not src.is_file():
        raise RecordingError(f"no such file: {src}")
    kept = None
    if args.out:
        dst = Path(args.out)
        stats = recover(src, dst)
    elif is_complete(src) and not args.force:
        print(f"{src}: complete; nothing to recover")
        return 0
    else:
        stats, kept = recover_in_place(src)
        dst = src
    lost = stats.size - stats.good_bytes
    print(
        f"recovered {stats.messages} messages on {stats.channels} channels "
        f"({stats.metadata} metadata records) from {src}"
    )
    if stats.torn:
        why = stats.error or "no footer"
        print(f"torn tail: {lost} bytes after offset {stats.good_bytes} dropped ({why})")
    print(f"wrote {dst}" + (f"; original kept as {kept}" if kept else ""))
    return 0
