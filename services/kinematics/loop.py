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


class Loop:
    """The service's loop without Zenoh: messages (kind, key, payload) from `inbox`, outputs
    to `put`. Joint angles are computed as soon as the inbox is empty (event-driven: an idle
    service answers each fusion bundle at once), under load at least every `PROCESS_S`, so a
    backlog goes through as a few large rounds; `tick` work every `TICK_S`.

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
        self._fresh = False  # segments in since the last `process`
        self._last_process = self._next_tick = mono_ns()
        self._logged: set[str] = set()

    def step(self, timeout_s: float = TICK_S) -> None:
        """Take what is queued (waiting at most `timeout_s` for a first message; at most
        `MAX_DRAIN`), compute and tick when due. A run of segment bundles goes to the engine
        at once (each bed's samples joined: a backlog costs less per bundle)."""
        try:
            msgs = [self.inbox.get(timeout=timeout_s)]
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
        run: list[bytes] = []
        for kind, key, payload, *_ in msgs:  # (the edge's Inbox adds a receive time)
            if kind == "segment":
                run.append(payload)
                continue
            self._segments(run, now_ns=now)
            run = []
            self.handle(kind, key, payload, now_ns=now)
        self._segments(run, now_ns=now)
        if self._fresh and (self.inbox.empty() or now - self._last_process >= PROCESS_S * 1e9):
            self._fresh = False
            self._last_process = now
            self._guarded("process", lambda: self.put(self.engine.process(now_ns=now)))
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
