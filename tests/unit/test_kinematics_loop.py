"""The kinematics loop's rounds (issue 9): an idle service computes each fusion bundle at once;
once a round carried more than `gather_above_streams` streams (a big clinic), a round gathers
the bundles of `gather_ms`, so the per-stream cost of a round is paid once for several passes.
The joint angles are the same bit for bit; no sample waits more than `gather_ms` longer."""

from __future__ import annotations

import queue
from functools import cache

import numpy as np

from benchmarks.kinematics import mix_messages
from schemas import bundles, keys
from services.kinematics.engine import Engine
from services.kinematics.loop import Loop
from services.kinematics.settings import KinematicsSettings

BEDS = 4  # x 2 segments: 8 streams a round
PASS_MS = 20.0
JOINT_KEY = keys.data("bench", "joint", "0")


@cache
def _messages() -> tuple:
    msgs, _ = mix_messages(BEDS, PASS_MS, 3.0)
    return tuple(msgs)


class _Run:
    """Every message through the loop on a virtual clock, stepped at each arrival and at the
    loop's own wake-ups (`due_ns`), as the service's `step` timeouts would; what was put,
    with the clock at the put."""

    def __init__(self, *, wall_offset_ns: int = 0, **settings) -> None:
        msgs = _messages()
        self.clock = [msgs[0][0]]
        self.puts: list[tuple[int, str, bytes]] = []
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        eng = Engine(KinematicsSettings(site="bench", **settings))
        self.loop = loop = Loop(
            eng,
            inbox,
            self._put,
            mono_ns=lambda: self.clock[0],
            wall_ns=lambda: self.clock[0] + wall_offset_ns,
        )
        self.segments = 0
        for now, item in msgs:
            while (due := loop.due_ns()) < now:
                self.clock[0] = max(self.clock[0], due)
                loop.step(timeout_s=0)
            self.clock[0] = now
            inbox.put((*item, now))  # stamped before any step of the wall clock
            self.segments += item[0] == "segment"
            loop.step(timeout_s=0)
        self.held_at_end = len(loop._held)
        loop.flush()
        self.engine = eng

    def _put(self, out) -> None:
        self.puts += [(self.clock[0], k, p) for k, p in out]

    def joints(self) -> dict[tuple[str, str], np.ndarray]:
        """(bed, joint) -> every joint sample put, in order."""
        out: dict[tuple[str, str], list[np.ndarray]] = {}
        for _, k, p in self.puts:
            if k == JOINT_KEY:
                for s in bundles.decode(p):
                    out.setdefault((s.owner, s.name), []).append(s.samples)
        return {k: np.concatenate(v) for k, v in out.items()}

    def waits_ms(self) -> np.ndarray:
        """Per joint sample: the clock at its put minus its own time (the sample entered the
        loop with the first pass at or after it: up to PASS_MS of this is the pass)."""
        w = [
            (at - s.samples["t_ns"]) / 1e6
            for at, k, p in self.puts
            if k == JOINT_KEY
            for s in bundles.decode(p)
        ]
        return np.concatenate(w)


def test_a_small_clinic_computes_each_bundle_at_once() -> None:
    run = _Run()  # 8 streams a round, under the default 100
    assert not run.loop.gathering and run.held_at_end == 0
    assert run.loop.rounds == run.segments  # one round per fusion bundle
    assert run.waits_ms().max() <= PASS_MS  # put in the step that took it


def test_a_big_clinic_gathers_rounds_and_the_angles_are_the_same_bit_for_bit() -> None:
    each = _Run(gather_ms=0, gather_above_streams=4)  # never gathered
    gathered = _Run(gather_ms=30, gather_above_streams=4)
    assert gathered.loop.gathering and not each.loop.gathering
    assert each.loop.rounds == each.segments
    # Passes 20 ms apart, rounds of 30 ms: two passes a round, after the first round alone.
    assert gathered.loop.rounds == 1 + (gathered.segments - 1 + 1) // 2
    a, b = each.joints(), gathered.joints()
    assert sorted(a) == sorted(b) == [(f"bed-{i}", "right_elbow") for i in range(BEDS)]
    for k in a:
        assert len(a[k]) == 3 * 120 and a[k].tobytes() == b[k].tobytes()
    assert (
        sum(x.angles_out for x in gathered.engine.beds.values()) == BEDS * 3 * 120
    )  # every frame's angles, none held back
    # No sample waited longer than the pass plus the gathering; most waited more than alone.
    w_each, w = each.waits_ms(), gathered.waits_ms()
    assert w_each.max() <= PASS_MS < w.max() <= PASS_MS + 30
    # Functional calibration and live analytics come out alike (ticks at the same times).
    kinds = lambda r: sorted(k for _, k, _ in r.puts if k != JOINT_KEY)  # noqa: E731
    assert kinds(each) == kinds(gathered)


def test_the_round_is_bounded_by_the_monotonic_clock_whatever_the_wall_clock() -> None:
    """The wall clock stepped an hour back after the edge stamped the bundles: a gathered
    round still goes out `gather_ms` after it was taken; an hour ahead: at once."""
    back = _Run(gather_ms=30, gather_above_streams=4, wall_offset_ns=-3600 * 10**9)
    assert back.waits_ms().max() <= PASS_MS + 30
    assert back.loop.rounds == 1 + back.segments // 2
    ahead = _Run(gather_ms=30, gather_above_streams=4, wall_offset_ns=3600 * 10**9)
    assert ahead.loop.rounds == ahead.segments and ahead.waits_ms().max() <= PASS_MS


def test_a_stopping_loop_computes_the_round_it_gathered() -> None:
    msgs = _messages()
    clock = [msgs[0][0]]
    out: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    settings = KinematicsSettings(site="bench", gather_ms=30, gather_above_streams=4)
    loop = Loop(Engine(settings), inbox, out.extend, mono_ns=lambda: clock[0], wall_ns=lambda: 0)
    segs = [(now, item) for now, item in msgs if item[0] == "segment"]
    for now, item in [m for m in msgs if m[1][0] != "segment"] + segs[:3]:
        clock[0] = now
        inbox.put((*item, 0))
        loop.step(timeout_s=0)
    # The first bundle at once (no round yet), the next two held (within 30 ms)
    assert loop.rounds == 1 and len(loop._held) == 2
    n = sum(b.angles_out for b in loop.engine.beds.values())
    loop.flush()
    assert loop.rounds == 2 and not loop._held
    assert sum(b.angles_out for b in loop.engine.beds.values()) > n
    assert [k for k, _ in out].count(JOINT_KEY) == 2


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
            clock[0] += 60_000_000  # each step's round is due (60 ms > 30 ms)
        loop.flush()
        assert eng.rejected["command"] == len(segs)
        assert sum(b.angles_out for b in eng.beds.values()) == BEDS * 3 * 120
        results.append(b"".join(p for k, p in out if k == JOINT_KEY))
    assert results[0] == results[1] and results[0]
