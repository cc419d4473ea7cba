"""The control plane's requests to fusion, without Zenoh: payloads in, engine calls and replies
out (the edge, service.py, only moves bytes).

The assignment has three keys (docs/keys.md): `control/assignment` is read-only (a payload
changes nothing: an ACL cannot see payloads, so every role that may read it could otherwise
replace it); `control/assignment/set` replaces it (operators only, by ACL); every worker puts
the assignment in force on `control/assignment/current` at start and after each change.
"""

from __future__ import annotations

import json
import logging
from typing import Any, NamedTuple

from schemas import keys
from schemas.config import parse_clinic_config
from schemas.errors import KinestreamError
from schemas.messages import AssignmentReply, CalibrateRequest, SessionCommand, from_bytes
from services.fusion.engine import FusionEngine

log = logging.getLogger("kinestream.fusion")


def _first_line(err: Exception) -> str:
    """An error's first line (pydantic's are many lines long: one per field)."""
    return str(err).splitlines()[0] if str(err) else type(err).__name__


class Answer(NamedTuple):
    """A reply to an assignment query: its key, the reply, the beds it changed (None: none)."""

    key: str
    reply: AssignmentReply
    changed: set[str] | None


def current(engine: FusionEngine) -> AssignmentReply:
    """The assignment in force (the reply to a read, and what `assignment_current` carries)."""
    return AssignmentReply(ok=True, config=engine.config)


def read(engine: FusionEngine, payload: bytes) -> AssignmentReply:
    """A query on `keys.assignment`: the current assignment; one with a payload is refused."""
    if payload:
        reason = f"{keys.assignment(engine.site)} is read-only: set the assignment on " + (
            keys.assignment_set(engine.site)
        )
        engine.refusals.refuse("assignment", example="a payload on the read-only key")
        return AssignmentReply(ok=False, reason=reason, config=engine.config)
    return current(engine)


def set_assignment(
    engine: FusionEngine, payload: bytes, *, now_ns: int
) -> tuple[AssignmentReply, set[str] | None]:
    """A query on `keys.assignment_set` with a `ClinicConfig` (JSON): applied, or refused with
    the reason. Returns the reply and the beds it changed (None: nothing was applied)."""
    if not payload:
        reason = "no assignment in the request (a ClinicConfig as JSON)"
        engine.refusals.refuse("assignment", example=reason)
        return AssignmentReply(ok=False, reason=reason, config=engine.config), None
    try:
        config = parse_clinic_config(json.loads(payload), source="assignment request")
        changed = engine.set_config(config, now_ns=now_ns)
    # RecursionError: JSON nested deeper than the parser goes (a hostile payload).
    except (ValueError, RecursionError, KinestreamError) as err:  # bad JSON, fields, site
        engine.refusals.refuse("assignment", example=_first_line(err))
        return AssignmentReply(ok=False, reason=str(err), config=engine.config), None
    return AssignmentReply(ok=True, config=config), changed


def calibrate_request(payload: bytes) -> CalibrateRequest:
    """A calibrate query's payload (none: the defaults); raises KinestreamError if bad."""
    return from_bytes(CalibrateRequest, payload) if payload else CalibrateRequest()


def command_bed(engine: FusionEngine, bed: str, payload: bytes, *, now_ns: int) -> None:
    """A `SessionCommand` for `bed` (a start begins a new session); a bad one is counted
    (`command`) and logged at most once per 10 s."""
    try:
        action = from_bytes(SessionCommand, payload).action
    except KinestreamError as err:
        engine.refusals.refuse("command", example=f"for {bed}: {_first_line(err)}")
        return
    engine.session_command(bed, action, now_ns=now_ns)


def answer(engine: FusionEngine, what: str, payload: bytes, *, now_ns: int) -> Answer:
    """A query on `keys.assignment` (`what` "get") or `keys.assignment_set` ("set")."""
    if what == "get":
        return Answer(keys.assignment(engine.site), read(engine, payload), None)
    reply, changed = set_assignment(engine, payload, now_ns=now_ns)
    return Answer(keys.assignment_set(engine.site), reply, changed)


def calibrate(engine: FusionEngine, bed: str, payload: bytes, *, now_ns: int, token: Any) -> str:
    """A calibrate query for `bed`: started (answered with `token` when done; returns "") or
    refused at once (returns why: the query is answered with that error)."""
    try:
        req = calibrate_request(payload)
    except KinestreamError as err:
        engine.refusals.refuse("calibrate_request", example=f"for {bed}: {_first_line(err)}")
        return str(err) or "bad calibrate request"
    engine.request_calibration(bed, req, now_ns=now_ns, token=token)
    return ""
