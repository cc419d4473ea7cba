"""Kinematics segment intake: a bundle of stream identities seen before is walked once
(`Engine._known_parts`) and must take, refuse and count exactly what the full decode does;
the round's joint bundle is joined at once (the same bytes as a `BundleWriter` of each)."""

import numpy as np

from schemas import batches, bundles
from schemas.bundles import BundleWriter
from services.kinematics.engine import Engine
from services.kinematics.functional import FunctionalResult
from services.kinematics.pipeline import BedKinematics, joint_batches
from services.kinematics.settings import KinematicsSettings

T0 = 1_800_000_000_000_000_000
DT = 8_333_333
BENT = (0.7071, 0.0, 0.0, 0.7071)  # 90 degrees about z
SEGS = (("right_upper_arm", (1.0, 0.0, 0.0, 0.0)), ("right_forearm", BENT))


def bundle(beds, k: int, n: int = 3, extra=()) -> bytes:
    """One pass: `n` samples from frame k of each bed's upper arm and forearm; `extra`
    (kind, owner, name, samples) streams appended."""
    w = BundleWriter()
    for bed in beds:
        for name, q in SEGS:
            a = np.zeros(n, dtype=batches.SEGMENT.dtype)
            a["t_ns"] = T0 + (k + np.arange(n)) * DT
            a["quat"] = q
            w.add(batches.SEGMENT, bed, name, a)
    for kind, owner, name, samples in extra:
        w.add(kind, owner, name, samples)
    return w.finish()


def feed(e: Engine, payloads: list[bytes], now: int) -> dict[tuple[str, str], list]:
    e.on_segment_bundles(payloads, now_ns=now)
    out: dict[tuple[str, str], list[float]] = {}
    for _, p in e.process(now_ns=now):
        assert p == bundles.encode_streams(bundles.decode_streams(p))  # the writer's bytes
        for s in bundles.decode_streams(p):
            out.setdefault((s.owner, s.name), []).extend(s.samples["angles"].tolist())
    return out


def test_known_bundles_take_every_sample_of_this_workers_beds() -> None:
    """The same angles as the bed's pipeline fed each stream's batch directly."""
    e = Engine(KinematicsSettings(site="s", beds=["bed-1", "bed-2"]))
    ref = BedKinematics(site="s", bed="bed-1", params=e.params)
    beds = ("bed-1", "bed-2", "bed-3")  # bed-3 is not this worker's
    now, got, want = 10**9, {}, []
    for k in range(0, 120, 6):
        # Two bundles a round (a gathered round) after the first: the known walk.
        payloads = [bundle(beds, k), bundle(beds, k + 3)]
        for key, v in feed(e, payloads, now).items():
            got.setdefault(key, []).extend(v)
        for p in payloads:
            for s in bundles.decode_streams(p):
                if s.owner == "bed-1":
                    ref.push(s.name, s.samples, now_ns=now)
        want += [x["angles"].tolist() for _, x in ref.process(now_ns=now)]
        now += 6 * DT
    assert set(e.beds) == {"bed-1", "bed-2"}
    n_in = 2 * 3 * 2 * 20  # 2 segments x 3 samples x 2 bundles x 20 rounds
    assert [e.beds[b].segments_in for b in ("bed-1", "bed-2")] == [n_in, n_in]
    assert set(got) == {("bed-1", "right_elbow"), ("bed-2", "right_elbow")}
    flat = [a for w in want for a in w]
    assert len(flat) >= 100
    for bed in ("bed-1", "bed-2"):
        np.testing.assert_array_equal(got[(bed, "right_elbow")], flat)
    assert np.nanmax(np.abs(np.degrees(flat[-1]))) > 45  # BENT
    assert dict(e.rejected) == {}


def test_a_known_bundle_that_is_not_whole_is_refused_whole() -> None:
    e = Engine(KinematicsSettings(site="s"))
    feed(e, [bundle(["bed-1"], 0)], 10**9)
    before = e.beds["bed-1"].segments_in
    good = bundle(["bed-1"], 3)
    for bad in (good[:-1], good + b"\0", good[:9]):
        feed(e, [bad], 10**9 + DT)
    assert e.beds["bed-1"].segments_in == before
    assert dict(e.rejected) == {"bundle": 3}
    assert e.decode_errors == 3


def test_unknown_streams_in_a_bundle_of_known_ones_are_counted_as_before() -> None:
    e = Engine(KinematicsSettings(site="s"))
    feed(e, [bundle(["bed-1"], 0)], 10**9)
    seg = np.zeros(2, dtype=batches.SEGMENT.dtype)
    seg["quat"] = (1.0, 0.0, 0.0, 0.0)
    seg["t_ns"] = T0 + 3 * DT
    joint = batches.JOINT.empty(2)
    extra = [
        (batches.SEGMENT, "bed-1", "tail", seg),  # no segment of ours
        (batches.JOINT, "bed-1", "right_forearm", joint),  # another kind, a known identity
    ]
    got = feed(e, [bundle(["bed-1"], 3, extra=extra)], 10**9 + 3 * DT)
    assert dict(e.rejected) == {"segment": 1, "kind": 1}
    assert e.beds["bed-1"].segments_in == 2 * 3 * 2  # the good streams still taken
    assert len(got[("bed-1", "right_elbow")]) >= 3
    # The same unknown streams again: the known walk falls back and counts them again.
    feed(e, [bundle(["bed-1"], 6, extra=extra)], 10**9 + 6 * DT)
    assert dict(e.rejected) == {"segment": 2, "kind": 2}
    assert e.beds["bed-1"].segments_in == 2 * 3 * 3


def _pulled(n_beds: int, corrected: set[int]):
    """Aligned elbow samples of `n_beds` beds (each its own motion), beds in `corrected` with
    an accepted functional estimate (its own K_p, K_d)."""
    rng = np.random.default_rng(7)
    out = []
    for i in range(n_beds):
        b = BedKinematics(site="s", bed=f"bed-{i}")
        n = 4 + i
        t = T0 + np.arange(n, dtype=np.int64) * DT
        for name in ("right_upper_arm", "right_forearm"):
            q = rng.normal(size=(n, 4))
            b.push_columns(name, t, q / np.linalg.norm(q, axis=1, keepdims=True),
                           calibrated=False, now_ns=10**9)  # fmt: skip
        (_, js, a) = b.pull(now_ns=10**9, flush=True)[0]
        if i in corrected:
            k = rng.normal(size=(2, 4))
            k /= np.linalg.norm(k, axis=1, keepdims=True)
            js.result = FunctionalResult(ok=True, k_prox=k[0], k_dist=k[1])
        out.append((b, js, a))
    return out


def test_joint_batches_of_many_beds_give_each_what_one_call_per_joint_gives() -> None:
    """Some, all or none of the beds with a functional correction: bit for bit the angles
    of a call per joint."""
    for corrected in (set(), {1, 3}, {0, 1, 2, 3, 4}):
        pulled = _pulled(5, corrected)
        alone = [joint_batches([p])[0][2] for p in _pulled(5, corrected)]
        together = [x for _, _, x in joint_batches(pulled)]
        assert len(together) == 5
        for x, y in zip(together, alone, strict=True):
            assert x.tobytes() == y.tobytes()
        if corrected:  # the correction was applied: other angles than without it
            plain = [x for _, _, x in joint_batches(_pulled(5, set()))]
            assert plain[min(corrected)].tobytes() != together[min(corrected)].tobytes()
