"""The kinematics loop's rounds (issue 9): an idle service computes each fusion bundle at once;
once a round carried more than `gather_above_streams` streams (a big clinic), rounds are
`round_period_ms` apart or more (a bundle sooner is held for the next), so the per-stream cost
of a round is paid once for several passes. The joint angles are the same bit for bit; no
sample waits more than `round_period_ms` longer; a round starts as a pass comes in, and a
bundle after a quiet period goes at once. Derived work (functional calibration, live
analytics) comes after a round, a slice at a time, and changes no angle."""

from __future__ import annotations

import queue
from functools import cache

import numpy as np

from benchmarks.kinematics import mix_messages
from schemas import bundles, keys
from schemas.messages import Calibration, from_bytes
from services.kinematics.engine import Engine
from services.kinematics.loop import Loop
from services.kinematics.settings import KinematicsSettings

BEDS = 4  # x 2 segments: 8 streams a round
PASS_MS = 20.0
PERIOD_MS = 30.0
JOINT_KEY = keys.data("bench", "joint", "0")


@cache
def _messages() -> tuple:
    msgs, _ = mix_messages(BEDS, PASS_MS, 3.0)
    return tuple(msgs)


class _Run:
    """Every message through the loop on a virtual clock, stepped at each arrival and at the
    loop's own wake-ups (`due_ns`), as the service's `step` timeouts would; what was put,
    with the clock at the put."""

    def __init__(self, *, msgs: tuple = (), piece_ns: int = 0, **settings) -> None:
        msgs = msgs or _messages()
        self.clock = [msgs[0][0]]
        self.puts: list[tuple[int, str, bytes]] = []
        self.steps: list[list[str]] = []  # the keys put by each step, in order
        self.left: list[int] = []  # derived work waiting after each step
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        clock = self.clock

        class _Timed(Engine):
            def derive(self):  # each piece of derived work takes `piece_ns` of the clock
                out = super().derive()
                clock[0] += piece_ns
                return out

        eng = _Timed(KinematicsSettings(site="bench", **settings))
        self.loop = loop = Loop(
            eng,
            inbox,
            self._put,
            mono_ns=lambda: self.clock[0],
            wall_ns=lambda: self.clock[0],
        )
        self.segments = 0
        for now, item in msgs:
            while (due := loop.due_ns()) < now:
                self.clock[0] = max(self.clock[0], due)
                self._step()
            self.clock[0] = max(self.clock[0], now)  # (derived pieces may have moved it on)
            inbox.put((*item, now))
            self.segments += item[0] == "segment"
            self._step()
        self.held_at_end = len(loop._held)
        loop.flush()
        self.engine = eng

    def _step(self) -> None:
        self.steps.append([])
        self.loop.step(timeout_s=0)
        self.left.append(self.loop.engine.derived_waiting)

    def _put(self, out) -> None:
        self.puts += [(self.clock[0], k, p) for k, p in out]
        if self.steps:
            self.steps[-1] += [k for k, _ in out]

    def joints(self) -> dict[tuple[str, str], np.ndarray]:
        """(bed, joint) -> every joint sample put, in order."""
        out: dict[tuple[str, str], list[np.ndarray]] = {}
        for _, k, p in self.puts:
            if k == JOINT_KEY:
                for s in bundles.decode_streams(p):
                    out.setdefault((s.owner, s.name), []).append(s.samples)
        return {k: np.concatenate(v) for k, v in out.items()}

    def waits_ms(self) -> np.ndarray:
        """Per joint sample: the clock at its put minus its own time (the sample entered the
        loop with the first pass at or after it: up to PASS_MS of this is the pass)."""
        w = [
            (at - s.samples["t_ns"]) / 1e6
            for at, k, p in self.puts
            if k == JOINT_KEY
            for s in bundles.decode_streams(p)
        ]
        return np.concatenate(w)


def test_a_small_clinic_computes_each_bundle_at_once() -> None:
    run = _Run()  # 8 streams a round, under the default 100
    assert not run.loop.gathering and run.held_at_end == 0
    assert run.loop.rounds == run.segments  # one round per fusion bundle
    assert run.waits_ms().max() <= PASS_MS  # put in the step that took it


def test_a_big_clinic_gathers_rounds_and_the_angles_are_the_same_bit_for_bit() -> None:
    each = _Run(round_period_ms=0, gather_above_streams=4)  # never gathered
    gathered = _Run(round_period_ms=PERIOD_MS, gather_above_streams=4)
    assert gathered.loop.gathering and not each.loop.gathering
    assert each.loop.rounds == each.segments
    # Passes 20 ms apart, rounds 30 ms or more: two passes a round, after the first alone.
    assert gathered.loop.rounds == 1 + gathered.segments // 2
    a, b = each.joints(), gathered.joints()
    assert sorted(a) == sorted(b) == [(f"bed-{i}", "right_elbow") for i in range(BEDS)]
    for k in a:
        assert len(a[k]) == 3 * 120 and a[k].tobytes() == b[k].tobytes()
    assert (
        sum(x.angles_out for x in gathered.engine.beds.values()) == BEDS * 3 * 120
    )  # every frame's angles, none held back
    # No sample waited longer than its pass plus one pass more: each round starts as its
    # second pass comes in.
    w_each, w = each.waits_ms(), gathered.waits_ms()
    assert w_each.max() <= PASS_MS < w.max() <= 2 * PASS_MS
    # Functional calibration and live analytics come out alike (ticks at the same times).
    kinds = lambda r: sorted(k for _, k, _ in r.puts if k != JOINT_KEY)  # noqa: E731
    assert kinds(each) == kinds(gathered)


def test_a_bundle_after_a_pause_goes_at_once_and_a_stopping_loop_computes_what_it_held() -> None:
    msgs = _messages()
    clock = [msgs[0][0]]
    out: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    settings = KinematicsSettings(site="bench", round_period_ms=PERIOD_MS, gather_above_streams=4)
    loop = Loop(Engine(settings), inbox, out.extend, mono_ns=lambda: clock[0])
    segs = [(now, item) for now, item in msgs if item[0] == "segment"]

    def take(now: int, item: tuple) -> None:
        clock[0] = now
        inbox.put(item)
        loop.step(timeout_s=0)

    for now, item in [m for m in msgs if m[1][0] != "segment"] + segs[:2]:
        take(now, item)
    # The first bundle at once (no round yet), the second (20 ms later) held for the next
    assert loop.rounds == 1 and len(loop._held) == 1
    while loop.rounds == 1:  # no third: the loop's wake-ups (its tick first), out a period on
        clock[0] = loop.due_ns()
        loop.step(timeout_s=0)
    assert clock[0] == segs[1][0] + int(PERIOD_MS * 1e6) and not loop._held
    # A pause longer than the period: the next bundle at once, in its own step.
    take(segs[2][0] + 10**9, segs[2][1])
    assert loop.rounds == 3 and not loop._held
    take(segs[3][0] + 10**9, segs[3][1])  # 20 ms later: held
    assert loop.rounds == 3 and len(loop._held) == 1
    angles = lambda: sum(b.angles_out for b in loop.engine.beds.values())  # noqa: E731
    n = angles()
    loop.flush()  # the service stopping
    frames = sum(
        len(x.samples) for x in bundles.decode_streams(segs[3][1][2]) if x.name == "right_forearm"
    )
    assert loop.rounds == 4 and not loop._held and angles() == n + frames > n
    assert [k for k, _ in out].count(JOINT_KEY) == 4


def test_control_messages_between_bundles_keep_their_order_and_every_bundle() -> None:
    """Bundles and control messages taken in one step: every bundle reaches the engine (those
    before a control message first), gathered or not; the angles as one bundle per step."""
    msgs = _messages()
    segs = [item for _, item in msgs if item[0] == "segment"]
    cals = [item for _, item in msgs if item[0] == "calibration"]
    junk = ("command", keys.session_command("bench", "bed-0"), b"{")  # refused, counted
    results = []
    clock = [0]
    for above in (100, 4):  # not gathering; gathering (after the first round)
        clock[0] = msgs[0][0]
        out: list = []
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        eng = Engine(KinematicsSettings(site="bench", gather_above_streams=above))
        loop = Loop(eng, inbox, out.extend, mono_ns=lambda: clock[0], wall_ns=lambda: clock[0])
        for item in cals:
            inbox.put((*item, clock[0]))
        for k in range(0, len(segs), 3):
            for item in segs[k : k + 3]:
                inbox.put((*item, clock[0]))
                inbox.put((*junk, clock[0]))
            loop.step(timeout_s=0)
            clock[0] += 60_000_000  # each step's round is due (60 ms > the period)
        loop.flush()
        assert eng.rejected["command"] == len(segs)
        assert sum(b.angles_out for b in eng.beds.values()) == BEDS * 3 * 120
        results.append(b"".join(p for k, p in out if k == JOINT_KEY))
    assert results[0] == results[1] and results[0]


@cache
def _flexions() -> tuple:
    """BEDS beds flexing their elbow at once (four flexions, the forearm's sensor 4° off its
    static frame: each bed's functional calibration is accepted), one bundle of every bed's
    6 frames at a time, as fusion's passes."""
    from scipy.spatial.transform import Rotation

    from schemas.batches import FLAG_CALIBRATED, SEGMENT
    from schemas.bundles import BundleWriter
    from tests.segments_support import hinge_segment_feed
    from tests.unit.test_functional import measured, protocol

    t, r, *_ = protocol(n_flex=4, n_pron=0)
    c = Rotation.from_euler("y", 4, degrees=True)
    key = keys.data("bench", "segment", "0")
    feed = hinge_segment_feed(
        t, measured(r, c, c), proximal="right_upper_arm", distal="right_forearm",
        flags=FLAG_CALIBRATED,
    )  # fmt: skip
    out = []
    for batches in feed:
        w = BundleWriter()
        for bed in range(BEDS):
            for name, x in batches:
                w.add(SEGMENT, f"bed-{bed}", name, x)
        out.append((int(batches[0][1]["t_ns"][-1]), ("segment", key, w.finish())))
    return tuple(out)


def test_derived_work_comes_after_the_round_a_slice_at_a_time_and_changes_no_angle() -> None:
    """Functional calibration and live analytics (`Engine.derive`) run after a round's joint
    angles are out, a piece at a time: when they take time, a step stops after `DERIVE_S`
    and the next ones go on (each round first); the joint angles are the same bit for bit,
    the calibrations and analytics the same messages, and nothing is left at the stop."""
    at_once = _Run(msgs=_flexions())  # the clock stands still: all in the step that queued it
    sliced = _Run(msgs=_flexions(), piece_ns=3_000_000)  # 3 ms a piece: a slice ends at two
    assert max(at_once.left) == 0 and max(sliced.left) >= 3 and sum(map(bool, sliced.left)) >= 10
    assert at_once.engine.derived_waiting == sliced.engine.derived_waiting == 0  # flushed
    for run in (at_once, sliced):
        firsts = [keys_[0] for keys_ in run.steps if JOINT_KEY in keys_]
        assert len(firsts) == run.loop.rounds and set(firsts) == {JOINT_KEY}
    a, b = at_once.joints(), sliced.joints()
    assert sorted(a) == sorted(b) and all(a[k].tobytes() == b[k].tobytes() for k in a)

    # The same estimates applied from the same sample on; only how far the data pushed
    # reached when each was made (`window_end_ns`) depends on when it ran.
    def cal(r: _Run) -> list[dict]:
        return [
            from_bytes(Calibration, p).model_dump(exclude={"window_end_ns"})
            for _, k, p in r.puts
            if k.endswith("/calibration")
        ]

    assert len(cal(at_once)) == BEDS and cal(at_once) == cal(sliced)
    kinds = lambda r: sorted(k for _, k, _ in r.puts if k != JOINT_KEY)  # noqa: E731
    assert kinds(at_once) == kinds(sliced)


def test_a_stopping_loop_decides_the_samples_still_waiting() -> None:
    """A distal sample newer than the newest proximal one waits for the next (up to
    `max_wait_ms`); a loop that stops before then decides it with what it has, so a
    session's last frame is not lost at a stop."""
    from schemas.batches import FLAG_CALIBRATED, SEGMENT
    from schemas.bundles import BundleWriter

    n, t0 = 24, 10**18
    t = t0 + np.arange(n, dtype=np.int64) * 8_333_333
    w = BundleWriter()
    for seg, dt in (("right_upper_arm", 0), ("right_forearm", 3_000_000)):  # 3 ms later
        x = SEGMENT.empty(n)
        x["t_ns"], x["quat"], x["flags"] = t + dt, [1.0, 0.0, 0.0, 0.0], FLAG_CALIBRATED
        w.add(SEGMENT, "bed-0", seg, x)
    puts: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    loop = Loop(Engine(KinematicsSettings(site="bench")), inbox, puts.extend,
                mono_ns=lambda: t0, wall_ns=lambda: t0)  # fmt: skip
    inbox.put(("segment", keys.data("bench", "segment", "0"), w.finish(), t0))
    loop.step(timeout_s=0)

    def samples() -> int:
        return sum(
            len(s.samples) for k, p in puts if k == JOINT_KEY for s in bundles.decode_streams(p)
        )

    assert samples() == n - 1  # the last distal sample waits for a newer proximal one
    loop.flush()
    assert samples() == n
