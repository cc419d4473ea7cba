"""Duplicates across epochs (issue 11, found by the wire fuzzer, benchmarks/fuzz.py): a spoofed
valid record for a real unit starts a new epoch (a reboot or a resync: ingest cannot tell it
from the unit's own); replays of the unit's earlier records, same seq and same t_us, are still
duplicates — counted, not published — instead of being published a second time."""

from __future__ import annotations

import numpy as np
import pytest

from services.ingest.protocol import parse_datagrams
from services.ingest.tracker import SeqTracker, TrackerSet

PERIOD_US = 8_333
SEQ0, T0 = 1_000_000_000, 1_000_000_000_000


def real(k: int) -> tuple[int, int]:
    return SEQ0 + k, T0 + k * PERIOD_US


# Spoofs seen live: t_us far ahead (resync or loss), t_us back to 0 (reboot), seq at the wrap.
SPOOFS = [(2**31, 2**53), (0, 0), (2**32 - 1, 2**53), (SEQ0 + 5, 1)]


@pytest.mark.parametrize("window", [1024, 1000])  # slots as the ring's, and not
@pytest.mark.parametrize("spoof", SPOOFS)
def test_a_replay_after_a_spoofed_epoch_is_a_duplicate(spoof: tuple[int, int], window: int) -> None:
    tr = SeqTracker(window=window)
    wire = [real(k) for k in range(100)] + [spoof] + [real(k) for k in range(100, 110)]
    replays = [real(k) for k in (99, 50, 105, 3)]  # before and after the spoof
    keep = [bool(tr.update(np.array([s]), np.array([t]))[0]) for s, t in wire + replays]
    assert keep == [True] * len(wire) + [False] * len(replays)
    assert tr.counts.duplicate == len(replays)
    assert tr.counts.received == len(wire)  # every real record once, the spoof too


def _datagram(seq: int, t_us: int, value: str = "0.5") -> bytes:
    return f"IMC1,imocap-1,0,{seq},{t_us},R,{value},0,1,0,0,0,20,0,-40".encode()


@pytest.mark.parametrize("window", [1024, 1000])
@pytest.mark.parametrize("vector_from", [1, 10**9])
def test_trackerset_drops_replays_after_a_spoofed_epoch(vector_from: int, window: int) -> None:
    """Both of TrackerSet's paths; a replay with spoofed values (same seq and t_us) too: the
    original stays the only one published."""
    ts = TrackerSet(vector_from=vector_from, window=window)
    published: list[tuple[int, int, float]] = []

    def drain(dgrams: list[bytes]) -> int:
        p = parse_datagrams(dgrams, t_host_ns=[0] * len(dgrams))
        dups = ts.apply(p)
        for a in p.batches.values():
            cols = (a["seq"].tolist(), a["t_us"].tolist(), a["acc"][:, 0].tolist())
            published.extend(zip(*cols, strict=True))
        return dups

    assert drain([_datagram(*real(k)) for k in range(80)]) == 0
    assert drain([_datagram(2**31, 2**53)]) == 0  # the spoof: a new epoch
    assert drain([_datagram(*real(k)) for k in range(80, 90)]) == 0  # the unit again: a reboot
    assert drain([_datagram(*real(k)) for k in (10, 79, 85)]) == 3  # replays
    assert drain([_datagram(*real(40), value="0.7")]) == 1  # same seq and t_us, other values
    assert len(published) == 91
    assert sorted(published) == sorted(
        [(s, t, 0.5 * 9.80665) for s, t in map(real, range(90))] + [(2**31, 2**53, 0.5 * 9.80665)]
    )
    assert ts.counts("imocap-1", 0).duplicate == 4
