"""The one reader of recordings everyone uses (format: `recording.format`).

It scans the file linearly (the non-seeking path), so it also reads a file whose tail was torn
by a crash: everything up to the last whole chunk comes back and `torn` is set.
"""

from __future__ import annotations

import os
import struct
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from recording.format import (
    BATCH_ENCODING,
    JSON_ENCODING,
    META_SESSION,
    META_SESSION_END,
    batch_schema_name,
    json_schema_name,
)
from schemas import keys
from schemas.batches import JOINT, BatchKind, concat, decode
from schemas.errors import KinestreamError
from schemas.joints import split_joint_id
from schemas.messages import Calibration, Message, SessionSummary, from_bytes

_MAGIC = b"\x89MCAP0\r\n"


def is_complete(path: str | Path) -> bool:
    """A whole MCAP file ends with the magic after its footer; a torn one does not."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(_MAGIC):
                return False
            f.seek(-len(_MAGIC), os.SEEK_END)
            return f.read() == _MAGIC
    except OSError:
        return False


class RecordingError(KinestreamError):
    """A recording cannot be opened or read (not MCAP, unreadable); the message names the path."""


# --- reading ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Record:
    """One recorded message, undecoded."""

    topic: str
    encoding: str  # message encoding of the channel
    schema_name: str  # "" without a schema
    log_time: int  # ns
    publish_time: int  # ns
    data: bytes


@dataclass
class ScanResult:
    """What a linear scan of a file found besides the messages."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    torn: bool = False  # the file ended inside a record, or had no footer
    error: str = ""  # why reading stopped early
    good_bytes: int = 0  # offset just after the last whole record read


def scan(
    path: str | Path,
    *,
    on_record: Callable[[object], None] | None = None,
    result: ScanResult | None = None,
) -> Iterator[tuple[object | None, object, object]]:
    """Yield `(schema, channel, message)` (mcap record objects) in file order, tolerating a torn
    tail. `on_record` sees every other record (Schema, Channel, Metadata, ...) as it is read;
    `result` collects metadata and whether the file was torn."""
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.records import Channel, Footer, Metadata, Schema
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

    res = result if result is not None else ScanResult()
    schemas: dict[int, object] = {}
    channels: dict[int, object] = {}
    p = Path(path)
    try:
        f = open(p, "rb")  # noqa: SIM115 - closed below, the generator may stop early
    except OSError as err:
        raise RecordingError(f"cannot open recording {p}: {err}") from None
    footer = False
    try:
        head = f.read(8)
        if head != _MAGIC[: len(head)]:
            raise RecordingError(f"{p} is not an MCAP file (starts with {head!r})")
        if len(head) < 8:  # created, then the writer died before its first flush
            res.torn, res.error = True, "empty file"
            return
        f.seek(0)
        records = StreamReader(f).records
        while True:
            res.good_bytes = f.tell()
            try:
                rec = next(records)
            except StopIteration:
                break
            except (McapError, struct.error, ValueError, EOFError, OSError) as err:
                if isinstance(err, InvalidMagic):
                    raise RecordingError(f"{p} is not an MCAP file: {err}") from None
                res.torn = True
                res.error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
                break
            except Exception as err:  # zstd/lz4 errors on a torn chunk
                res.torn = True
                res.error = f"{type(err).__name__}: {err}"
                break
            if isinstance(rec, McapMessage):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                yield schemas.get(ch.schema_id), ch, rec
                continue
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Metadata):
                res.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                footer = True
            if on_record is not None:
                on_record(rec)
        if not footer:
            res.torn = True
    finally:
        f.close()


M = TypeVar("M", bound=Message)


def _leaf_matches(topic: str, leaf: str | None) -> bool:
    """`leaf` is a key chunk: the parsed leaf (`imu`, `joint`, `calibration`), the name after it
    (`right_elbow`, `right_forearm`) or a health key's service (`fusion`)."""
    if leaf is None:
        return True
    try:
        parts = keys.parse(topic)
    except ValueError:
        return False
    return leaf in (parts.get("leaf"), parts.get("name"), parts.get("service"))


class RecordedSession:
    """Read access to one recorded bed session (a whole or a torn MCAP file)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        res = ScanResult()
        # One pass for metadata (they may follow the data: session_end) and the torn flag.
        for _ in scan(self.path, result=res):
            pass
        self.metadata: dict[str, dict[str, str]] = res.metadata
        end = self.metadata.get(META_SESSION_END, {})
        if META_SESSION in self.metadata and "sample_rates" in end:
            self.metadata[META_SESSION].setdefault("sample_rates", end["sample_rates"])
        self.torn: bool = res.torn
        self.error: str = res.error
        # topic -> messages skipped because they did not parse as their channel's schema (a
        # file written before the recorder refused such payloads may hold junk from the bus).
        self.skipped: Counter[str] = Counter()

    # generic access
    def records(self, *, topic: Callable[[str], bool] | None = None) -> Iterator[Record]:
        """Every message in file order (per topic: the order received), undecoded."""
        for schema, ch, msg in scan(self.path):
            if topic is not None and not topic(ch.topic):
                continue
            yield Record(
                topic=ch.topic,
                encoding=ch.message_encoding,
                schema_name=schema.name if schema is not None else "",
                log_time=msg.log_time,
                publish_time=msg.publish_time,
                data=msg.data,
            )

    def topics(self) -> dict[str, str]:
        """topic -> schema name of every channel that has at least one message."""
        out: dict[str, str] = {}
        for schema, ch, _ in scan(self.path):
            out.setdefault(ch.topic, schema.name if schema is not None else "")
        return out

    # batches
    def batches(
        self, kind: BatchKind, *, leaf: str | None = None
    ) -> Iterator[tuple[str, np.ndarray]]:
        """(topic, structured array of `kind.dtype`) per recorded batch, in file order."""
        want = batch_schema_name(kind)
        for schema, ch, msg in scan(self.path):
            if ch.message_encoding != BATCH_ENCODING or schema is None or schema.name != want:
                continue
            if not _leaf_matches(ch.topic, leaf):
                continue
            try:
                _, arr = decode(msg.data, expect=kind)
            except KinestreamError:
                self.skipped[ch.topic] += 1
                continue
            yield ch.topic, arr

    def batch_arrays(self, kind: BatchKind, *, leaf: str | None = None) -> dict[str, np.ndarray]:
        """topic -> all samples of that topic concatenated (received order)."""
        parts: dict[str, list[np.ndarray]] = {}
        for topic, arr in self.batches(kind, leaf=leaf):
            parts.setdefault(topic, []).append(arr)
        return {t: concat(kind, p) for t, p in parts.items()}

    def joint_angles(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Common time axis `t_ns` (N,) int64 (sorted union of every joint sample time) and
        column (`right_elbow_flexion_deg`) -> (N,) degrees, NaN where that joint has no sample."""
        per_joint = self.batch_arrays(JOINT)
        cols: list[tuple[str, int, np.ndarray]] = []  # column, index, joint samples
        times = []
        for topic, arr in sorted(per_joint.items()):
            jid = topic.rsplit("/", 1)[-1]
            try:
                side, joint = split_joint_id(jid)
            except ValueError:
                continue
            times.append(arr["t_ns"])
            for i, col in enumerate(joint.columns(side)):
                cols.append((col, i, arr))
        t = np.unique(np.concatenate(times)) if times else np.zeros(0, np.int64)
        out: dict[str, np.ndarray] = {}
        for col, i, arr in cols:
            v = np.full(len(t), np.nan)
            idx = np.searchsorted(t, arr["t_ns"])
            v[idx] = np.degrees(arr["angles"][:, i])
            out[col] = v
        return t.astype(np.int64), out

    # JSON messages
    def messages(self, model: type[M], *, leaf: str) -> list[M]:
        """Every recorded `model` message on topics matching `leaf`, in file order; one that
        does not parse as a `model` is skipped and counted (`skipped`)."""
        want = json_schema_name(model)
        out: list[M] = []
        for schema, ch, msg in scan(self.path):
            if ch.message_encoding != JSON_ENCODING or not _leaf_matches(ch.topic, leaf):
                continue
            if schema is None or schema.name != want:
                continue  # recorded without a schema: it did not validate as a `model`
            try:
                out.append(from_bytes(model, msg.data))
            except KinestreamError:
                self.skipped[ch.topic] += 1
        return out

    def summary(self) -> SessionSummary | None:
        """The session summary that closed the session (the last one), or None."""
        found = self.messages(SessionSummary, leaf="summary")
        return found[-1] if found else None

    def calibrations(self) -> list[Calibration]:
        return self.messages(Calibration, leaf="calibration")

    # metadata helpers
    def session_info(self) -> dict[str, str]:
        return dict(self.metadata.get(META_SESSION, {}))

    def start_ns(self) -> int | None:
        v = self.metadata.get(META_SESSION, {}).get("start_ns")
        return int(v) if v else None


def open_recording(path: str | Path) -> RecordedSession:
    """Open a recorded bed session; raises RecordingError naming the path if it is unreadable."""
    return RecordedSession(path)


__all__ = [
    "Record",
    "RecordedSession",
    "RecordingError",
    "ScanResult",
    "is_complete",
    "open_recording",
    "scan",
]
