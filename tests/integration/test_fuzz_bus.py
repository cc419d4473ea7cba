"""The bus fuzzer against a real `kinestream run` (issue 11): hostile payloads on every key the
services subscribe to cost no good sample, stop no service, and are counted by reason.

The fuzzer and the checks are `benchmarks/fuzz.py`'s (`BusFuzzer`): random bytes, truncated and
mutated bundles of every stage, bundles with boundary values (times at and past int64, NaN and
infinite values, counts at their limits), samples that are no rotation under a good bed's name,
JSON that no message model takes on every good bed's keys, well-formed messages for beds the
clinic does not have and on keys outside the grammar, junk health and status, and queries with
payloads on the calibrate and assignment queryables, while three simulated patients stream.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.integration.test_fuzz_wire import fuzz_module

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
BEDS = 3
PAYLOADS = 15_000
# Exceptions a service's guard may catch (logged, the service goes on): none any more (fusion's
# RecursionError on a deep JSON array at control/assignment/set is a refusal now).
KNOWN: tuple[str, ...] = ()


def test_hostile_bus_payloads_cost_no_good_sample_and_are_counted(tmp_path: Path) -> None:
    fz = fuzz_module()
    res = fz.fuzz_run(tmp_path, beds=BEDS, seed=5, min_seconds=11.0, hostile=0, bus=PAYLOADS)
    bus, exp = res.bus, res.bus["expect"]
    print(bus)
    assert res.crashes == [], (res.crashes, res.tracebacks)
    assert res.handler_errors(known=KNOWN) == [], res.tracebacks
    assert bus["payloads"] == PAYLOADS
    # Good data bit for bit; every frame's joint angles; every bed calibrated.
    s = res.sent
    assert res.good["exact"] == s.good.count > 0
    assert res.good["missing"] == res.good["extra"] == res.good["mismatched"] == 0
    for bed, (n, unique, frames) in res.joints.items():
        assert n == unique == frames > 0, bed
    assert all(res.calibrated.values()) and len(res.calibrated) == BEDS
    fusion, kin, rec = (res.health[k] for k in ("fusion", "kinematics", "recorder"))
    # Nothing was lost to a full queue (the fuzzer is paced below what the services take).
    assert fusion.queue_dropped == kin.queue_dropped == rec.queue_dropped == 0
    # Fusion: every raw bundle that does not decode, every stream no sensor number names.
    assert fusion.decode_errors == exp["fusion:decode"] > 0
    assert fusion.unassigned == exp["fusion:unassigned"] > 0
    assert fusion.samples_in == fusion.samples_out == s.good.count
    # Kinematics: refusals by reason, exactly; no handler failed ("error"). Samples off a
    # bed's timeline ("time": the fuzzer's boundary times, judged against each bed's own
    # newest samples) are counted too; a good bed's are not among them (its joints above).
    want = {k.split(":")[1]: v for k, v in exp.items() if k.startswith("kinematics:")}
    got = dict(kin.rejected)
    time_refused = got.pop("time", 0)
    assert got == want
    assert {"bundle", "invalid", "key", "command", "calibration"} <= set(want)
    assert time_refused > 0
    # The recorder: every bundle that does not decode (and JSON no model takes on the beds'
    # keys it records) counted; no write error.
    assert rec.decode_errors >= exp["recorder:decode"] > 0
    assert rec.write_errors == 0
    assert rec.received >= PAYLOADS
    # Every calibrate query with a payload that is no request got an error reply; every
    # assignment query a reply, none of which changed the assignment.
    assert bus["replies"].get("calibrate:err", 0) == exp["calibrate:err"] > 0
    assert bus["replies"].get("calibrate:ok", 0) == 0
    assert bus["replies"].get("assign:replies", 0) == exp["assign:replies"] > 0
    assert bus["replies"].get("assign:CHANGED", 0) == 0
