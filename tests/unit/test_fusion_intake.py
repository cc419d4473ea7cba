"""Fusion's intake and output bundles: the common-case paths (known stream identities walked
in one loop, every sensor's output stream joined at once) give what the general ones give."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.batches import IMU, ORIENTATION, SEGMENT
from schemas.bundles import BundleWriter, iter_raw, join_streams, stream_head
from schemas.config import parse_clinic_config
from services.fusion.engine import FusionEngine
from services.fusion.intake import Intake
from services.fusion.settings import FusionSettings
from tests.bundles_support import bundle
from tests.fusion_support import HOST0, SITE, bed


def imu(n: int, t0_us: int) -> np.ndarray:
    x = IMU.empty(n)
    x["t_us"] = t0_us + 10_000 * np.arange(n)
    x["t_host_ns"] = HOST0 + 1000 * x["t_us"]
    x["seq"] = np.arange(n)
    x["acc"], x["gyr"], x["mag"] = [0.0, 0.0, 9.81], [0.01, 0.0, 0.0], [0.0, 25.0, -40.0]
    return x


def engine(*, workers: int = 1, worker: int = 0) -> FusionEngine:
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(1, "ua"), bed(2, "ub")]})
    return FusionEngine(cfg, FusionSettings(site=SITE, workers=workers, worker=worker))


def state(i: Intake) -> tuple:
    """What the intake holds and counts."""
    box = {
        r.key: [(p.kind.name, p.owner, p.name, bytes(p.records), p.n) for p in parts]
        for r, parts in i._inbox.items()
    }
    return box, i.samples_in, i.unassigned, sorted(i.unassigned_units), i.decode_errors


def test_known_identities_take_the_one_loop_with_the_same_result() -> None:
    """The second bundle of the same streams goes through `_known_bundle`: inbox parts (kind,
    owner, name, bytes, count), counts of unassigned and bad streams as `iter_raw`'s path."""
    streams = [
        (IMU, "ua", 0, imu(2, 0)),
        (IMU, "ua", 1, imu(1, 0)),
        (IMU, "zz", 0, imu(3, 0)),  # no bed's: unassigned
        (IMU, "ub", "01", imu(1, 0)),  # not a sensor number: a decode error
        (IMU, "ub", 1, imu(2, 0)),
    ]
    first = bundle(streams)
    again = bundle([(k, o, n, x[::-1].copy()) for k, o, n, x in streams if n != "01"])
    fast, slow = engine(), engine()
    # The reference: `iter_raw`'s path for every bundle.
    slow.intake._known_bundle = lambda payload, now_ns: False  # type: ignore[method-assign]
    for eng in (fast, slow):
        eng.handle_bundle(first, now_ns=1)
    assert not fast.intake._known_bundle(first, 2)  # a bad identity is never known
    assert fast.intake._known_bundle(again, 2)  # every identity met in `first`
    slow.handle_bundle(again, now_ns=2)
    assert state(fast.intake) == state(slow.intake)
    box, samples_in, unassigned, units, bad = state(fast.intake)
    assert box[("ua", 0)][1] == ("imu", "ua", "0", imu(2, 0)[::-1].tobytes(), 2)
    assert samples_in == 2 * (2 + 1 + 2) and unassigned == 2 * 3 and units == ["zz"] and bad == 1
    assert [r.arrival for r in fast.intake._inbox] == [2, 2, 2]


@pytest.mark.parametrize("cut", [1, 9, 20, -1])
def test_a_truncated_or_padded_known_bundle_is_refused_whole(cut: int) -> None:
    payload = bundle([(IMU, "ua", 0, imu(2, 0)), (IMU, "ua", 1, imu(2, 0))])
    eng = engine()
    eng.handle_bundle(payload, now_ns=1)
    before = state(eng.intake)
    bad = payload[:cut] if cut > 0 else payload + b"\0"
    assert not eng.intake._known_bundle(bad, 2)
    eng.handle_bundle(bad, now_ns=2)
    box, samples_in, unassigned, units, errors = state(eng.intake)
    assert (box, samples_in, unassigned, units) == before[:4] and errors == before[4] + 1


def test_another_workers_sensors_are_skipped_and_unassigned_counted_by_worker_0_only() -> None:
    units = ["ua", "ub", "uc", "ud", "ue", "uf"]
    cfg = parse_clinic_config({"site": SITE, "beds": [bed(i, u) for i, u in enumerate(units)]})
    payload = bundle([(IMU, u, 0, imu(2, 0)) for u in units] + [(IMU, "zz", 0, imu(1, 0))])
    mine = []
    for worker in (0, 1):
        eng = FusionEngine(cfg, FusionSettings(site=SITE, workers=2, worker=worker))
        eng.handle_bundle(payload, now_ns=1)
        assert eng.intake._known_bundle(payload, 2)
        mine.append({r.key for r in eng.intake._inbox})
        assert all(len(parts) == 2 for parts in eng.intake._inbox.values())
        assert eng.intake.samples_in == 2 * 2 * len(mine[-1])
        assert eng.intake.unassigned == (2 if worker == 0 else 0)
    assert mine[0] and mine[1] and not mine[0] & mine[1]
    assert mine[0] | mine[1] == {(u, 0) for u in units}


def test_join_streams_gives_the_bundle_writers_bytes() -> None:
    rng = np.random.default_rng(3)
    cases = (
        (ORIENTATION, [("u1", "0"), ("u1", "1"), ("u22", "3")]),
        (SEGMENT, [("bed-1", "right_forearm"), ("b", "x"), ("bed-9", "pelvis")]),
    )
    for kind, ids in cases:
        for sizes in ([3, 1, 2], [0, 2, 0], [1, 0, 4], [0, 0, 0]):
            x = np.zeros(sum(sizes), dtype=kind.dtype)
            x.view(np.uint8)[:] = rng.integers(0, 256, x.nbytes, dtype=np.uint8)
            ends = np.cumsum(sizes).tolist()
            w, a = BundleWriter(), 0
            for (owner, name), e in zip(ids, ends, strict=True):
                w.add_records(kind, owner, name, x[a:e].tobytes(), e - a)
                a = e
            heads = [stream_head(kind, o, n) for o, n in ids]
            got = join_streams(kind, heads, x.tobytes(), ends)
            assert got == w.finish()
            assert [s.n for s in iter_raw(got)] == [n for n in sizes if n]
    with pytest.raises(ValueError):
        join_streams(ORIENTATION, [b"", b""], bytes(ORIENTATION.dtype.itemsize), [2, 1])
    with pytest.raises(ValueError):
        stream_head(ORIENTATION, "u/1", "0")
