"""Past capacity kinematics sheds live analytics (derived work) first, counts what it shed and
keeps the joint angles exact (issue 9 item 3). Behind = the inbox holds a backlog in count
(`shed_analytics_above`) or in time: a message taken after waiting longer than
`shed_analytics_after_ms` (the edge stamps each message's receive time; fusion sends one
bundle per pass, so seconds of backlog are only a few hundred messages)."""

from __future__ import annotations

import itertools
import queue
from functools import cache

import numpy as np
import pytest

from benchmarks.kinematics import mix_messages
from schemas import keys
from schemas.messages import Analytics, KinematicsHealth, SessionCommand, from_bytes
from services.kinematics.engine import Engine
from services.kinematics.loop import Loop
from services.kinematics.settings import KinematicsSettings

BEDS = 3
JOINT_KEY = keys.data("bench", "joint", "0")


@cache
def _messages() -> tuple:
    """3 beds x 2 segments at 120 Hz for 4 s, one bundle per 20 ms pass, static calibrations
    first; then a stop command for each bed (its session summary)."""
    msgs, _ = mix_messages(BEDS, 20.0, 4.0)
    end = msgs[-1][0] + 1
    stop = SessionCommand(action="stop").to_bytes()
    msgs += [
        (end, ("command", keys.session_command("bench", f"bed-{b}"), stop)) for b in range(BEDS)
    ]
    return tuple(msgs)


def _run(late_ms, **settings) -> tuple[list, Engine]:
    """Every message through the loop, each taken `late_ms(i)` ms after the edge stamped it
    (i its index); returns what the loop put and the engine."""
    msgs = _messages()
    clock = [msgs[0][0]]
    late = [0]
    out: list = []
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    eng = Engine(KinematicsSettings(site="bench", **settings))
    loop = Loop(
        eng, inbox, out.extend, mono_ns=lambda: clock[0], wall_ns=lambda: clock[0] + late[0]
    )
    for i, (now, item) in enumerate(msgs):
        clock[0] = now
        late[0] = int(late_ms(i) * 1e6)
        inbox.put((*item, now))
        loop.step(timeout_s=0)
    return out, eng


def _live(out: list) -> list[Analytics]:
    """The analytics messages put (the last BEDS are the stop summaries)."""
    return [from_bytes(Analytics, p) for k, p in out if k.endswith("/analytics")]


def _joints(out: list) -> bytes:
    return b"".join(p for k, p in out if k == JOINT_KEY)


def test_analytics_are_shed_while_behind_and_the_angles_are_exact() -> None:
    on_time, e0 = _run(lambda i: 0)
    behind, e1 = _run(lambda i: 500)  # every message waited 0.5 s (> 100 ms)
    live0, live1 = _live(on_time)[:-BEDS], _live(behind)[:-BEDS]
    per_bed = {b: [a.t_ns for a in live0 if a.bed == b] for b in {a.bed for a in live0}}
    assert len(per_bed) == BEDS and all(len(t) in (3, 4) for t in per_bed.values())  # 4 s
    assert all(min(np.diff(t)) >= 0.95e9 for t in per_bed.values())  # one a period at most
    assert e0.analytics_shed == 0
    assert live1 == []  # nothing live while behind ...
    assert e1.analytics_shed == len(live0)  # ... and each snapshot not sent is counted
    h = from_bytes(KinematicsHealth, e1.health(0))
    assert h.analytics_shed == len(live0)
    # The lossless work is the same: every joint angle, bit for bit, and the session summary
    # (analytics kept up to date, only not published live).
    assert _joints(behind) == _joints(on_time) and len(_joints(on_time)) > 0
    assert sum(b.angles_out for b in e1.beds.values()) == BEDS * 4 * 120
    assert _live(behind)[-BEDS:] == _live(on_time)[-BEDS:]
    assert all(a.motions[0].repetitions for a in _live(behind)[-BEDS:])


@cache
def _on_time_live() -> int:
    return len(_live(_run(lambda i: 0)[0]))


@pytest.mark.parametrize("late_ms", [50, 99])
def test_a_short_wait_sheds_nothing(late_ms: float) -> None:
    out, eng = _run(lambda i: late_ms)
    assert eng.analytics_shed == 0 and len(_live(out)) == _on_time_live() > 3 * BEDS


def test_beds_that_start_together_spread_their_analytics_over_the_period() -> None:
    """After the first (at once), each bed's live analytics come on its own phase of the
    period: 250 beds are at most 19 snapshots in a 50 ms tick, not 250 in one."""
    period_ns = 10**9
    phases = np.array([Engine._phase(f"bed-{i}", period_ns) for i in range(250)])
    assert phases.min() >= 0 and phases.max() < period_ns
    assert np.bincount(phases // (period_ns // 20), minlength=20).max() == 19
    # Through the engine: the second snapshots of the beds in different ticks.
    out, _ = _run(lambda i: 0)
    second = [[a.t_ns for a in _live(out) if a.bed == f"bed-{b}"][1] for b in range(BEDS)]
    # (their phases 375, 90 and 555 ms: without them, all three within the 8 ms of a frame)
    assert min(abs(a - b) for a, b in itertools.combinations(second, 2)) > 100e6


def test_analytics_resume_once_caught_up_and_the_threshold_is_a_setting() -> None:
    n = len(_messages())
    out, eng = _run(lambda i: 300 if i < n // 2 else 0)
    live = _live(out)[:-BEDS]
    assert eng.analytics_shed > 0 and live  # shed in the first half, published in the second
    assert min(a.t_ns for a in live) > _messages()[n // 2][0] - 10**9
    # A larger threshold: the same waits shed nothing.
    out, eng = _run(lambda i: 300 if i < n // 2 else 0, shed_analytics_after_ms=1000)
    assert eng.analytics_shed == 0 and len(_live(out)) == _on_time_live()


def test_analytics_still_waiting_from_the_last_period_are_shed_once_counted() -> None:
    """A bed's live analytics wait in the derived queue (`Engine.derive`); if the next period
    comes before they ran, that period's are not queued twice but counted as shed."""
    data = _messages()[:-BEDS]  # not the stops
    eng = Engine(KinematicsSettings(site="bench", analytics_period_s=1.0))

    def feed(msgs) -> None:
        for now, (kind, key, payload) in msgs:
            if kind == "calibration":
                eng.on_calibration(key, payload, now_ns=now)
            else:
                eng.on_segments(payload, now_ns=now)
        eng.process(now_ns=0)

    half = len(data) // 2
    feed(data[:half])
    eng.derive_all()  # (the calibrators' digests)
    eng.tick(now_ns=0)  # every bed's first analytics queued, not run
    assert eng.derived_waiting == BEDS and eng.analytics_shed == 0
    feed(data[half:])
    eng.tick(now_ns=3 * 10**9)  # a period and more later, new samples: the first still wait
    assert eng.derived_waiting >= BEDS and eng.analytics_shed == BEDS  # one joint a bed
    h = from_bytes(KinematicsHealth, eng.health(0))
    assert h.derived_waiting == eng.derived_waiting and h.analytics_shed == BEDS
    out = eng.derive_all()
    assert len([k for k, _ in out if k.endswith("/analytics")]) == BEDS and not eng.derived_waiting
