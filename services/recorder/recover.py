"""`kinestream recover FILE [--out FILE]`: make a truncated MCAP file whole again.

A recorder killed with `kill -9` (or a power cut) leaves a file without summary and footer,
possibly ending inside a chunk. This reads it linearly (the non-seeking reader), keeps every
whole chunk, drops the torn tail and writes a complete file with summary and indexes.
Without --out the file is rewritten in place and the damaged original kept as FILE.torn.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Attachment, Channel, Metadata, Schema
from mcap.writer import CompressionType, Writer

from schemas.recording import RecordingError, ScanResult, scan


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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the truncated .mcap file")
    p.add_argument("--out", "-o", help="write the whole file here (default: rewrite in place)")
    p.add_argument("--force", action="store_true", help="rewrite even a file that is complete")


def run(args: argparse.Namespace) -> int:
    src = Path(args.file)
    if not src.is_file():
        raise RecordingError(f"no such file: {src}")
    dst = Path(args.out) if args.out else src.with_name(src.name + ".recovering")
    stats = recover(src, dst)
    if not stats.torn and not args.force and not args.out:
        dst.unlink()
        print(f"{src}: complete ({stats.messages} messages); nothing to recover")
        return 0
    if not args.out:
        backup = src.with_name(src.name + ".torn")
        os.replace(src, backup)
        os.replace(dst, src)
        dst, kept = src, backup
    else:
        kept = None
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
