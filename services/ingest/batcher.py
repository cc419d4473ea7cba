"""Accumulation of accepted records into one batch per stream, and the drain/flush policy; pure.

Adaptive batching: the receive loop drains every datagram already waiting in the socket, then
publishes one batch per (unit, sensor, kind). At a low rate a drain holds one datagram and is
published at once; under load datagrams queue up while a drain is processed, so the next
drain (and its batches) is larger and the per-message cost is amortised. `DrainPolicy` bounds a
drain by time (`flush_ms`: the latency cap) and size, `Batcher` splits at `max_batch` samples.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.batches import BatchKind, concat
from services.ingest.protocol import KIND_BATCH, IngestError

StreamKey = tuple[str, int, str]  # (unit, sensor, kind R/Q/E)


@dataclass(frozen=True)
class DrainPolicy:
    """When to stop draining the socket and publish.

    `flush_ms`: longest time a drain may run (ms), i.e. the most a record waits for its batch
    besides parsing; `max_datagrams`: largest drain (datagrams), which bounds parsing time.
    """

    flush_ms: float = 5.0
    max_datagrams: int = 512

    def done(self, *, datagrams: int, elapsed_ns: int) -> bool:
        return datagrams >= self.max_datagrams or elapsed_ns >= self.flush_ms * 1e6


class Batcher:
    """Accepted samples per stream until `take()`; `max_batch` samples at most per batch."""

    def __init__(self, *, max_batch: int = 4096) -> None:
        if max_batch < 1:
            raise IngestError("max_batch must be >= 1")
        self.max_batch = max_batch
        self._parts: dict[StreamKey, list[np.ndarray]] = {}
        self._count = 0

    @property
    def pending(self) -> int:
        """Samples waiting."""
        return self._count

    def add(self, key: StreamKey, samples: np.ndarray) -> None:
        """Queue `samples` (N,) of the kind's batch dtype for stream `key`."""
        if len(samples):
            self._parts.setdefault(key, []).append(samples)
            self._count += len(samples)

    def add_all(self, batches: dict[StreamKey, np.ndarray]) -> None:
        for key, arr in batches.items():
            self.add(key, arr)

    def take(self) -> list[tuple[StreamKey, BatchKind, np.ndarray]]:
        """Everything queued: one (key, kind, samples) per stream, split at `max_batch`;
        samples stay in arrival order."""
        out: list[tuple[StreamKey, BatchKind, np.ndarray]] = []
        for key, parts in self._parts.items():
            kind = KIND_BATCH[key[2]]
            arr = parts[0] if len(parts) == 1 else concat(kind, parts)
            for start in range(0, len(arr), self.max_batch):
                out.append((key, kind, arr[start : start + self.max_batch]))
        self._parts.clear()
        self._count = 0
        return out
