"""One MCAP file of one bed session: channels, messages, metadata, time-based chunk flushing.

Crash safety: the mcap writer keeps the open chunk in memory, so `maybe_flush` closes it (and
hands the bytes to the OS) at least every `chunk_period_s`; after `kill -9` only that much is
lost, and `kinestream recover` rebuilds the missing summary. No fsync by default: the OS keeps
written pages across a process crash; `fsync=True` also survives a power cut, at a cost.

Every OSError (unwritable directory, full disk, too many open files) becomes a
`SessionWriteError` naming the file; the writer is then `failed` and ignores further writes, so
one bed's failure never stops others. `abandon()` then cuts the file back to `good_bytes` (the
end of its last successful flush: whole chunks and their indexes only) and closes it without
writing more, so it stays readable (`recording.reader`) and the recovery sweep completes it; the
recorder writes what came after into the session's next part (`recording.format.part_id`).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from itertools import chain
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from recording.format import (
    BATCH_ENCODING,
    BATCH_SCHEMA_ENCODING,
    JSON_ENCODING,
    JSON_SCHEMA_ENCODING,
    batch_schema_data,
    batch_schema_name,
)
from schemas.batches import BatchKind
from schemas.errors import KinestreamError
from services.recorder import viewer_channels as vc

COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_MESSAGE_OPCODE = 0x05
_MESSAGE_HEADER = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
# A whole Message record's head: opcode, record length, then the fields above.
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")
_RECORD_HEAD = _MESSAGE_RECORD.size  # 31 bytes


_FILE_DESCRIPTOR_SETS: dict[str, bytes] = {}  # protobuf message name -> its schema data


def _as_packed(payloads) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(payloads, tuple) and np.ndim(payloads[0]) == 2:  # (rows, keep)
        rows, keep = payloads
        return np.asarray(rows, dtype=np.uint8)[keep], keep.sum(axis=1)
    if isinstance(payloads, tuple):
        flat, sizes = payloads
        return np.asarray(flat, dtype=np.uint8), np.asarray(sizes, dtype=np.int64)
    sizes = np.fromiter((len(p) for p in payloads), dtype=np.int64, count=len(payloads))
    return np.frombuffer(b"".join(payloads), dtype=np.uint8), sizes


def _as_list(payloads) -> list[bytes]:
    if isinstance(payloads, np.ndarray):
        return [r.tobytes() for r in payloads]
    if isinstance(payloads, tuple):
        return vc.split_packed(*_as_packed(payloads))
    return list(payloads)


class _ArrayIndex(MessageIndex):
    """A MessageIndex whose entries come in numpy blocks and are written in one go (mcap's
    own writes two struct.pack calls per entry, ~1 µs per message)."""

    def __init__(self, channel_id: int, records: list) -> None:
        super().__init__(channel_id=channel_id, records=records)
        self.blocks: list[np.ndarray] = []

    def add(self, log_times: np.ndarray, offsets: np.ndarray, base: int = 0) -> None:
        """Entries (log time, `base` + offset) of N messages."""
        pairs = np.empty((len(log_times), 2), dtype="<u8")
        pairs[:, 0] = log_times
        pairs[:, 1] = offsets
        if base:
            pairs[:, 1] += np.uint64(base)
        self.blocks.append(pairs)

    def write(self, stream) -> None:
        if not self.blocks:  # entries appended the ordinary way only (a lossless channel's few)
            recs, n = self.records, 16 * len(self.records)
            stream.write(struct.pack(f"<BQHI{n // 8}Q", Opcode.MESSAGE_INDEX, 6 + n,
                                     self.channel_id, n, *chain.from_iterable(recs)))  # fmt: skip
            return
        parts = list(self.blocks)
        if self.records:  # entries appended the ordinary way
            parts.append(np.asarray(self.records, dtype="<u8").reshape(-1, 2))
        pairs = np.concatenate(parts).tobytes() if parts else b""
        stream.write(
            struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(pairs), self.channel_id, len(pairs))
        )
        stream.write(pairs)


_ZSTD = threading.local()  # level -> this thread's zstd context (reused; never shared)


def _zstd(level: int) -> zstandard.ZstdCompressor:
    ctx = getattr(_ZSTD, "by_level", None)
    if ctx is None:
        ctx = _ZSTD.by_level = {}
    c = ctx.get(level)
    if c is None:
        c = ctx[level] = zstandard.ZstdCompressor(level=level)
    return c


class _ZstdWriter(Writer):
    """mcap's Writer with its zstd chunks compressed at `zstd_level` by a context reused across
    chunks (mcap's makes a level-3 context per chunk: at the recorder's chunk mix, level 1 costs
    ~0.6x the CPU for files ~1 % larger). The same Chunk, ChunkIndex and MessageIndex records
    as mcap's `__finalize_chunk`, which this overrides (mcap calls it by its mangled name)."""

    def __init__(self, stream: BinaryIO, *, zstd_level: int, **kwargs) -> None:
        super().__init__(stream, **kwargs)
        self._zstd_level = zstd_level

    def _Writer__finalize_chunk(self) -> None:
        cb = self._Writer__chunk_builder
        if not cb or cb.num_messages == 0:
            return
        self._Writer__statistics.chunk_count += 1
        data = cb.end()
        packed = _zstd(self._zstd_level).compress(data)
        chunk = Chunk(
            compression="zstd",
            data=packed,
            message_start_time=cb.message_start_time,
            message_end_time=cb.message_end_time,
            uncompressed_crc=zlib.crc32(data) if self._Writer__enable_crcs else 0,
            uncompressed_size=len(data),
        )
        rb, stream = self._Writer__record_builder, self._Writer__stream
        self._Writer__flush()
        start = stream.tell()
        chunk.write(rb)
        index = ChunkIndex(
            message_start_time=chunk.message_start_time,
            message_end_time=chunk.message_end_time,
            chunk_start_offset=start,
            chunk_length=rb.count,
            message_index_offsets={},
            message_index_length=0,
            compression=chunk.compression,
            compressed_size=len(packed),
            uncompressed_size=chunk.uncompressed_size,
        )
        self._Writer__flush()
        index_start = stream.tell()
        if self._Writer__index_types & IndexType.MESSAGE:
            for cid, idx in cb.message_indices.items():
                index.message_index_offsets[cid] = index_start + rb.count
                idx.write(rb)
        index.message_index_length = rb.count
        self._Writer__flush()
        self._Writer__chunk_indices.append(index)
        cb.reset()


# mcap's internals `_ZstdWriter` relies on (else: mcap's own Writer, level 3).
_OWN_CHUNKS = all(
    hasattr(Writer, f"_Writer__{m}") for m in ("finalize_chunk", "flush", "maybe_finalize_chunk")
)


class SessionWriteError(KinestreamError):
    """A session file cannot be created or written; the message names the path."""


def _why(err: OSError) -> str:
    return err.strerror or str(err)


class SessionWriter:
    """Writes one `.mcap` file; not thread-safe (the recorder's one loop owns it)."""

    def __init__(
        self,
        path: str | Path,
        *,
        compression: str = "zstd",
        chunk_period_s: float = 0.5,
        chunk_size: int = 8 * 1024 * 1024,
        zstd_level: int = 1,
        fsync: bool = False,
        clock: Callable[[], float] = time.monotonic,
        opener: Callable[[Path], BinaryIO] | None = None,
    ) -> None:
        """path: the file to create (parents made); compression: zstd, lz4 or none;
        chunk_period_s: close the open chunk at least this often (s); chunk_size: also close it
        beyond this many uncompressed bytes; zstd_level: zstd's level (1: fast, 3: mcap's
        default, up to 22: smallest); opener: opens the file instead of open(path, "xb")."""
        self.path = Path(path)
        self.failed = False
        self.error = ""
        self.closed = False
        self.good_bytes = 0  # file offset at the end of the last successful flush
        self._fsync = fsync
        self._clock = clock
        self._period = chunk_period_s
        self._last_flush = clock()
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[str, int] = {}
        self.messages: dict[str, int] = {}  # topic -> messages written
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            self.failed = True
            raise SessionWriteError(
                f"cannot create session directory {self.path.parent}: {_why(err)}"
            ) from None
        try:
            if opener is not None:  # tests: e.g. /dev/full for a full disk
                self._file = opener(self.path)
            else:
                self._file = open(self.path, "xb", buffering=1 << 20)  # noqa: SIM115
                # Marks the file live: the recovery sweep (recover.sweep) leaves it alone. The
                # kernel drops the lock when the process dies, even by kill -9.
                with contextlib.suppress(OSError):  # a filesystem without locks: no sweep
                    fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            self.failed = True
            raise SessionWriteError(
                f"cannot create session file {self.path}: {_why(err)}"
            ) from None
        if compression == "zstd" and _OWN_CHUNKS:
            self._mcap: Writer = _ZstdWriter(
                self._file, zstd_level=zstd_level, chunk_size=chunk_size,
                compression=CompressionType.ZSTD,
            )  # fmt: skip
        else:
            self._mcap = Writer(
                self._file, chunk_size=chunk_size, compression=COMPRESSION[compression]
            )
        # The magic and header reach the file at once: even a file killed before its first
        # chunk is recognisably MCAP.
        try:
            self._guard(lambda: self._mcap.start(profile="", library="kinestream-recorder"))
            self._guard(self._file.flush)
            self.good_bytes = int(self._guard(self._file.tell))
        except SessionWriteError:
            self._discard()
            with contextlib.suppress(OSError):  # at most a header: no session's name taken
                self.path.unlink()
            raise
        # Bulk appends go straight into the mcap writer's open chunk (3-5x cheaper than one
        # add_message per sample); they fall back to add_message if its internals change.
        self._chunk = getattr(self._mcap, "_Writer__chunk_builder", None)
        self._stats = getattr(self._mcap, "_Writer__statistics", None)
        self._maybe_finalize = getattr(self._mcap, "_Writer__maybe_finalize_chunk", None)
        self._bulk = all(
            x is not None for x in (self._chunk, self._stats, self._maybe_finalize)
        ) and hasattr(self._chunk, "record_writer")

    # --- errors --------------------------------------------------------------------------------
    def _guard(self, fn: Callable[[], object]) -> object:
        if self.failed:
            return None
        try:
            return fn()
        except OSError as err:
            self.failed = True
            self.error = f"cannot write session file {self.path}: {_why(err)}"
            raise SessionWriteError(self.error) from None

    # --- channels ------------------------------------------------------------------------------
    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get((name, encoding))
        if sid is None:
            sid = self._schemas[(name, encoding)] = int(
                self._guard(lambda: self._mcap.register_schema(name, encoding, data))
            )
        return sid

    def _channel(self, topic: str, encoding: str, schema_id: int) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channels[topic] = int(
                self._guard(lambda: self._mcap.register_channel(topic, encoding, schema_id))
            )
            self.messages[topic] = 0
        return cid

    def channel_id(self, topic: str) -> int | None:
        return self._channels.get(topic)

    def batch_channel(self, topic: str, kind: BatchKind) -> int:
        sid = self._schema(batch_schema_name(kind), BATCH_SCHEMA_ENCODING, batch_schema_data(kind))
        return self._channel(topic, BATCH_ENCODING, sid)

    def json_channel(self, topic: str, schema_name: str | None, schema: dict | bytes | None) -> int:
        """JSON channel; without a schema (an unknown or invalid message) schema id 0. schema:
        the JSON Schema, or its `json.dumps` already encoded."""
        sid = 0
        if schema_name is not None and schema is not None:
            data = schema if isinstance(schema, bytes) else json.dumps(schema).encode()
            sid = self._schema(schema_name, JSON_SCHEMA_ENCODING, data)
        return self._channel(topic, JSON_ENCODING, sid)

    def ros2_channel(self, topic: str, type_name: str) -> int:
        sid = self._schema(type_name, "ros2msg", vc.ROS2_MSGDEFS[type_name].encode())
        return self._channel(topic, "cdr", sid)

    def protobuf_channel(self, topic: str, message_class: type) -> int:
        from mcap_protobuf.schema import build_file_descriptor_set

        name = message_class.DESCRIPTOR.full_name
        sid = self._schemas.get((name, "protobuf"))
        if sid is None:
            fds = _FILE_DESCRIPTOR_SETS.get(name)
            if fds is None:  # the same for every session's file: built once
                fds = build_file_descriptor_set(message_class).SerializeToString()
                _FILE_DESCRIPTOR_SETS[name] = fds
            sid = self._schema(name, "protobuf", fds)
        return self._channel(topic, "protobuf", sid)

    # --- messages ------------------------------------------------------------------------------
    def write(self, topic: str, channel_id: int, *, log_time: int, publish_time: int, data: bytes):
        """One message (log/publish time in ns)."""
        if self.failed:
            return
        self._guard(lambda: self._mcap.add_message(channel_id, log_time, data, publish_time))
        self.messages[topic] += 1

    def write_records(self, messages: Sequence[tuple[str, int, int, int, bytes]]) -> None:
        """Messages of any channels, in order: (topic, channel id, log time, publish time,
        data) each, times in ns. The same records as `write` one by one, appended in one go."""
        if self.failed or not messages:
            return
        if not self._bulk:
            for topic, cid, lt, pt, data in messages:
                self.write(topic, cid, log_time=lt, publish_time=pt, data=data)
            return
        cb, st = self._chunk, self._stats
        pack, head = _MESSAGE_RECORD.pack, _MESSAGE_RECORD.size
        parts: list[bytes] = []
        indices = cb.message_indices
        counts = st.channel_message_counts
        pos = cb.record_writer.count
        t_min = t_max = messages[0][2]
        for topic, cid, lt, pt, data in messages:
            parts.append(pack(_MESSAGE_OPCODE, _MESSAGE_HEADER + len(data), cid, 0, lt, pt))
            parts.append(data)
            idx = indices.get(cid)
            if idx is None:  # written at the chunk's end in one go (the same bytes)
                idx = indices[cid] = _ArrayIndex(channel_id=cid, records=[])
            idx.records.append((lt, pos))
            pos += head + len(data)
            counts[cid] += 1
            self.messages[topic] += 1
            t_min, t_max = min(t_min, lt), max(t_max, lt)
        n = len(messages)
        if cb.num_messages == 0:
            cb.message_start_time = t_min
        else:
            cb.message_start_time = min(cb.message_start_time, t_min)
        cb.message_end_time = max(cb.message_end_time, t_max)
        cb.num_messages += n
        cb.record_writer.write(b"".join(parts))
        if st.message_count == 0:
            st.message_start_time = t_min
        else:
            st.message_start_time = min(st.message_start_time, t_min)
        st.message_end_time = max(st.message_end_time, t_max)
        st.message_count += n
        self._guard(self._maybe_finalize)

    def write_many(
        self,
        topic: str,
        channel_id: int,
        *,
        log_times: np.ndarray,
        publish_times: np.ndarray | int,
        payloads: np.ndarray | tuple[np.ndarray, np.ndarray] | Sequence[bytes],
    ) -> None:
        """N messages of one channel, in order. log_times: (N,) ns; publish_times: (N,) or one
        ns value; payloads: (N, L) uint8 (fixed size), (concatenated uint8, (N,) sizes),
        ((N, L) uint8, (N, L) bool: each message the bytes of its row that are True), or N
        byte strings."""
        n = len(log_times)
        if self.failed or n == 0:
            return
        lt = np.asarray(log_times, dtype=np.uint64)
        if np.ndim(publish_times):
            pt = np.asarray(publish_times, dtype=np.uint64)
        else:
            pt = np.full(n, publish_times, dtype=np.uint64)
        if not self._bulk:
            for t, p, d in zip(lt.tolist(), pt.tolist(), _as_list(payloads), strict=True):
                self.write(topic, channel_id, log_time=t, publish_time=p, data=d)
            return
        if isinstance(payloads, np.ndarray) or (
            isinstance(payloads, tuple) and np.ndim(payloads[0]) == 2  # (rows, keep)
        ):
            blob, rel = self._block(channel_id, lt, pt, payloads)
        else:
            blob, rel = self._packed_records(channel_id, lt, pt, *_as_packed(payloads))
        self._append_records(channel_id, lt, rel, blob)
        self.messages[topic] += n

    def write_channels(
        self,
        messages: Sequence[tuple[str, int, np.ndarray, np.ndarray, np.ndarray | tuple]],
    ) -> None:
        """Messages of several channels, in order, appended in one go: (topic, channel id, log
        times (N,) ns, publish times (N,) ns, payloads (N, L) uint8 or ((N, L) uint8, (N, L)
        bool) as `write_many` takes them) each; the same records as one `write_many` each."""
        if self.failed or not messages:
            return
        if not self._bulk:
            for topic, cid, lt, pt, payloads in messages:
                self.write_many(topic, cid, log_times=lt, publish_times=pt, payloads=payloads)
            return
        # Each channel's records built as one 2-D block, the blocks joined.
        blobs, per, lts = [], [], []
        at = 0
        for topic, cid, lt, pt, p in messages:
            lt = np.asarray(lt, dtype=np.uint64)
            pt = np.asarray(pt, dtype=np.uint64)
            blob, rel = self._block(cid, lt, pt, p)
            per.append((cid, lt, rel + at))
            blobs.append(blob)
            lts.append(lt)
            at += len(blob)
            self.messages[topic] += len(lt)
        self._append(np.concatenate(lts), b"".join(blobs), per)

    def _block(self, channel_id, lt, pt, payloads) -> tuple[bytes, np.ndarray]:
        """The Message records of payloads (N, L) uint8 (one size) or ((N, L) uint8, (N, L)
        bool) (a row mask: each row's kept bytes) as one blob built as one 2-D block (no
        per-byte index arrays), and each record's offset in it (N,)."""
        if isinstance(payloads, np.ndarray):
            full = self._records(channel_id, lt, pt, payloads, payloads.shape[1])
            return full.tobytes(), np.arange(len(lt), dtype=np.int64) * full.shape[1]
        rows, keep = payloads
        sizes = keep.sum(axis=1)
        full = self._records(channel_id, lt, pt, rows, sizes)
        mask = np.empty(full.shape, dtype=bool)
        mask[:, :_RECORD_HEAD] = True
        mask[:, _RECORD_HEAD:] = keep
        total = _RECORD_HEAD + sizes
        # row by row: each record's head and kept bytes
        return full[mask].tobytes(), np.concatenate(([0], np.cumsum(total)[:-1]))

    def _packed_records(self, channel_id, lt, pt, flat: np.ndarray, sizes: np.ndarray):
        """The Message records of messages given as their concatenated bytes `flat` and (N,)
        `sizes`, as one blob, and each record's offset in it (N,)."""
        head = self._records(channel_id, lt, pt, None, sizes)
        hs = _RECORD_HEAD
        total = hs + sizes
        rel = np.concatenate(([0], np.cumsum(total)[:-1]))
        out = np.empty(int(total.sum()), dtype=np.uint8)
        out[rel[:, None] + np.arange(hs)] = head
        src = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        out[np.repeat(rel + hs - src, sizes) + np.arange(len(flat))] = flat
        return out.tobytes(), rel

    @staticmethod
    def _records(channel_id, lt: np.ndarray, pt: np.ndarray, data, sizes) -> np.ndarray:
        """(N, 31 + L) uint8: each row a Message record's head (opcode, length from `sizes`
        (N,) or one size, channel (one or (N,)), sequence 0, log and publish time) then `data`
        (N, L) (None: the heads alone)."""
        n = len(lt)
        width = _RECORD_HEAD + (0 if data is None else data.shape[1])
        full = np.empty((n, width), dtype=np.uint8)
        full[:, 0] = _MESSAGE_OPCODE
        full[:, 1:9] = (
            (np.asarray(sizes, dtype="<u8") + _MESSAGE_HEADER).reshape(-1, 1).view(np.uint8)
        )
        full[:, 9:11] = np.asarray(channel_id, dtype="<u2").reshape(-1, 1).view(np.uint8)
        full[:, 11:15] = 0
        full[:, 15:23] = lt.astype("<u8").reshape(n, 1).view(np.uint8)
        full[:, 23:31] = pt.astype("<u8").reshape(n, 1).view(np.uint8)
        if data is not None:
            full[:, _RECORD_HEAD:] = data
        return full

    def _append_records(self, channel_id: int, lt: np.ndarray, rel: np.ndarray, blob: bytes):
        """Add ready-made Message records of one channel to the open chunk (see `_append`)."""
        self._append(lt, blob, [(channel_id, lt, rel)])

    def _append(
        self, lt: np.ndarray, blob: bytes, channels: list[tuple[int, np.ndarray, np.ndarray]]
    ):
        """Add ready-made Message records (log times `lt`, all of them) to the open chunk, with
        their index and statistics (what mcap's ChunkBuilder.add_message and Writer.add_message
        do per message): `channels` (channel id, its log times, their records' offsets in
        `blob`), in the blob's order."""
        cb, st = self._chunk, self._stats
        t_min, t_max = int(lt.min()), int(lt.max())
        base = cb.record_writer.count
        if cb.num_messages == 0:
            cb.message_start_time = t_min
        else:
            cb.message_start_time = min(cb.message_start_time, t_min)
        cb.message_end_time = max(cb.message_end_time, t_max)
        for channel_id, t, rel in channels:
            idx = cb.message_indices.get(channel_id)
            if idx is None:
                idx = cb.message_indices[channel_id] = _ArrayIndex(
                    channel_id=channel_id, records=[]
                )
            if isinstance(idx, _ArrayIndex):
                idx.add(t, rel, base)
            else:
                idx.records.extend(zip(t.tolist(), (rel + base).tolist(), strict=True))
            st.channel_message_counts[channel_id] += len(t)
        cb.num_messages += len(lt)
        cb.record_writer.write(blob)
        if st.message_count == 0:
            st.message_start_time = t_min
        else:
            st.message_start_time = min(st.message_start_time, t_min)
        st.message_end_time = max(st.message_end_time, t_max)
        st.message_count += len(lt)
        self._guard(self._maybe_finalize)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._guard(lambda: self._mcap.add_metadata(name, data))

    # --- flushing and closing ------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (and the disk with fsync)."""

        def _do() -> None:
            self._mcap.flush()
            if self._fsync:
                os.fsync(self._file.fileno())

        self._guard(_do)
        self.good_bytes = int(self._guard(self._file.tell))
        self._last_flush = self._clock()

    @property
    def due(self) -> bool:
        """The open chunk is older than `chunk_period_s` (`maybe_flush` would close it)."""
        return not (self.failed or self.closed) and self._clock() - self._last_flush >= self._period

    def maybe_flush(self) -> bool:
        """Flush if the open chunk is older than `chunk_period_s`; True if it flushed."""
        if self.failed or self.closed or self._clock() - self._last_flush < self._period:
            return False
        self.flush()
        return True

    def close(self) -> None:
        """Write the summary and footer and close the file (once). Raises SessionWriteError,
        the file then cut back as by `abandon`. A failed writer is abandoned."""
        if self.closed:
            return
        if not self.failed:
            try:
                self._guard(self._mcap.finish)
                if self._fsync:
                    self._guard(lambda: os.fsync(self._file.fileno()))
            except SessionWriteError:
                self.abandon()
                raise
        if self.failed:
            self.abandon()
            return
        self._close_file()

    def abandon(self) -> None:
        """After a write error: cut the file back to `good_bytes` (what is past it is a torn
        chunk at best) and close it without writing its buffers. The file keeps everything
        flushed before the error, readable; it has no footer until recovered (the sweep)."""
        if self.closed:
            return
        raw = getattr(self._file, "raw", self._file)
        with contextlib.suppress(OSError, ValueError, AttributeError):
            raw.truncate(self.good_bytes)
        self._discard()

    def _discard(self) -> None:
        """Close the file, dropping what its buffer holds (unwritable, or past the cut)."""
        self.closed = True
        raw = getattr(self._file, "raw", None)
        # Closing the raw file first makes the buffered one's close a no-op (no flush).
        with contextlib.suppress(OSError, ValueError):
            if raw is not None:
                raw.close()
        with contextlib.suppress(OSError, ValueError):
            self._file.close()

    def _close_file(self) -> None:
        self.closed = True
        try:
            self._file.close()  # writes what the buffer holds: the summary and footer
        except OSError as err:
            self.failed = True
            self.error = f"cannot write session file {self.path}: {_why(err)}"
            with contextlib.suppress(OSError):  # a torn footer: back to the last whole chunk
                os.truncate(self.path, self.good_bytes)
            self._discard()
            raise SessionWriteError(self.error) from None
