"""The drain policy and one bundle per drain; pure.

Adaptive batching: the receive loop takes the datagrams already waiting in the socket, and
after the first one keeps receiving for a window (at a low rate a drain then holds several
datagrams instead of one, and the per-drain cost of parsing, accounting and publishing is
shared), then publishes every stream of the drain in one bundle. The window grows with the
sensors the site streams (`batch_per_sensor_ms` each, at least `batch_ms`): every consumer pays
per stream of a bundle, so a big clinic's bundles carry a few samples per stream, while a small
one keeps the short window and its latency. Under load datagrams queue up while a drain is
processed, so the next drain is larger still. `DrainPolicy` bounds a drain by time (`flush_ms`:
the latency cap) and size; `bundle` splits a stream at `max_batch` samples.
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.bundles import BundleWriter
from services.ingest.protocol import KIND_BATCH, IngestError, Parsed


@dataclass(frozen=True)
class DrainPolicy:
    """When to stop draining the socket and publish.

    `flush_ms`: longest time a drain may run (ms), i.e. the most a record waits for its bundle
    besides parsing; `batch_ms`: how long after its first datagram a drain waits for more when
    the socket is empty (0: publish what is there at once), at least; `batch_per_sensor_ms`:
    the window per sensor streaming (ms), so that it scales with the site; `max_datagrams`:
    largest drain (datagrams), which bounds parsing time.
    """

    flush_ms: float = 25.0
    batch_ms: float = 2.0
    batch_per_sensor_ms: float = 0.04
    max_datagrams: int = 2048

    def __post_init__(self) -> None:
        if (
            self.max_datagrams < 1
            or self.flush_ms <= 0
            or self.batch_ms < 0
            or self.batch_per_sensor_ms < 0
        ):
            raise IngestError(
                "max_datagrams >= 1, flush_ms > 0, batch_ms >= 0, batch_per_sensor_ms >= 0 please"
            )

    def done(self, *, datagrams: int, elapsed_ns: int) -> bool:
        """The drain is full or has run `flush_ms`."""
        return datagrams >= self.max_datagrams or elapsed_ns >= self.flush_ms * 1e6

    def window_ns(self, *, sensors: int = 0) -> int:
        """How long after its first datagram a drain collects, for `sensors` streaming."""
        window_ms = max(self.batch_ms, self.batch_per_sensor_ms * sensors) if self.batch_ms else 0
        return int(min(window_ms, self.flush_ms) * 1e6)

    def wait_ns(self, *, elapsed_ns: int, sensors: int = 0) -> int:
        """How long to wait for another datagram when the socket is empty (<= 0: stop)."""
        return self.window_ns(sensors=sensors) - elapsed_ns


def bundle(parsed: Parsed, *, max_batch: int = 4096) -> BundleWriter:
    """Every accepted sample of a drain, one stream per (unit, sensor, kind), a stream with
    more than `max_batch` samples split into several; samples stay in arrival order."""
    if max_batch < 1:
        raise IngestError("max_batch must be >= 1")
    out = BundleWriter()
    add = out.add_records
    for unit, sensor, kind, records, n in parsed.stream_records():
        k = KIND_BATCH[kind]
        name = str(sensor)
        if n <= max_batch:
            add(k, unit, name, records, n)
            continue
        size = k.dtype.itemsize
        for start in range(0, n, max_batch):
            m = min(max_batch, n - start)
            add(k, unit, name, records[start * size : (start + m) * size], m)
    return out
