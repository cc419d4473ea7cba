"""Running a service: `run_service` for every `app.py`, and the edge toolkit of every `service.py`.

A service is a typed `main(conf, settings, *, stop) -> int`: `conf` the zenoh.Config, `settings`
its pydantic-settings model, `stop` an event SIGINT/SIGTERM set. Its edge uses three pieces:
`Inbox` (Zenoh callbacks only append, bounded and counted), `Publishers` (one cached
publisher per key with its stream kind's congestion policy) and `Periodic` (health, ticks),
plus `Faults` (a handler that raises is counted and logged, never fatal).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

from runtime.cli import flags, setup_logging, stop_on_signals, zenoh_settings
from runtime.settings import ServiceSettings, load_settings
from runtime.transport import declare_publisher, zenoh_config

S = TypeVar("S", bound=ServiceSettings)
# main(conf: zenoh.Config, settings: S, *, stop: threading.Event) -> exit code (None: 0)
ServiceMain = Callable[..., "int | None"]
_AUTOGROUP = Path("/proc/self/autogroup")  # Linux's per-session CPU group (yield_cpu)


def run_service(
    args: argparse.Namespace,
    settings_cls: type[S],
    main: ServiceMain,
    *,
    names: Iterable[str] = (),
    grace_s: float = 5.0,
    **values: Any,
) -> int:
    """What every `app.run` does: logging, settings (the flags `names` > environment > clinic
    file > defaults; `values` are more settings by name, None ignored), the Zenoh config of the
    common flags, the stop event (from here a signal stops the process within `grace_s`), then
    `main(conf, settings, stop=stop)`; returns its exit code (None: 0)."""
    setup_logging(args)
    settings = load_settings(
        settings_cls, config=getattr(args, "config", None), **flags(args, *names), **values
    )
    yield_cpu(settings.cpu_nice)
    conf = zenoh_config(zenoh_settings(args))
    stop = stop_on_signals(grace_s=grace_s)
    return int(main(conf, settings, stop=stop) or 0)


def yield_cpu(nice: int) -> None:
    """Lower this process's CPU priority to `nice` (0: leave it): the sinks (recorder, console,
    archive) yield to the live path (ingest, fusion, kinematics) when the cores are busy, and
    catch up from their queues. Every thread so far gets it (Linux's nice is per thread; later
    threads inherit it). Where Linux groups processes by session (autogroup, the default on
    most distributions) a nice value counts only within the group, and `kinestream run` starts
    each service in a session of its own: the group gets it too, but only if this process
    leads its session (a service started from a shell must not slow the shell's programs)."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    for tid in os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else [0]:
        with contextlib.suppress(OSError):  # (a thread that just ended)
            prio = os.getpriority(os.PRIO_PROCESS, int(tid))
            os.setpriority(os.PRIO_PROCESS, int(tid), max(prio, nice))
    if os.getsid(0) == os.getpid() and _AUTOGROUP.exists():
        with contextlib.suppress(OSError):
            _AUTOGROUP.write_text(str(nice))


def tune_gc() -> None:
    """Once a service is set up, before its loop: freeze the start-up heap out of the cyclic
    collector and collect young objects less often. Every round of a busy service allocates
    thousands of short-lived containers; with the default thresholds a full collection over
    every bed's state came every few seconds and held the loop for tens of ms (latency)."""
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 10)


class Inbox:
    """Samples from Zenoh callbacks, taken by one loop thread, so the core needs no locks and
    Zenoh's threads never wait on it. Items are (tag, key, payload, receive ns); at most `limit`
    wait (bounded: a stalled consumer must not exhaust memory), the rest are counted in
    `dropped`. After `close` callbacks take nothing (not counted: the service is stopping).

    The loop waits on a `threading.Event`, never in `SimpleQueue.get(timeout=...)`: in CPython
    3.11 a signal handled while that waits, once the timeout has passed, makes its next wait
    endless (the timeout recomputed goes negative). The stop signal is such a signal: services
    went on waiting for input that would never come until their watchdog ended them (the
    recorder's files then without their footers)."""

    def __init__(self, limit: int, *, wall_ns: Callable[[], int] = time.time_ns) -> None:
        self.limit = limit
        self.dropped = 0
        self._q: queue.SimpleQueue[tuple[Any, str, bytes, int]] = queue.SimpleQueue()
        self._ready = threading.Event()  # set by every put; cleared by a waiting loop
        self._closed = False
        self._wall_ns = wall_ns

    def callback(self, tag: Any = None) -> Callable[[Any], None]:
        """A Zenoh subscriber callback appending its samples with `tag`."""
        q, ready, wall_ns = self._q, self._ready, self._wall_ns

        def on_sample(sample: Any) -> None:
            if self._closed:
                return
            if q.qsize() >= self.limit:
                self.dropped += 1
                return
            q.put((tag, str(sample.key_expr), sample.payload.to_bytes(), wall_ns()))
            if not ready.is_set():  # (the waiter clears it, then looks again: nothing missed)
                ready.set()

        return on_sample

    def put(self, item: tuple) -> None:
        self._q.put(item)
        self._ready.set()

    def get(self, timeout: float | None = None) -> tuple:
        """The next item, waiting up to `timeout` s (None: until one comes; queue.Empty if
        none came)."""
        q = self._q
        try:
            return q.get_nowait()
        except queue.Empty:
            if timeout is not None and timeout <= 0:
                raise
        self._ready.clear()
        try:  # one put between the first look and the clear
            return q.get_nowait()
        except queue.Empty:
            self._ready.wait(timeout)
        return q.get_nowait()  # (queue.Empty if none came)

    def get_nowait(self) -> tuple:
        return self._q.get_nowait()

    def take(self, most: int, *, timeout_s: float = 0.0) -> list[tuple]:
        """Up to `most` items: waits up to `timeout_s` for the first, not for the others."""
        try:
            out = [self.get(timeout=timeout_s)]
        except queue.Empty:
            return []
        while len(out) < most:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                break
        return out

    def qsize(self) -> int:
        return self._q.qsize()

    def empty(self) -> bool:
        return self._q.empty()

    def close(self) -> None:
        self._closed = True


class Publishers:
    """One publisher per key, declared on first use and kept (at most `max_keys`: keys may come
    from the data, e.g. a unit's status), each with its stream kind's congestion policy
    (`runtime.transport.declare_publisher`) unless `congestion` names one for all
    (a zenoh.CongestionControl). A failed put is counted in `errors` and logged, never raised."""

    def __init__(
        self,
        session: Any,
        *,
        congestion: Any = None,
        max_keys: int = 65_536,
        log: logging.Logger | None = None,
    ) -> None:
        self.session = session
        self.congestion = congestion
        self.max_keys = max_keys
        self.errors = 0
        self._log = log or logging.getLogger("kinestream")
        self._pubs: dict[str, Any] = {}

    def _declare(self, key: str) -> Any:
        if len(self._pubs) >= self.max_keys:
            self.close()
        if self.congestion is None:
            pub = declare_publisher(self.session, key)
        else:
            pub = self.session.declare_publisher(key, congestion_control=self.congestion)
        self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> bool:
        try:
            pub = self._pubs.get(key) or self._declare(key)
            pub.put(payload)
        except Exception as err:
            self.errors += 1
            self._log.warning("publish on %s failed: %s", key, err)
            return False
        return True

    def put_all(self, out: Iterable[tuple[str, bytes]]) -> None:
        for key, payload in out:
            self.put(key, payload)

    def close(self) -> None:
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):  # a closing session: nothing left to release
                pub.undeclare()
        self._pubs.clear()


class Periodic:
    """Work due every `period_s` of the monotonic clock `now` values given to `due`, first
    at `start + period_s` (start None: due at once)."""

    def __init__(self, period_s: float, *, start: float | None = None) -> None:
        self.period_s = period_s
        self.next = -float("inf") if start is None else start + period_s

    def due(self, now: float) -> bool:
        if now < self.next:
            return False
        # Keep the cadence; behind by more than a period, the next is a period from now.
        nxt = self.next + self.period_s
        self.next = nxt if nxt > now else now + self.period_s
        return True

    def wait_s(self, now: float, *, most: float) -> float:
        """How long a loop may sleep before this is due (at most `most`)."""
        return min(most, max(0.0, self.next - now))


class Faults:
    """Runs handlers so that an exception is counted and logged (the first `first` of each
    handler, then every 1000th), never raised: no payload on any key may stop a service."""

    def __init__(self, log: logging.Logger, *, first: int = 10) -> None:
        self.log = log
        self.first = first
        self.counts: dict[str, int] = {}

    def call(self, what: str, fn: Callable[..., Any], *args: Any, about: str = "") -> bool:
        """`fn(*args)`; False if it raised. `what` names the handler (a few, fixed: they are
        counted apart), `about` what it was given (logged only, e.g. the key)."""
        try:
            fn(*args)
        except Exception:
            n = self.counts[what] = self.counts.get(what, 0) + 1
            if n <= self.first or n % 1000 == 0:
                on = f" on {about}" if about else ""
                self.log.exception("%s%s failed (%d so far; the service goes on)", what, on, n)
            return False
        return True

    @property
    def total(self) -> int:
        return sum(self.counts.values())
