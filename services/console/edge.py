"""The console's Zenoh edge: `Bus`, the subscriptions feeding `ClinicState` and the operator
actions (calibrate, session start/stop, assignment) as the CLI tools do them, through `schemas`;
and the two background loops of service.py (the recorder watch, the health report).

Zenoh callbacks only decode and update the state (a few µs; a live bundle is only kept, read
when a page asks); queries block, so the web layer runs them in a worker thread. The site's live
data (hundreds of bundles a second at clinic scale) is subscribed only while a page watches
(`watch` / `unwatch`, and `linger_s` after the last page left, for a reload): a console nobody
looks at costs the pipeline nothing for it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TypeVar

from runtime.transport import ask, declare_publisher
from schemas import keys
from schemas.config import ClinicConfig
from schemas.errors import KinestreamError
from schemas.messages import (
    HEALTH_MESSAGES,
    Analytics,
    AssignmentReply,
    CalibrateRequest,
    Calibration,
    Message,
    SessionCommand,
    SessionEvent,
    UnitStatus,
    from_bytes,
)
from services.console.core import ClinicState, live_selectors
from services.console.settings import ConsoleSettings

M = TypeVar("M", bound=Message)

log = logging.getLogger("kinestream.console")


class Bus:
    """The console's Zenoh session: what it hears goes into `state`; what staff do goes out."""

    def __init__(self, session, *, site: str, state: ClinicState, linger_s: float = 10.0) -> None:
        self.session, self.site, self.state = session, site, state
        self.linger_s = linger_s
        self._subs: list = []
        self._live: list = []  # the live data's subscribers, while watched
        self._watchers = 0
        self._watch_lock = threading.Lock()
        self._linger: threading.Timer | None = None
        self._stop = threading.Event()
        self._refresh = threading.Thread(target=self._refresh_loop, daemon=True)

    # --- the live data, while a page watches ---
    def watch(self) -> None:
        """A page shows live data: follow it (subscribe if nobody did)."""
        with self._watch_lock:
            self._watchers += 1
            if self._linger is not None:
                self._linger.cancel()
                self._linger = None
            if self._live or self._stop.is_set():
                return
            now = time.monotonic
            st = self.state
            st.follow_live(True, now_s=now())
            for sel in live_selectors(self.site):
                self._live.append(
                    self.session.declare_subscriber(
                        sel,
                        lambda s: st.on_live(str(s.key_expr), s.payload.to_bytes(), now_s=now()),
                    )
                )

    def unwatch(self) -> None:
        """A page left; `linger_s` after the last one the live data is no longer subscribed."""
        with self._watch_lock:
            self._watchers = max(0, self._watchers - 1)
            if self._watchers or not self._live:
                return
            if self._linger is not None:
                self._linger.cancel()
            self._linger = threading.Timer(self.linger_s, self._drop_live)
            self._linger.daemon = True
            self._linger.start()

    @property
    def watched(self) -> bool:
        """Whether the live data is subscribed now."""
        return bool(self._live)

    def _drop_live(self) -> None:
        with self._watch_lock:
            if self._watchers:
                return
            self._linger = None
            live, self._live = self._live, []
            for s in live:
                s.undeclare()
            self.state.follow_live(False, now_s=time.monotonic())

    def start(self) -> None:
        site = self.site
        messages = {"analytics": Analytics, "calibration": Calibration, "event": SessionEvent}
        for leaf, model in messages.items():
            self._subs.append(
                self.session.declare_subscriber(
                    keys.bed_leaf_any(site, leaf), lambda s, m=model: self._message(s, m)
                )
            )
        self._subs.append(
            self.session.declare_subscriber(keys.unit_status(site, "*"), self._status)
        )
        self._subs.append(self.session.declare_subscriber(keys.health_any(site), self._health))
        # The assignment in force: fusion publishes it at start and after every change; one
        # read for what was published before the console subscribed.
        self._subs.append(
            self.session.declare_subscriber(keys.assignment_current(site), self._current)
        )
        self._refresh.start()

    def close(self) -> None:
        self._stop.set()
        with self._watch_lock:
            if self._linger is not None:
                self._linger.cancel()
            self._subs += self._live
            self._live = []
        for s in self._subs:
            s.undeclare()
        self._subs.clear()

    # --- what comes in ---
    def _decode(self, sample, model: type[M]) -> M | None:
        """The sample's message, or None after counting a decode error."""
        try:
            return from_bytes(model, sample.payload.to_bytes())
        except KinestreamError:
            self.state.count_decode_error()
            return None

    def _message(self, sample, model) -> None:
        msg = self._decode(sample, model)
        if msg is None:
            return
        if isinstance(msg, Analytics):
            self.state.on_analytics(msg)
        elif isinstance(msg, Calibration):
            self.state.on_calibration(msg)
        else:
            self.state.on_event(msg)

    def _status(self, sample) -> None:
        msg = self._decode(sample, UnitStatus)
        if msg is None:
            return
        self.state.on_unit_status(msg, now_s=time.monotonic())

    def _health(self, sample) -> None:
        try:
            parts = keys.parse(str(sample.key_expr))
            model = HEALTH_MESSAGES.get(parts["service"])
            msg = from_bytes(model, sample.payload.to_bytes()) if model else None
        except (KinestreamError, KeyError, ValueError):
            self.state.count_decode_error()
            return
        self.state.on_health(parts["service"], parts["instance"], msg, now_s=time.monotonic())

    def _current(self, sample) -> None:
        reply = self._decode(sample, AssignmentReply)
        if reply is None:
            return
        self._follow(reply)
        self._heard_current = True

    def _follow(self, reply: AssignmentReply) -> bool:
        """Take the assignment in force from a reply or a publication of fusion's."""
        c = reply.config
        if not reply.ok or c is None or c.site != self.site:
            return False
        if c != self.state.config:
            self.state.set_config(c)
        return True

    _heard_current = False

    def _refresh_loop(self) -> None:
        """Read the assignment once fusion answers (it may start after the console)."""
        try:
            while not self._stop.is_set() and not self._heard_current:
                if any(self._follow(r) for r in self.assignment(timeout_s=3.0)):
                    return
                self._stop.wait(1.0)
        except Exception:  # the session closing under a query at exit
            if not self._stop.is_set():
                raise

    # --- what staff do ---
    def calibrate(self, bed: str, *, duration_s: float = 2.0, timeout_s: float = 10.0) -> dict:
        """As `kinestream calibrate --bed`: the Calibration, or why there is none."""
        req = CalibrateRequest(duration_s=duration_s, timeout_s=timeout_s)
        key = keys.bed_calibrate(self.site, bed)
        self.state.set_calibrating(bed, True)
        try:
            for reply in ask(self.session, key, payload=req.to_bytes(), timeout_s=timeout_s + 2.0):
                if reply.ok is None:
                    return {"ok": False, "reason": reply.err.payload.to_string()}
                msg = from_bytes(Calibration, reply.ok.payload.to_bytes())
                self.state.on_calibration(msg)
                return msg.model_dump(mode="json")
        finally:
            self.state.set_calibrating(bed, False)
        return {
            "ok": False,
            "unanswered": True,
            "reason": f"no fusion worker answered within {timeout_s:g} s "
            "(is fusion running and the bed assigned?)",
        }

    def command(self, bed: str, action: str) -> None:
        """Start or stop the bed's session (the recorder and kinematics listen)."""
        self.session.put(
            keys.session_command(self.site, bed), SessionCommand(action=action).to_bytes()
        )

    def assignment(
        self, config: ClinicConfig | None = None, *, timeout_s: float = 5.0
    ) -> list[AssignmentReply]:
        """As `kinestream assign [--set]`: every fusion worker's reply (empty: nobody). A new
        assignment goes to the set queryable (operators only, by the ACL), a read to the
        read-only one."""
        payload = config.model_dump_json().encode() if config is not None else None
        key = keys.assignment(self.site) if config is None else keys.assignment_set(self.site)
        replies: list[AssignmentReply] = []
        for reply in ask(self.session, key, payload=payload, timeout_s=timeout_s, every=True):
            if reply.ok is None:
                replies.append(AssignmentReply(ok=False, reason=reply.err.payload.to_string()))
                continue
            try:
                replies.append(from_bytes(AssignmentReply, reply.ok.payload.to_bytes()))
            except KinestreamError as err:
                replies.append(AssignmentReply(ok=False, reason=str(err)))
        if config is not None and replies and all(r.ok for r in replies):
            self.state.set_config(next((r.config for r in replies if r.config), config))
        return replies


def watch_recorder(console, stop: threading.Event) -> None:
    """Which bed is recording, from the recorder's open files, every 2 s."""
    while True:
        try:
            console.state.on_open_sessions(console.recordings.open_sessions(console.state.beds()))
        except OSError as err:
            log.warning("cannot read the recordings: %s", err)
        if stop.wait(2.0):
            return


def report_health(console, session, settings: ConsoleSettings, *, stop: threading.Event) -> None:
    """The console's health every `health_interval_s`, like every service's (`kinestream
    status`)."""
    instance = settings.instance
    pub = declare_publisher(session, keys.health(settings.site, "console", instance))
    try:
        while not stop.wait(settings.health_interval_s):
            info = session.info
            h = console.stats.health(
                console.state,
                instance=instance,
                now_s=time.monotonic(),
                t_ns=time.time_ns(),
                zenoh_routers=len(list(info.routers_zid())),
                zenoh_peers=len(list(info.peers_zid())),
            )
            pub.put(h.to_bytes())
    except Exception:  # the session closing under it at exit
        if not stop.is_set():
            raise
    finally:
        pub.undeclare()
