"""Fingerprint of everything the fusion engine publishes, to show a refactor bit-identical.

    python benchmarks/fusion_digest.py
    # against another commit: git archive <commit> | tar -x -C /tmp/old
    #   PYTHONPATH=/tmp/old python /tmp/old/benchmarks/fusion_digest.py   (if it has this file)

The fast-path test's clinic (tests/unit/test_fusion_fastpath.py: three units, raw data with
reordering, loss, a resync hole, a duplicate and a late sample; raw data with a reboot and a
pausing sensor; device quaternions; auto-calibration) goes through `FusionEngine` as ingest
bundles, passes of 20 ms, in 9D and 6D. Printed per mode: passes, calibrations, events, samples
in and out, and the SHA-256 of every published orientation and segment bundle, calibration and
event, in order, and of the final health report (its time zeroed). Equal digests: equal bytes.
"""

from __future__ import annotations

import hashlib
import sys
from itertools import groupby
from operator import itemgetter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' helpers

from schemas.config import parse_clinic_config
from services.fusion.engine import BatchesOut, CalibrationOut, EventOut, FusionEngine
from services.fusion.settings import FusionSettings
from tests.bundles_support import bundle
from tests.fusion_support import HOST0, SITE, bundle_streams, passes
from tests.unit.test_fusion_fastpath import three_beds


def digest(mode: str) -> str:
    msgs, beds = three_beds()
    eng = FusionEngine(
        parse_clinic_config({"site": SITE, "beds": beds}), FusionSettings(site=SITE, mode=mode)
    )
    h = hashlib.sha256()
    n = {"passes": 0, "calibrations": 0, "events": 0}
    end = HOST0
    for end, arrived in passes(msgs, after=200):
        for arrival, same in groupby(arrived, key=itemgetter(0)):  # one ingest drain, one bundle
            eng.handle_bundle(bundle(bundle_streams(list(same))), now_ns=arrival)
        eng.tick(end)
        for o in eng.drain_batches():
            if isinstance(o, BatchesOut):
                for b in o.bundles():
                    h.update(b)
                n["passes"] += 1
            elif isinstance(o, CalibrationOut | EventOut):
                h.update(o.msg.to_bytes())
                n["calibrations" if isinstance(o, CalibrationOut) else "events"] += 1
    health = eng.health(end)
    h.update(health.model_copy(update={"t_ns": 0}).to_bytes())
    return f"{mode} {n} in {health.samples_in} out {health.samples_out} sha256 {h.hexdigest()}"


if __name__ == "__main__":
    for mode in ("9d", "6d"):
        print(digest(mode))
