"""The fusion edge's handlers, run on the service's one loop thread (service.py): the Zenoh
declarations that follow the assignment, the control plane's queries answered (control.py holds
what they mean), the engine's outbox published, health reported and state saved (state.py)."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

from runtime.service import Faults, Inbox, Publishers
from schemas import keys
from services.fusion import control
from services.fusion.engine import CalibrationOut, FusionEngine
from services.fusion.outputs import publications
from services.fusion.settings import FusionSettings
from services.fusion.state import Store


class Edge:
    """One worker's Zenoh side around its engine; made, it has declared the assignment's two
    queryables and the raw-data subscriber (per bed: `follow_assignment`). Callbacks only
    enqueue into `inbox` (data tagged "data", a session command ("cmd", bed), a query
    ((what, bed), None, query, 0)); `handle` takes one such item on the loop thread."""

    def __init__(
        self,
        session: Any,
        engine: FusionEngine,
        store: Store,
        settings: FusionSettings,
        *,
        inbox: Inbox,
        faults: Faults,
        log: logging.Logger,
    ) -> None:
        self.session, self.engine, self.store, self.settings = session, engine, store, settings
        self.site, self.inbox, self.faults, self.log = settings.site, inbox, faults, log
        self.pubs = Publishers(session, log=log)
        self._per_bed: dict[str, list[Any]] = {}  # bed -> its calibrate queryable, command sub
        self._decls = [
            session.declare_queryable(keys.assignment(self.site), self._asked("get")),
            session.declare_queryable(keys.assignment_set(self.site), self._asked("set")),
            session.declare_subscriber(keys.data_any(self.site, "raw"), inbox.callback("data")),
        ]

    def _asked(self, what: str, bed: str | None = None) -> Callable[[Any], None]:
        """A queryable's callback: the query waits in the inbox like a sample."""
        return lambda q: self.inbox.put(((what, bed), None, q, 0))

    def follow_assignment(self) -> None:
        """Declarations per bed of the assignment in force; the assignment announced."""
        site, beds, session = self.site, self.engine.assignment.beds, self.session
        for b in set(self._per_bed) - set(beds):
            for d in self._per_bed.pop(b):
                d.undeclare()
        for b in set(beds) - set(self._per_bed):
            self._per_bed[b] = [
                session.declare_queryable(keys.bed_calibrate(site, b), self._asked("cal", b)),
                session.declare_subscriber(
                    keys.session_command(site, b), self.inbox.callback(("cmd", b))
                ),
            ]
        self.pubs.put(keys.assignment_current(site), control.current(self.engine).to_bytes())

    def handle(self, tag: Any, key: str | None, payload: Any, now_ns: int) -> None:
        """One inbox item: an ingest bundle, a session command or a query."""
        engine = self.engine
        if tag == "data":
            return engine.handle_bundle(payload, now_ns=now_ns)  # counts what it drops
        (what, bed), q = tag, payload
        if what == "cmd":  # a session command (start, stop) for the bed
            return control.command_bed(engine, bed, payload, now_ns=time.time_ns())
        body = q.payload.to_bytes() if q.payload is not None else b""
        if what == "cal":
            why = control.calibrate(engine, bed, body, now_ns=time.time_ns(), token=(bed, q))
            if why:
                q.reply_err(why)
                q.drop()
            return  # else answered with the calibration (publish)
        a = control.answer(engine, what, body, now_ns=time.time_ns())
        if a.changed is not None:
            self.log.info("assignment replaced; beds changed: %s", sorted(a.changed) or "none")
            self.store.save_assignment(engine.config)
            self.follow_assignment()
        q.reply(a.key, a.reply.to_bytes())
        q.drop()

    def publish(self) -> None:
        """The outbox put on its keys; a calibration also answers the query that asked it."""
        for o in self.engine.drain_batches():
            for key, payload in publications(o, site=self.site, instance=self.settings.instance):
                self.pubs.put(key, payload)
            if isinstance(o, CalibrationOut) and o.token is not None:
                bed, q = o.token
                with contextlib.suppress(Exception):  # the asker may have gone
                    q.reply(keys.bed_calibrate(self.site, bed), o.msg.to_bytes())
                    q.drop()

    def report(self) -> None:
        """Health published, the state saved (a restart keeps the beds' calibrations)."""
        engine, inbox = self.engine, self.inbox
        h = engine.health(time.time_ns(), queue_dropped=inbox.dropped, failures=self.faults.total)
        engine.refusals.flush()  # refusals summed since their reason's last log line
        self.pubs.put(keys.health(self.site, "fusion", self.settings.instance), h.to_bytes())
        self.store.save(engine)

    def close(self) -> None:
        """Nothing more taken in; every declaration and publisher released."""
        self.inbox.close()
        for d in [*self._decls, *(d for ds in self._per_bed.values() for d in ds)]:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.pubs.close()
