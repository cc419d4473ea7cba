"""Ingest statistics, the `IngestHealth` report and rate-limited rejection logging; pure."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from schemas.messages import IngestHealth
from services.ingest.protocol import Parsed
from services.ingest.tracker import TrackerSet


@dataclass
class IngestStats:
    """Totals since start-up. `records` counts valid records (duplicates included)."""

    datagrams: int = 0
    records: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    oversize_datagrams: int = 0
    publish_errors: int = 0

    def add(self, parsed: Parsed, *, valid: int) -> None:
        """Count one drain; `valid` = records accepted by the parser (before duplicates go)."""
        self.datagrams += parsed.datagrams
        self.records += valid
        self.rejected.update(parsed.rejected)
        self.oversize_datagrams += parsed.oversize_datagrams

    def report(
        self,
        *,
        site: str,
        instance: str,
        t_ns: int,
        uptime_s: float,
        trackers: TrackerSet,
        rx_dropped: int = 0,
    ) -> IngestHealth:
        return IngestHealth(
            site=site,
            instance=instance,
            t_ns=t_ns,
            uptime_s=uptime_s,
            datagrams=self.datagrams,
            records=self.records,
            rejected=dict(sorted(self.rejected.items())),
            oversize_datagrams=self.oversize_datagrams,
            publish_errors=self.publish_errors,
            rx_dropped=rx_dropped,
            sensors=trackers.counters(),
            evicted=trackers.evicted,
        )


class RejectLog:
    """At most one log line per rejection reason per `period_s`.

    The first rejection of a reason is reported at once; later ones are summed and reported
    (with one example and its sender) once the period since that reason's last line is over.
    """

    def __init__(self, *, period_s: float = 10.0) -> None:
        self.period_s = period_s
        self._pending: Counter[str] = Counter()
        self._example: dict[str, tuple[str, str]] = {}  # reason -> (source, record)
        self._last: dict[str, float] = {}  # reason -> time of its last line, s

    def add(self, parsed: Parsed, *, sources: list[str]) -> None:
        """Note a drain's rejections; `sources[d]` names the sender of datagram d."""
        for reason, n in parsed.rejected.items():
            self._pending[reason] += n
            if reason not in self._example:
                d, text = parsed.examples[reason]
                self._example[reason] = (sources[d] if 0 <= d < len(sources) else "?", text)

    def lines(self, now_s: float) -> list[str]:
        """The log lines due at `now_s` (monotonic seconds)."""
        out = []
        for reason in sorted(self._pending):
            last = self._last.get(reason)
            if last is not None and now_s - last < self.period_s:
                continue
            n = self._pending.pop(reason)
            source, text = self._example.pop(reason)
            since = "" if last is None else f" in the last {now_s - last:.0f} s"
            out.append(f"rejected {n} record(s) [{reason}]{since}, e.g. from {source}: {text!r}")
            self._last[reason] = now_s
        return out


def socket_drops(inode: int, *, table: str = "/proc/net/udp") -> int:
    """The kernel's count of datagrams dropped on the UDP socket with this inode (its receive
    buffer was full), from `table` (Linux); -1 if the table does not list it."""
    try:
        with open(table, encoding="ascii") as f:
            next(f)  # header
            for line in f:
                cols = line.split()
                if len(cols) >= 13 and cols[9] == str(inode):
                    return int(cols[-1])
    except (OSError, ValueError, StopIteration):
        pass
    return -1
