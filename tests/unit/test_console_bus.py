"""The console's Zenoh edge (services.console.edge.Bus) against stand-ins for fusion's queryables
on loopback: the assignment in force followed at start, a new one set on every worker, a
calibration asked for (answered, refused, unanswered), a session command put."""

from __future__ import annotations

import threading

import pytest

from runtime.transport import ZenohSettings, open_session
from schemas import batches, keys
from schemas.config import ClinicConfig, parse_clinic_config
from schemas.messages import (
    AssignmentReply,
    CalibrateRequest,
    Calibration,
    SessionCommand,
    from_bytes,
)
from services.console.core import ClinicState
from services.console.edge import Bus
from tests.conftest import routed, wait_for
from tests.unit.test_console_state import CONFIG, SITE, _bundle, _joint

pytestmark = pytest.mark.integration

# The assignment after an operator's change: u1's two sensors move to bed-2.
MOVED = parse_clinic_config(
    {
        "site": SITE,
        "beds": [
            {"id": "bed-1", "patient": "p-001", "sensors": []},
            {
                "id": "bed-2",
                "patient": "p-002",
                "sensors": [
                    {"unit": "u1", "sensor": 0, "segment": "right_upper_arm"},
                    {"unit": "u1", "sensor": 1, "segment": "right_forearm"},
                ],
            },
        ],
    }
)


@pytest.fixture
def peers(anchor: str):
    """Three loopback sessions meeting at `anchor`: the console's and two fusion workers'."""
    sessions = [open_session(ZenohSettings(connect=[anchor])) for _ in range(3)]
    try:
        yield sessions
    finally:
        for s in sessions:
            s.close()


@pytest.fixture
def bus(peers):
    state = ClinicState(site=SITE, config=None)
    b = Bus(peers[0], site=SITE, state=state)
    try:
        yield b
    finally:
        b.close()


def _bed(bus: Bus, bed: str) -> dict:
    return next(b for b in bus.state.snapshot(now_s=0.0)["beds"] if b["id"] == bed)


def test_follows_the_assignment_in_force_then_sets_a_new_one_on_every_worker(peers, bus) -> None:
    asked: list[ClinicConfig] = []

    def worker(session):
        current = {"config": CONFIG}

        def get(q) -> None:
            q.reply(q.key_expr, AssignmentReply(ok=True, config=current["config"]).to_bytes())

        def put(q) -> None:
            new = ClinicConfig.model_validate_json(q.payload.to_bytes())
            asked.append(new)
            current["config"] = new
            q.reply(q.key_expr, AssignmentReply(ok=True, config=new).to_bytes())

        return [
            session.declare_queryable(keys.assignment(SITE), get),
            session.declare_queryable(keys.assignment_set(SITE), put),
        ]

    decls = worker(peers[1]) + worker(peers[2])
    try:
        bus.start()  # nothing was published on assignment_current: it reads the assignment
        assert wait_for(lambda: bus.state.config == CONFIG, timeout=15.0)
        assert bus.state.beds() == ["bed-1", "bed-2"]
        replies = bus.assignment(MOVED, timeout_s=5.0)
        assert [r.ok for r in replies] == [True, True]  # both workers answered
        assert asked == [MOVED, MOVED]
        assert bus.state.config == MOVED
        assert [s["segment"] for s in _bed(bus, "bed-2")["sensors"]] == [
            "right_upper_arm",
            "right_forearm",
        ]
        reads = bus.assignment(timeout_s=5.0)
        assert [r.config for r in reads] == [MOVED, MOVED]
    finally:
        for d in decls:
            d.undeclare()


def test_calibrate_answered_refused_and_unanswered(peers, bus) -> None:
    bus.state.set_config(CONFIG)
    seen_state: list[str] = []

    def answer(q) -> None:
        seen_state.append(_bed(bus, "bed-1")["calibrating"]["phase"])  # the console waits
        req = from_bytes(CalibrateRequest, q.payload.to_bytes())
        msg = Calibration(
            site=SITE,
            bed="bed-1",
            t_ns=5_000_000_000,
            ok=True,
            window_start_ns=5_000_000_000 - int(req.duration_s * 1e9),
            window_end_ns=5_000_000_000,
        )
        q.reply(q.key_expr, msg.to_bytes())

    decls = [
        peers[1].declare_queryable(keys.bed_calibrate(SITE, "bed-1"), answer),
        peers[1].declare_queryable(
            keys.bed_calibrate(SITE, "bed-2"), lambda q: q.reply_err("bed bed-2 has no sensors")
        ),
    ]
    try:
        got = bus.calibrate("bed-1", duration_s=1.5, timeout_s=5.0)
        assert (got["ok"], got["bed"], got["window_start_ns"]) == (True, "bed-1", 3_500_000_000)
        assert seen_state == ["capturing"]
        b1 = _bed(bus, "bed-1")
        # The request is over; the data has not reached the calibration's start yet.
        assert b1["calibrating"]["phase"] == "applying"
        assert (b1["calibration"]["trigger"], b1["calibration"]["window_s"]) == ("command", 1.5)
        assert bus.calibrate("bed-2", timeout_s=5.0) == {
            "ok": False,
            "reason": "bed bed-2 has no sensors",
        }
        gone = bus.calibrate("bed-9", timeout_s=0.5)  # no worker has the bed
        assert (gone["ok"], gone["unanswered"]) == (False, True)
        assert "within 0.5 s" in gone["reason"]
    finally:
        for d in decls:
            d.undeclare()


def test_command_reaches_the_beds_subscribers(peers, bus) -> None:
    got: list[SessionCommand] = []
    heard = threading.Event()

    def on(sample) -> None:
        got.append(from_bytes(SessionCommand, sample.payload.to_bytes()))
        heard.set()

    key = keys.session_command(SITE, "bed-1")
    sub = peers[1].declare_subscriber(key, on)
    try:
        assert routed(bus.session, key)
        bus.command("bed-1", "start")
        assert heard.wait(10.0)
        assert [c.action for c in got] == ["start"]
    finally:
        sub.undeclare()


def test_the_live_data_is_subscribed_only_while_a_page_watches(peers, bus) -> None:
    """Nobody watching: no subscriber for the site's segment and joint bundles (fusion's and
    kinematics' puts go nowhere near the console); a page: subscribed, read; the last page
    gone: unsubscribed after `linger_s`."""
    bus.state.set_config(CONFIG)
    bus.linger_s = 0.0
    bus.start()
    key = keys.data(SITE, "joint", "0")
    pub = peers[1].declare_publisher(key)
    try:
        assert not bus.watched and not pub.matching_status.matching
        bus.watch()
        bus.watch()  # two pages
        assert bus.watched and wait_for(lambda: pub.matching_status.matching)
        payload = _bundle((batches.JOINT, "bed-1", "right_elbow", _joint(2, 10**18, 0.5, 0.0)))
        pub.put(payload)
        assert wait_for(lambda: bus.state.live_messages >= 1)
        (angle, _) = _bed(bus, "bed-1")["angles"]
        assert angle["deg"] == 28.6
        bus.unwatch()  # one page left: still watched
        assert bus.watched and pub.matching_status.matching
        bus.unwatch()
        assert wait_for(lambda: not bus.watched)
        assert wait_for(lambda: not pub.matching_status.matching)
        since = bus.state.live_since
        bus.watch()  # followed again: a new rate window
        assert bus.state.live_since > since and wait_for(lambda: pub.matching_status.matching)
        bus.unwatch()
    finally:
        pub.undeclare()
