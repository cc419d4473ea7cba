"""Kinematics refuses segment samples off a bed's timeline (fuzz finding 1): one forged
far-future `t_ns` must not stop a real bed's angles; a real step of fusion's clock is followed."""

import warnings

import numpy as np
import pytest

from schemas import batches, bundles
from schemas.bundles import BundleWriter
from services.kinematics.engine import REANCHOR_NS, Engine
from services.kinematics.settings import KinematicsSettings

T0 = 1_800_000_000_000_000_000
DT = 8_333_333
BENT = (0.7071, 0.7071, 0.0, 0.0)


def seg(bed: str, name: str, t: int, q=(1.0, 0.0, 0.0, 0.0)) -> bytes:
    a = np.zeros(1, dtype=batches.SEGMENT.dtype)
    a["t_ns"] = t
    a["quat"] = q
    w = BundleWriter()
    w.add(batches.SEGMENT, bed, name, a)
    return w.finish()


def run(times, forge=None, *, now_step_ns: int = DT) -> tuple[Engine, list[float]]:
    """Feed bed-1's upper arm and forearm at `times`; `forge(k)` -> extra payloads after step
    k. Returns the engine and the elbow angles published (degrees)."""
    e = Engine(KinematicsSettings(site="s"))
    now, angles = 10**9, []
    for k, t in enumerate(times):
        e.on_segment_bundles(
            [seg("bed-1", "right_upper_arm", t), seg("bed-1", "right_forearm", t, BENT)],
            now_ns=now,
        )
        if forge is not None:
            e.on_segment_bundles(forge(k), now_ns=now)
        for _, p in e.process(now_ns=now):
            for s in bundles.decode_streams(p):
                angles += np.degrees(s.samples["angles"][:, 0]).tolist()
        now += now_step_ns
        e.tick(now_ns=now)
    return e, angles


@pytest.mark.parametrize("t_forged", [T0 + 3600 * 10**9, 1 << 61, 1 << 62, (1 << 63) - 1, -1])
def test_forged_far_future_sample_is_refused_and_counted(t_forged: int) -> None:
    def forge(k: int) -> list[bytes]:
        return [seg("bed-1", "right_forearm", t_forged)] if k == 100 else []

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no int64 overflow in the time differences
        e, angles = run([T0 + k * DT for k in range(300)], forge)
    assert len(angles) == 300
    assert dict(e.rejected) == {"time": 1}


def test_forged_first_sample_does_not_own_the_bed() -> None:
    """A forged sample before the real data: the bed re-anchors to the real data."""
    forged = [seg("bed-1", "right_forearm", T0 + 3600 * 10**9)]
    e, angles = run([T0 + k * DT for k in range(600)], lambda k: forged if k == -1 else [])
    assert len(angles) == 600  # control: nothing forged
    e = Engine(KinematicsSettings(site="s"))
    e.on_segment_bundles(forged, now_ns=10**9 - DT)
    now, n = 10**9, 0
    for k in range(600):
        t = T0 + k * DT
        e.on_segment_bundles(
            [seg("bed-1", "right_upper_arm", t), seg("bed-1", "right_forearm", t, BENT)],
            now_ns=now,
        )
        n += sum(
            len(s.samples) for _, p in e.process(now_ns=now) for s in bundles.decode_streams(p)
        )
        now += DT
        e.tick(now_ns=now)
    refused = e.rejected["time"]
    # Refused for REANCHOR_NS of the service's clock (two segments a step), then followed.
    steps = -(-REANCHOR_NS // DT)
    assert 2 * steps <= refused <= 2 * steps + 4
    assert n == 600 - refused // 2


@pytest.mark.parametrize("step_s", [3600, -3600])
def test_real_clock_step_is_followed(step_s: int) -> None:
    times = [T0 + k * DT + (step_s * 10**9 if k >= 200 else 0) for k in range(600)]
    e, angles = run(times)
    refused = e.rejected["time"]
    steps = -(-REANCHOR_NS // DT)
    assert 2 * steps <= refused <= 2 * steps + 4
    assert len(angles) >= 600 - refused // 2 - 2
    assert np.allclose(angles[-100:], angles[0], atol=1e-6)


def test_a_backlog_longer_than_the_bounds_is_taken_whole_and_a_jump_inside_it_refused() -> None:
    """A round that holds more than AHEAD_NS of a bed's data (kinematics was behind) follows
    its own samples; a forged sample inside it is refused alone, the real ones after it kept."""
    n = 3000  # 25 s at 120 Hz, in one call
    t = T0 + np.arange(n, dtype=np.int64) * DT
    forged = t.copy()
    forged[1000] = T0 + 3600 * 10**9

    def bundle_of(times: np.ndarray) -> list[bytes]:
        out = []
        for name, q in (("right_upper_arm", (1.0, 0.0, 0.0, 0.0)), ("right_forearm", BENT)):
            a = np.zeros(n, dtype=batches.SEGMENT.dtype)
            a["t_ns"], a["quat"] = times, q
            w = BundleWriter()
            w.add(batches.SEGMENT, "bed-1", name, a)
            out.append(w.finish())
        return out

    for times, rejected in ((t, {}), (forged, {"time": 2})):
        e = Engine(KinematicsSettings(site="s"))
        e.on_segment_bundles([seg("bed-1", "right_upper_arm", T0 - DT)], now_ns=10**9)
        e.on_segment_bundles(bundle_of(times), now_ns=10**9 + DT)
        got = sum(
            len(s.samples)
            for _, p in e.process(now_ns=10**9 + DT)
            for s in bundles.decode_streams(p)
        )
        assert dict(e.rejected) == rejected
        assert got >= n - 2  # every frame but the forged one (the newest waits for a later one)
