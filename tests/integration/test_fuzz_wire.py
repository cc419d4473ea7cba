"""The wire fuzzer against a real `kinestream run` (issue 11): hostile UDP datagrams cost no
good sample, stop no service, and are counted by reason.

The fuzzer, the good stream and the checks are `benchmarks/fuzz.py`'s (the benchmark sends a
million datagrams; here tens of thousands): random bytes and text, mutated records of made-up
units, every field of the datagram format at and past its limits (most naming a good unit),
and good datagrams sent again or with spoofed values, between the datagrams of four simulated
patients streaming in real time.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from services.ingest.protocol import REASONS
from tests.benchmarks_support import benchmark

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
BEDS = 4
HOSTILE = 30_000


def fuzz_module():
    """benchmarks/fuzz.py (test_fuzz_bus.py takes it from here too)."""
    return benchmark("fuzz")


def test_the_boundary_cases_are_what_the_parser_says() -> None:
    """The written-down outcome of every boundary case (the live test counts against it) is
    the parser's, record by record, whichever good unit it names."""
    from services.ingest.protocol import parse_datagrams

    fz = fuzz_module()
    f = fz.WireFuzzer(3, ["imocap-0000", "imocap-0001"])
    for _ in range(2000):
        h = f._boundary()
        p = parse_datagrams([h.data], t_host_ns=[0])
        assert dict(p.rejected) == dict(fz.Counter(r for r in h.reasons if r)), h.data[:200]
        assert p.accepted == h.reasons.count(None), h.data[:200]


def test_hostile_datagrams_cost_no_good_sample_and_are_counted_by_reason(tmp_path: Path) -> None:
    fz = fuzz_module()
    res = fz.fuzz_run(tmp_path, beds=BEDS, seed=11, min_seconds=11.0, hostile=HOSTILE, victim=True)
    s, h = res.sent, res.health["ingest"]
    victim_unit, victim_bed = "imocap-0003", "bed-4"  # capacity.unit_id(3), bed_id(3)
    print(dict(s.hostile), dict(h.rejected), res.good, res.joints, res.health["kinematics"])
    assert res.crashes == [] and res.handler_errors() == [], (res.crashes, res.tracebacks)
    assert sum(s.hostile.values()) >= HOSTILE
    categories = ("boundary", "random", "text", "mutated", "new_unit", "victim", "dup", "spoof")
    assert min(s.hostile[c] for c in categories) > 0
    # Every datagram and record accounted for: rejected by reason, or valid.
    assert h.datagrams == s.datagrams and h.rx_dropped == 0
    assert sum(h.rejected.values()) + h.records == s.records
    # By reason: the boundary cases' written-down reasons plus the parser's verdict on the
    # random and mutated ones (the oracle), each exactly; what the parser took and ingest did
    # not, the full sensor table refused (made-up units fill it).
    for reason in REASONS:
        assert h.rejected.get(reason, 0) == s.expected[reason] + s.oracle[reason], reason
    assert s.expected["bad_t_us"] > 0 and s.expected["oversize"] > 0
    assert set(h.rejected) - set(REASONS) == {"sensor_limit"}
    taken = s.good.count + s.expected_accepted + s.oracle_accepted
    assert h.rejected["sensor_limit"] == taken - h.records > 0
    # Every good sample recorded exactly (every field's bits), each once; nothing lost,
    # duplicates (sent again, or spoofed with other values) counted and dropped. The victim's
    # file also has the spoofed records that named it (ingest cannot tell them apart).
    assert res.good["exact"] == s.good.count == 2 * s.good_datagrams
    assert res.good["missing"] == res.good["extra"] == res.good["mismatched"] == 0
    assert res.good["spoofed"] > 0
    counters = {(c.unit, c.sensor): c for c in h.sensors}
    for (unit, sensor), rows in s.good.rows.items():
        c = counters[(unit, sensor)]
        if unit != victim_unit:  # its counts are the spoofer's too (docs/ingest.md)
            assert c.duplicate == s.duplicates[(unit, sensor)] > 0, c
            assert (c.received, c.lost, c.reboots, c.resyncs) == (len(rows), 0, 0, 0), c
    # Fusion refused no bundle and lost nothing to its queue (what it makes of the victim's
    # spoofed samples is its own count; the other beds' joints below say it fused theirs).
    fusion = res.health["fusion"]
    assert fusion.decode_errors == fusion.queue_dropped == 0
    # Every frame of the other beds has its joint angles, recorded once each; calibrated.
    for bed, (n, unique, frames) in res.joints.items():
        if bed != victim_bed:
            assert n == unique == frames > 0, bed
            assert res.calibrated[bed], bed
