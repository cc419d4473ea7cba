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
from tests.fusion_support import HOST0, SITE, bed, feed, messages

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
        for drained in feed(eng, stream):  # each tick raises nothing
            for o in expand(drained):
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


def test_spoofed_unit_times_cost_no_other_bed_anything_and_do_not_stall_the_pass(
    monkeypatch,
) -> None:
    """Valid records that name a real unit with times far from its own (t_us 0, 2^52, 2^53-1,
    as the wire fuzzer's victim sends): the bed's session time jumps by years, and fusion once
    stepped its auto-calibration grid through every 250 ms of them (all beds stalled) and
    trimmed every bed's rings to the spoofed time. Now the other bed's outputs are bit for bit
    those without the spoofing, it calibrates, and the pass evaluates a bounded number of
    candidate windows."""
    from services.fusion import beds as beds_mod

    windows = [0]
    try_window = beds_mod.Beds._try_auto_window

    def counted(self, *args):
        windows[0] += 1
        return try_window(self, *args)

    monkeypatch.setattr(beds_mod.Beds, "_try_auto_window", counted)
    rng = np.random.default_rng(5)
    duration_s = 10.0
    msgs = sorted(
        messages(simulate_session(seed=81, duration_s=duration_s), "ua", kind=IMU, rng=rng)
        + messages(simulate_session(seed=82, duration_s=duration_s), "ub", kind=IMU, rng=rng),
        key=lambda m: m[0],
    )
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua", "right"), bed(2, "ub", "left")]})

    spoofed_n = [0]

    def run(spoof: bool) -> tuple[dict, FusionEngine]:
        eng = FusionEngine(cfg, FusionSettings(site=SITE))
        got: dict = defaultdict(list)
        spoofs = np.random.default_rng(2)

        def spoofed(p: int, end: int) -> list:
            """Every fifth pass: both of ua's sensors, one record each at a far-off time."""
            if not spoof or p % 5 != 2:
                return []
            t_us = int(spoofs.choice([0, 1, 2**53 - 1, 2**52]))
            seq = int(spoofs.choice([0, 2**32 - 1, 2**31]))
            spoofed_n[0] += 1
            out = []
            for s in (0, 1):
                y = msgs[0][4][:1].copy()
                y["t_us"], y["seq"], y["t_host_ns"] = t_us, seq, end - 5
                out.append((IMU, "ua", s, y))
            return out

        for drained in feed(eng, msgs, extra=spoofed):
            for o in expand(drained):
                if isinstance(o, SegmentOut) and o.bed == "bed-2":
                    got[o.segment].append(o.data)
        return got, eng

    clean, _ = run(False)
    windows[0] = 0
    spoofed, eng = run(True)
    assert set(spoofed) == set(clean) == {"left_upper_arm", "left_forearm"}
    for seg in clean:
        x, y = np.concatenate(spoofed[seg]), np.concatenate(clean[seg])
        assert len(x) > 500 and x.tobytes() == y.tobytes(), seg
    assert eng.bed_sessions.beds["bed-2"].calibration is not None
    # A bed evaluates one window per 250 ms of its data; each spoofed jump of its session time
    # adds at most the rings' span (`keep_s`) of windows. (Before: 7,608 windows here, from
    # the first spoofed t_us = 0 mapped half an hour back, and without end for 2^52.)
    st = FusionSettings(site=SITE)
    keep_s = max(st.auto_window_s + st.settle_s, 3.0)
    bound = 2 * duration_s / 0.25 + 2 * spoofed_n[0] * (keep_s / 0.25 + 1)
    assert 0 < windows[0] <= bound < 7608, (windows[0], bound)
