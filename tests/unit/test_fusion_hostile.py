"""Times no stage can compute with (issue 11, finding 1): `t_us` near 2^63 (the datasheet
allows up to 2^63-1) overflowed fusion's clock arithmetic and aborted the pass of every bed.
The engine drops such records before its clock sees them, counted; every other bed's and
sensor's outputs are bit for bit those of a stream without them."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from schemas.batches import DEVICE_QUAT, IMU
from schemas.config import parse_clinic_config
from services.fusion.engine import FusionEngine, OrientationOut, SegmentOut, expand
from services.fusion.settings import FusionSettings
from services.simulator.core import simulate_session
from tests.bundles_support import bundle
from tests.unit.test_fusion_fastpath import HOST0, PASS_NS, SITE, bed, messages

BAD_TIMES = {"t_us": [9_223_372_036_000_000_000, 2**62, -1], "t_host_ns": [-5, 0, 2**63 - 1]}


def test_impossible_times_are_dropped_and_no_other_bed_loses_anything() -> None:
    rng = np.random.default_rng(4)
    msgs = sorted(
        messages(simulate_session(seed=81, duration_s=6.0), "ua", kind=IMU, rng=rng)
        + messages(simulate_session(seed=82, duration_s=6.0), "ub", kind=IMU, rng=rng)
        + messages(simulate_session(seed=83, duration_s=6.0), "uc", kind=DEVICE_QUAT, rng=rng),
        key=lambda m: m[0],
    )
    poisoned, clean, n_bad = [], [], 0
    for i, (arrival, unit, s, kind, x) in enumerate(msgs):
        bad = np.zeros(len(x), dtype=bool)
        if unit != "ub" and (i < 3 or i % 13 == 4):  # ub's bed stays clean
            bad[rng.integers(0, len(x))] = True
        y = x.copy()
        for j in np.flatnonzero(bad):
            field = str(rng.choice(list(BAD_TIMES)))
            y[j][field] = rng.choice(BAD_TIMES[field])
        n_bad += int(bad.sum())
        poisoned.append((arrival, unit, s, kind, y))
        if (~bad).any():
            clean.append((arrival, unit, s, kind, x[~bad]))
    cfg = parse_clinic_config(
        {"site": SITE, "beds": [bed(1, "ua", "right"), bed(2, "ub", "left"), bed(3, "uc", "right")]}
    )

    def outputs(stream) -> dict:
        eng = FusionEngine(cfg, FusionSettings(site=SITE))
        got: dict = defaultdict(list)
        k = 0
        for p in range((stream[-1][0] - HOST0) // PASS_NS + 2):
            end = HOST0 + (p + 1) * PASS_NS
            parts = []  # every sensor's batches of the pass in one bundle, as ingest sends
            while k < len(stream) and stream[k][0] < end:
                _, unit, s, kind, x = stream[k]
                parts.append((kind, unit, s, x))
                k += 1
            if parts:
                eng.handle_bundle(bundle(parts), now_ns=end - 1)
            eng.tick(end)  # raises nothing
            for o in expand(eng.drain_batches()):
                if isinstance(o, OrientationOut):
                    got["orientation", o.unit, o.sensor].append(o.data)
                elif isinstance(o, SegmentOut):
                    got["segment", o.bed, o.segment].append(o.data)
        got["nonfinite"] = eng.nonfinite
        return got

    a, b = outputs(poisoned), outputs(clean)
    assert n_bad > 20 and a["nonfinite"] == n_bad and b["nonfinite"] == 0
    assert set(a) == set(b) and ("segment", "bed-2", "left_forearm") in a
    for key in a:
        if key == "nonfinite":
            continue
        x, y = np.concatenate(a[key]), np.concatenate(b[key])
        assert len(x) > 300 and (x["t_ns"] > HOST0 - 10**10).all(), key  # no overflowed times
        assert x.tobytes() == y.tobytes(), key
