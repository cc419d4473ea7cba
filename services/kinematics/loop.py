"""The kinematics loop without Zenoh: messages from a queue to the `Engine`, outputs to `put`.

Anyone on the bus can put anything on the subscribed keys: each handler is guarded, so no
payload stops the loop; what a handler could not take is counted (health `rejected`, reason
`error`) and the next message goes on as if it had never been sent.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable

from services.kinematics.engine import Engine, Out

log = logging.getLogger("kinestream.kinematics")

TICK_S = 0.05  # timeouts and periodic work run at least this often
PROCESS_S = 0.02  # under load, joint angles are computed at least this often
MAX_DRAIN = 256  # messages taken per step at most (ticks stay timely under a backlog)
DERIVE_S = 0.005  # derived work per step at most, after its first piece, while nothing waits


class Loop:
    """The service's loop without Zenoh: messages (kind, key, payload) from `inbox`, outputs
    to `put`. Joint angles are computed as soon as the inbox is empty (event-driven: an idle
    service answers each fusion bundle at once), under load at least every `PROCESS_S`, so a
    backlog goes through as a few large rounds; `tick` work every `TICK_S`. Derived work
    (`Engine.derive`: functional calibration, live analytics) fills the time between: a piece
    per step at least, more while no message waits, `DERIVE_S` at most.

    A big clinic's rounds (more than `gather_above_streams` streams in the latest) are
    `round_period_ms` apart or more: a round's cost is mostly per (bed, segment) stream,
    whatever its samples, so two fusion passes in one round cost little more than one (the
    angles are the same, bit for bit). A bundle that comes a period or more after the last
    round goes at once, with those held; one that comes sooner is held for the next, at most
    a period (so a round starts as a pass comes in: its newest bundle does not wait, the
    others about one pass).

    `mono_ns` the monotonic clock of every timeout and idle time (injected: tests never
    sleep; a wall clock step must not end a session); `wall_ns` the clock of the edge's
    receive times (the `Inbox` stamps each message): how long the oldest message of a step
    waited is the backlog that sheds live analytics (`behind`)."""

    def __init__(
        self,
        engine: Engine,
        inbox: queue.SimpleQueue,
        put: Callable[[Out], None],
        *,
        mono_ns: Callable[[], int] = time.monotonic_ns,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.engine = engine
        self.inbox = inbox
        self.put = put
        self.mono_ns = mono_ns
        self.wall_ns = wall_ns
        self.dropped = 0  # messages the edge's bounded inbox refused (set by the edge)
        self.waited_ns = 0  # the longest wait in the inbox of a message taken since the tick
        self.rounds = 0  # joint-angle rounds computed (`process` calls)
        self._fresh = False  # segments in since the last `process`
        self._last_process = self._next_tick = mono_ns()
        self._logged: set[str] = set()
        s = engine.settings
        self._period_ns = int(s.round_period_ms * 1e6)
        self._held: list[bytes] = []  # segment bundles of the round being gathered
        self._held_since = 0  # when its first was taken

    @property
    def gathering(self) -> bool:
        """Rounds gather bundles (see the class): the latest round was a big clinic's."""
        return self._period_ns > 0 and (
            self.engine.round_streams > self.engine.settings.gather_above_streams
        )

    def due_ns(self) -> int:
        """The monotonic time of the next work due without input: the gathered round or the
        tick (a driver on a virtual clock steps the loop then)."""
        if not self._held:
            return self._next_tick
        return min(self._next_tick, self._held_since + self._period_ns)

    def _round_left_ns(self, now_ns: int) -> int:
        """How long the gathered round may still wait without a new bundle."""
        return max(0, self._held_since + self._period_ns - now_ns)

    def step(self, timeout_s: float = TICK_S) -> None:
        """Take what is queued (waiting at most `timeout_s` for a first message, less while a
        round is gathered; at most `MAX_DRAIN`), compute and tick when due. A run of segment
        bundles goes to the engine at once (each bed's samples joined: a backlog costs less
        per bundle)."""
        if self.engine.derived_waiting:
            timeout_s = 0.0  # (what is waiting is taken, then more derived work)
        elif self._held:
            timeout_s = min(timeout_s, self._round_left_ns(self.mono_ns()) / 1e9)
        try:
            msgs = [self.inbox.get(timeout=timeout_s) if timeout_s > 0 else self.inbox.get_nowait()]
        except queue.Empty:
            msgs = []
        while msgs and len(msgs) < MAX_DRAIN:
            try:
                msgs.append(self.inbox.get_nowait())
            except queue.Empty:
                break
        now = self.mono_ns()
        if msgs and len(msgs[0]) > 3:  # the edge's receive time: the oldest taken is first
            # (a wall clock step forward reads as one long wait: one period shed at most)
            self.waited_ns = max(self.waited_ns, self.wall_ns() - msgs[0][3])
        took = False
        for kind, key, payload, *_ in msgs:  # (the edge's Inbox adds a receive time)
            if kind == "segment":
                if not self._held:
                    self._held_since = now
                self._held.append(payload)
                took = True
                continue
            self._push_held(now)  # in arrival order
            self.handle(kind, key, payload, now_ns=now)
        round_due = False
        if self._held and (
            not self.gathering
            or len(self._held) >= MAX_DRAIN
            or (took and now - self._last_process >= self._period_ns)
            or self._round_left_ns(now) == 0
        ):
            round_due = self.gathering
            self._push_held(now)
        if self._fresh and (
            round_due or self.inbox.empty() or now - self._last_process >= PROCESS_S * 1e9
        ):
            self._process(now)
        if now >= self._next_tick:
            self._next_tick = now + int(TICK_S * 1e9)
            e = self.engine
            e.queue_dropped = self.dropped
            s = e.settings
            # Behind: messages waiting (a backlog in count) or the oldest taken since the last
            # tick waited too long (fusion sends one bundle per pass, so a backlog of seconds
            # is a few hundred messages): live analytics (derived) wait, counted as shed.
            behind = (
                self.inbox.qsize() > s.shed_analytics_above
                or self.waited_ns > s.shed_analytics_after_ms * 1e6
            )
            self.waited_ns = 0
            self._guarded("tick", lambda: self.put(e.tick(now_ns=now, behind=behind)))
        self._derive()

    def _derive(self) -> None:
        """Derived work in the loop's spare time: one piece (it always progresses), then more
        until a message waits, a gathered round is due or `DERIVE_S` has passed."""
        e = self.engine
        end = self.mono_ns() + int(DERIVE_S * 1e9)
        while e.derived_waiting:
            self._guarded("derive", lambda: self.put(e.derive()))
            now = self.mono_ns()
            if (
                not self.inbox.empty()
                or now >= end
                or (self._held and self._round_left_ns(now) == 0)
            ):
                return

    def flush(self) -> None:
        """Compute what is gathered or pushed now, every sample still waiting decided, and
        the derived work (the service stopping)."""
        now = self.mono_ns()
        self._push_held(now)
        self._fresh = False

        def last_round() -> None:
            out = self.engine.flush(now_ns=now)
            self.rounds += bool(out)
            self.put(out)

        self._guarded("process", last_round)
        while self.engine.derived_waiting:
            self._guarded("derive", lambda: self.put(self.engine.derive()))

    def _push_held(self, now_ns: int) -> None:
        if self._held:
            held, self._held = self._held, []
            self._segments(held, now_ns=now_ns)

    def _process(self, now_ns: int) -> None:
        self._fresh = False
        self._last_process = now_ns
        self.rounds += 1
        self._guarded("process", lambda: self.put(self.engine.process(now_ns=now_ns)))

    def _segments(self, payloads: list[bytes], *, now_ns: int) -> None:
        if not payloads:
            return
        self._fresh = True
        e = self.engine
        if len(payloads) > 1:
            try:
                e.on_segment_bundles(payloads, now_ns=now_ns)
                return
            except Exception:  # one of them: each on its own below, guarded and counted
                pass  # (a sample taken twice is not newer: the aligner drops it)
        for p in payloads:
            self._guarded("segment", lambda p=p: e.on_segments(p, now_ns=now_ns))

    def handle(self, kind: str, key: str, payload: bytes, *, now_ns: int) -> None:
        e = self.engine
        if kind == "segment":
            self._segments([payload], now_ns=now_ns)
        elif kind == "calibration":
            self._guarded("calibration", lambda: e.on_calibration(key, payload, now_ns=now_ns))
        elif kind == "command":
            self._guarded("command", lambda: self.put(e.on_command(key, payload, now_ns=now_ns)))

    def _guarded(self, what: str, fn: Callable[[], object]) -> None:
        """Run one handler; an exception is counted (`rejected["error"]`) and logged once per
        handler with its traceback, never fatal."""
        try:
            fn()
        except Exception:
            self.engine.refuse("error")
            if what not in self._logged:
                self._logged.add(what)
                log.exception("kinematics %s handler failed (counted; the loop goes on)", what)
