"""Ingest statistics, the `IngestHealth` report and rate-limited rejection logging; pure."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from runtime.rejects import RejectLog as _RejectLog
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


class DrainRejectLog(_RejectLog):
    """`runtime.rejects.RejectLog` of a drain's rejected records, each example with its sender."""

    def __init__(self, *, period_s: float = 10.0) -> None:
        super().__init__(period_s=period_s, noun="record(s)")

    def add(self, parsed: Parsed, *, sources: list[str]) -> None:
        """Note a drain's rejections; `sources[d]` names the sender of datagram d."""
        for reason, n in parsed.rejected.items():
            d, text = parsed.examples[reason]
            source = sources[d] if 0 <= d < len(sources) else "?"
            self.note(reason, n, example=f"from {source}: {text!r}")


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
