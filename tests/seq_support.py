"""The sequence counters' reference model, for the tests of ingest's `SeqTracker` and of the
live service: what a stream given as unwrapped positions in wire order must be counted as."""

from __future__ import annotations


def reference_counts(wire: list[int]) -> dict[str, int]:
    """Counters of a stream given as unwrapped positions in wire order (no wrap, no window, no
    clocks, no reboot): a position seen before is a duplicate, one behind the newest is late."""
    seen: set[int] = set()
    newest, dup, late = None, 0, 0
    for k in wire:
        if k in seen:
            dup += 1
            continue
        late += newest is not None and k < newest
        seen.add(k)
        newest = k if newest is None else max(newest, k)
    lost = max(seen) - min(seen) + 1 - len(seen) if seen else 0
    return {"received": len(seen), "lost": lost, "duplicate": dup, "late": late}
