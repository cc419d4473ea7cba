"""The console's own health (issue 13): pages connected, frames, live messages, failed actions
and its Zenoh links, reported like every service's and shown by `kinestream status`."""

from __future__ import annotations

import json
import time

from schemas.messages import ConsoleHealth, from_bytes
from services.status.core import site_status
from tests.unit.test_console_state import SITE, _feed
from tests.unit.test_console_web import env, login  # noqa: F401 - the fixture
from tests.unit.test_status import NOW, _reports


def _until(cond, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_health_counts_pages_frames_live_data_and_failed_actions(env) -> None:  # noqa: F811
    client, bus, clock, state, _ = env
    console = client.app.state.console
    stats = console.stats
    login(client, "anna", "physio-pass-1")
    h0 = stats.health(state, instance="0", now_s=clock.t, t_ns=NOW, zenoh_routers=1, zenoh_peers=0)
    assert (h0.clients, h0.frames_sent, h0.live_messages, h0.live_rate_hz) == (0, 0, 0, 0.0)
    for k in range(5):
        _feed(state, clock.t + 0.1 * k, flexion_rad=0.5, pronation_rad=0.0)  # 2 bundles each
    with client.websocket_connect("/ws") as a, client.websocket_connect("/ws") as b:
        json.loads(a.receive_text()), json.loads(b.receive_text())
        assert _until(lambda: stats.clients == 2)
        assert stats.frames_sent >= 2
    assert _until(lambda: stats.clients == 0)
    clock.t += 2.0
    h = stats.health(state, instance="0", now_s=clock.t, t_ns=NOW, zenoh_routers=1, zenoh_peers=2)
    assert (h.clients, h.live_messages, h.live_rate_hz) == (0, 10, 5.0)
    assert h.frames_sent >= 2 and h.frame_rate_hz == 0.5  # one snapshot made in the 2 s
    assert (h.zenoh_routers, h.zenoh_peers, h.site, h.uptime_s) == (1, 2, SITE, 2.0)
    assert from_bytes(ConsoleHealth, h.to_bytes()) == h

    # Fusion does not answer: the action fails on the console's side, and it is counted.
    bus.calibrate = lambda bed, **kw: {"ok": False, "unanswered": True, "reason": "no fusion"}
    r = client.post("/api/beds/bed-1/calibrate", json={}, headers={"Origin": "http://testserver"})
    assert r.status_code == 200 and r.json()["ok"] is False
    # A refusal by fusion is an answer, not a console error.
    bus.calibrate = lambda bed, **kw: {"ok": False, "reason": "moving"}
    client.post("/api/beds/bed-1/calibrate", json={}, headers={"Origin": "http://testserver"})
    state.on_live("k", b"junk", now_s=clock.t)
    h = stats.health(
        state, instance="0", now_s=clock.t + 1, t_ns=NOW, zenoh_routers=1, zenoh_peers=0
    )
    assert (h.action_errors, h.decode_errors, h.live_messages) == (1, 1, 11)


def _console(**update) -> ConsoleHealth:
    h = ConsoleHealth(
        site="s", instance="0", t_ns=NOW, uptime_s=10.0, clients=3, frames_sent=450,
        frames_late=0, frame_rate_hz=15.0, live_messages=900, live_rate_hz=60.0,
        decode_errors=0, action_errors=0, zenoh_routers=1, zenoh_peers=0,
    )  # fmt: skip
    return h.model_copy(update=update)


def test_status_shows_the_console_and_needs_none() -> None:
    assert site_status(_reports()).problems == []  # no console: no problem (it is optional)
    st = site_status({**_reports(), ("console", "0"): _console()})
    (line,) = [x for x in st.lines if x.startswith("console")]
    assert line.split() == [
        "console", "0", "3", "pages,", "15", "frames/s,", "60", "live", "messages/s,", "zenoh",
        "1", "routers", "0", "peers",
    ]  # fmt: skip
    assert st.problems == [] and st.warnings == []
    st = site_status({**_reports(), ("console", "0"): _console(decode_errors=2, action_errors=1)})
    assert st.warnings == [
        "console 0: 2 unreadable messages, 1 actions that failed (no fusion answered)"
    ]
