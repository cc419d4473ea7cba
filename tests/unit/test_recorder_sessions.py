"""Recorder session state machine and key -> bed routing."""

from __future__ import annotations

import itertools
import re

import pytest
from pydantic import ValidationError

from schemas import keys
from schemas.config import parse_clinic_config
from schemas.messages import SessionCommand
from services.recorder.sessions import (
    ALL_ACTIVE,
    BedRouter,
    Close,
    Open,
    SessionManager,
    State,
    new_session_id,
    valid_session_id,
)


def _mgr(**kw) -> SessionManager:
    ids = (f"s{i}" for i in itertools.count(1))
    return SessionManager(
        idle_timeout_s=5.0, summary_grace_s=2.0, id_factory=lambda: next(ids), **kw
    )


START = SessionCommand(action="start")
STOP = SessionCommand(action="stop")


def test_session_id_format():
    sid = new_session_id(now_s=1_797_059_875.0)
    assert re.fullmatch(r"20261212T071755Z-[0-9a-f]{6}", sid), sid
    assert valid_session_id(sid)
    assert (
        not valid_session_id("../etc") and not valid_session_id("") and not valid_session_id(None)
    )


def test_first_data_opens_and_idle_closes():
    m = _mgr()
    assert m.on_data("bed-1", 0.0) == [Open("bed-1", "s1", "data")]
    assert m.on_data("bed-1", 1.0) == []
    assert m.active("bed-1") == "s1"
    assert m.tick(5.9) == []  # 4.9 s since the last data
    assert m.tick(6.1) == [Close("bed-1", "s1", "idle")]
    assert m.active("bed-1") is None
    # data after the pause: a new session
    assert m.on_data("bed-1", 7.0) == [Open("bed-1", "s2", "data")]


def test_beds_are_independent():
    m = _mgr()
    m.on_data("bed-1", 0.0)
    m.on_data("bed-2", 3.0)
    assert m.tick(5.5) == [Close("bed-1", "s1", "idle")]
    assert m.active("bed-2") == "s2"
    assert sorted(m.active_beds()) == ["bed-2"]


def test_stop_waits_for_the_summary_then_holds_the_bed():
    m = _mgr()
    m.on_data("bed-1", 0.0)
    assert m.on_command("bed-1", STOP, 1.0) == []
    assert m.beds["bed-1"].state is State.STOPPING
    assert m.active("bed-1") == "s1"  # the tail still goes into the session
    assert m.on_data("bed-1", 1.5) == []
    assert m.on_summary("bed-1", 1.6) == [Close("bed-1", "s1", "stop")]
    # sensors keep streaming: the bed stays stopped
    for t in (2.0, 4.0, 8.0, 12.0):
        assert m.on_data("bed-1", t) == []
        assert m.tick(t) == []
    assert m.beds["bed-1"].state is State.HELD
    assert m.beds["bed-1"].dropped == 4
    # a pause of idle_timeout_s re-arms auto start
    assert m.tick(17.5) == []
    assert m.beds["bed-1"].state is State.IDLE
    assert m.on_data("bed-1", 18.0) == [Open("bed-1", "s2", "data")]


def test_stop_without_summary_closes_at_the_grace_deadline():
    m = _mgr()
    m.on_data("bed-1", 0.0)
    m.on_command("bed-1", STOP, 1.0)
    assert m.tick(2.9) == []
    assert m.tick(3.0) == [Close("bed-1", "s1", "stop")]


def test_start_command_with_id_and_restart():
    m = _mgr()
    assert m.on_command("bed-1", SessionCommand(action="start", session_id="visit-7"), 0.0) == [
        Open("bed-1", "visit-7", "command")
    ]
    # the same start again keeps the session
    assert m.on_command("bed-1", SessionCommand(action="start", session_id="visit-7"), 1.0) == []
    # another start: the old session closes, a new one opens
    assert m.on_command("bed-1", START, 2.0) == [
        Close("bed-1", "visit-7", "restart"),
        Open("bed-1", "s1", "command"),
    ]
    # an id that cannot be a file name is replaced (a command carrying one does not even
    # decode: schemas.messages.Id; built past validation here, as a caller in-process could)
    forged = SessionCommand.model_construct(action="start", session_id="a/../b")
    acts = m.on_command("bed-1", forged, 3.0)
    assert acts[-1] == Open("bed-1", "s2", "command")
    with pytest.raises(ValidationError):
        SessionCommand(action="start", session_id="a/../b")


def test_start_command_releases_a_held_bed():
    m = _mgr()
    m.on_command("bed-1", STOP, 0.0)  # stop while idle: hold
    assert m.on_data("bed-1", 0.5) == []
    assert m.on_command("bed-1", START, 1.0) == [Open("bed-1", "s1", "command")]


def test_summary_while_recording_closes():
    m = _mgr()
    m.on_data("bed-1", 0.0)
    assert m.on_summary("bed-1", 1.0) == [Close("bed-1", "s1", "summary")]
    assert m.on_summary("bed-1", 1.1) == []
    assert m.on_data("bed-1", 1.2) == [Open("bed-1", "s2", "data")]


def test_close_all():
    m = _mgr()
    m.on_data("bed-1", 0.0)
    m.on_data("bed-2", 0.0)
    m.on_command("bed-2", STOP, 0.1)
    assert m.close_all() == [Close("bed-1", "s1", "shutdown"), Close("bed-2", "s2", "shutdown")]
    assert m.active_beds() == []


CFG = parse_clinic_config(
    {
        "site": "clinic-a",
        "beds": [
            {
                "id": "bed-1",
                "patient": "p1",
                "sensors": [
                    {"unit": "u1", "sensor": 0, "segment": "right_upper_arm"},
                    {"unit": "u1", "sensor": 1, "segment": "right_forearm"},
                ],
            },
            {
                "id": "bed-2",
                "patient": "p2",
                "sensors": [
                    {"unit": "u1", "sensor": 2, "segment": "left_forearm"},
                    {"unit": "u2", "sensor": 0, "segment": "left_upper_arm"},
                ],
            },
        ],
    }
)


def test_router_maps_units_and_beds():
    r = BedRouter(site="clinic-a", config=CFG)
    assert r.beds_for(keys.unit_imu("clinic-a", "u1", 1)) == ("bed-1",)
    assert r.beds_for(keys.unit_device_quat("clinic-a", "u1", 2)) == ("bed-2",)
    assert r.beds_for(keys.unit_orientation("clinic-a", "u2", 0)) == ("bed-2",)
    assert r.beds_for(keys.unit_imu("clinic-a", "u9", 0)) == ()  # unassigned: not recorded
    assert r.beds_for(keys.unit_imu("clinic-a", "u1", 7)) == ()
    # a unit's status goes to every bed that uses one of its sensors
    assert r.beds_for(keys.unit_status("clinic-a", "u1")) == ("bed-1", "bed-2")
    assert r.beds_for(keys.bed_joint("clinic-a", "bed-2", "left_elbow")) == ("bed-2",)
    # a bed the clinic file does not have: nothing (anyone can put a bed id on the bus) ...
    assert r.beds_for(keys.bed_segment("clinic-a", "bed-9", "thorax")) == ()
    assert r.beds_for("kinestream/clinic-a/bed/a.b/command") == ()  # ... nor a bad one
    # without a clinic file every well-formed bed id is recorded
    anyone = BedRouter(site="clinic-a", config=None)
    assert anyone.beds_for(keys.bed_segment("clinic-a", "bed-9", "thorax")) == ("bed-9",)
    assert r.beds_for(keys.health("clinic-a", "ingest", "0")) == (ALL_ACTIVE,)
    assert r.beds_for(keys.unit_imu("clinic-b", "u1", 0)) == ()  # another site
    assert r.beds_for(keys.assignment("clinic-a")) == ()
    assert r.beds_for("not/a/key") == ()


def test_router_bed_subset_and_reassignment():
    r = BedRouter(site="clinic-a", config=CFG, beds=["bed-2"])
    assert r.beds_for(keys.unit_imu("clinic-a", "u1", 0)) == ()
    assert r.beds_for(keys.bed_joint("clinic-a", "bed-1", "right_elbow")) == ()
    assert r.beds_for(keys.unit_status("clinic-a", "u1")) == ("bed-2",)
    moved = parse_clinic_config(
        {
            "site": "clinic-a",
            "beds": [
                {"id": "bed-1", "patient": "p1"},
                {
                    "id": "bed-2",
                    "patient": "p2",
                    "sensors": [{"unit": "u1", "sensor": 0, "segment": "left_forearm"}],
                },
            ],
        }
    )
    r2 = BedRouter(site="clinic-a", config=CFG)
    assert r2.beds_for(keys.unit_imu("clinic-a", "u2", 0)) == ("bed-2",)
    r2.set_config(moved)  # run-time assignment change: the cache is dropped
    assert r2.beds_for(keys.unit_imu("clinic-a", "u2", 0)) == ()
    assert r2.beds_for(keys.unit_imu("clinic-a", "u1", 0)) == ("bed-2",)
    assert (
        BedRouter(site="clinic-a", config=None).beds_for(keys.unit_imu("clinic-a", "u1", 0)) == ()
    )


def test_recorder_workers_share_the_beds_by_hash():
    from runtime.settings import worker_of
    from services.recorder.settings import RecorderSettings

    beds = [b.id for b in CFG.beds]
    got = {}
    for k in range(2):
        st = RecorderSettings(site="clinic-a", workers=2, worker=k)
        r = BedRouter(site="clinic-a", config=CFG, owns=st.owns)
        got[k] = {
            b for b in beds if r.beds_for(keys.bed_joint("clinic-a", b, "right_elbow")) == (b,)
        }
        # a unit's data goes to the worker of the bed that claims it, nowhere else
        assert r.beds_for(keys.unit_imu("clinic-a", "u1", 1)) == (
            ("bed-1",) if worker_of("bed-1", 2) == k else ()
        )
    assert got[0] | got[1] == set(beds) and not got[0] & got[1]
    assert all(worker_of(b, 2) == k for k, bs in got.items() for b in bs)
