"""The console's web layer (services.console.web) through Starlette's test client: login and
its cookie, roles, JSON-only same-origin actions, the live websocket, the sessions' files.
The Zenoh side is a recording stand-in with the Bus interface; the real one is exercised by
tests/integration/test_console_browser.py."""

from __future__ import annotations

import pytest
from starlette.testclient import TestClient

from schemas.config import ClinicConfig
from schemas.messages import AssignmentReply
from services.console.auth import ADMIN, PHYSIO, Sessions, UserStore
from services.console.core import ClinicState
from services.console.recordings import Recordings
from services.console.web import COOKIE, Console, create_app
from tests.unit.test_console_state import CONFIG, SITE, _feed

HOST = "http://testserver"
JSON = {"Origin": HOST}


class RecordingBus:
    """What the web layer asked of the Zenoh side; fusion's answers as given."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.accept = True
        self.watchers = 0  # pages showing live data (the real bus subscribes while one does)

    def watch(self) -> None:
        self.watchers += 1

    def unwatch(self) -> None:
        self.watchers -= 1

    def calibrate(self, bed: str, *, duration_s: float, timeout_s: float) -> dict:
        self.calls.append(("calibrate", bed, duration_s))
        return {"ok": False, "reason": "moving: the patient must hold still"}

    def command(self, bed: str, action: str) -> None:
        self.calls.append(("command", bed, action))

    def assignment(self, config: ClinicConfig | None = None, *, timeout_s: float = 5.0):
        self.calls.append(("assignment", config))
        if self.accept:
            return [AssignmentReply(ok=True, config=config)]
        return [AssignmentReply(ok=False, reason="refused by fusion")]


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def env(tmp_path):
    users = UserStore(tmp_path / "users.json")
    users.add("anna", "physio-pass-1", role=PHYSIO)
    users.add("bob", "admin-pass-12", role=ADMIN)
    clock = Clock()
    state = ClinicState(site=SITE, config=CONFIG)
    bus = RecordingBus()
    rec = Recordings(data_dir=tmp_path / "data", cache_dir=tmp_path / "cache", site=SITE)
    console = Console(
        state=state, bus=bus, users=users, sessions=Sessions(idle_s=60.0, max_s=600.0),
        recordings=rec, clock=clock,
    )  # fmt: skip
    client = TestClient(create_app(console), base_url=HOST)
    return client, bus, clock, state, tmp_path


def login(client: TestClient, name: str, password: str) -> None:
    r = client.post("/api/login", json={"name": name, "password": password}, headers=JSON)
    assert r.status_code == 200, r.text


def test_everything_but_the_login_needs_a_login(env) -> None:
    client, bus, *_ = env
    assert client.get("/", follow_redirects=False).headers["location"] == "/login"
    assert client.get("/api/me").status_code == 401
    assert client.post("/api/beds/bed-1/session", json={"action": "stop"}).status_code == 401
    assert client.get("/files/bed-1/s/recording.mcap", follow_redirects=False).status_code == 303
    with pytest.raises(Exception), client.websocket_connect("/ws") as ws:  # noqa: B017
        ws.receive_text()
    assert client.get("/login").status_code == 200
    assert bus.calls == []


def test_login_sets_an_httponly_strict_cookie_and_wrong_passwords_are_throttled(env) -> None:
    client, *_ = env
    r = client.post("/api/login", json={"name": "anna", "password": "nope"}, headers=JSON)
    assert (r.status_code, r.json()["error"]) == (401, "wrong user name or password")
    r = client.post("/api/login", json={"name": "anna", "password": "physio-pass-1"}, headers=JSON)
    assert r.json() == {"name": "anna", "role": PHYSIO}
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert "Secure" not in cookie  # plain HTTP on loopback; HTTPS sets it
    me = client.get("/api/me").json()
    assert me == {"name": "anna", "role": "physiotherapist",
                  "may": ["calibrate", "patient", "session"], "site": SITE}  # fmt: skip
    client.post("/api/logout", headers=JSON)
    assert client.get("/api/me").status_code == 401
    for _ in range(5):
        client.post("/api/login", json={"name": "bob", "password": "x"}, headers=JSON)
    r = client.post("/api/login", json={"name": "bob", "password": "admin-pass-12"}, headers=JSON)
    assert r.status_code == 429


def test_a_login_expires(env) -> None:
    client, _, clock, *_ = env
    login(client, "anna", "physio-pass-1")
    clock.t += 59.0
    assert client.get("/api/me").status_code == 200
    clock.t += 61.0
    assert client.get("/api/me").status_code == 401


def test_actions_reach_the_bus_only_as_same_origin_json_and_by_role(env) -> None:
    client, bus, *_ = env
    login(client, "anna", "physio-pass-1")
    # A cross-site form post carries no JSON type; a script on another origin has its Origin.
    r = client.post("/api/beds/bed-1/session", data={"action": "stop"}, headers=JSON)
    assert r.status_code == 403
    r = client.post(
        "/api/beds/bed-1/session", json={"action": "stop"}, headers={"Origin": "http://evil"}
    )
    assert r.status_code == 403
    assert bus.calls == []
    r = client.post("/api/beds/bed-1/session", json={"action": "start"}, headers=JSON)
    assert r.json() == {"ok": True, "action": "start"}
    assert client.post("/api/beds/bed-1/session", json={"action": "go"}).status_code == 400
    assert client.post("/api/beds/bed-9/session", json={"action": "stop"}).status_code == 404
    r = client.post("/api/beds/bed-1/calibrate", json={"duration_s": 3})
    assert r.json() == {"ok": False, "reason": "moving: the patient must hold still"}
    assert bus.calls == [("command", "bed-1", "start"), ("calibrate", "bed-1", 3.0)]
    # A physiotherapist sees the assignment but may not change it.
    got = client.get("/api/assignment").json()
    assert got["config"]["beds"][0]["patient"] == "p-001" and not got["editable"]
    assert {"name": "Forearm, dorsal", "mount_deg": [180.0, 0.0, 90.0]} in got["presets"]
    r = client.post("/api/assignment", json={"beds": []})
    assert r.status_code == 403 and "physiotherapist may not" in r.json()["error"]


def test_assignment_and_patient_changes_are_validated_then_sent_to_fusion(env) -> None:
    client, bus, *_ = env
    login(client, "bob", "admin-pass-12")
    beds = CONFIG.model_dump(mode="json")["beds"]
    beds[0]["sensors"][1]["segment"] = "right_elbo"
    r = client.post("/api/assignment", json={"beds": beds})
    assert r.status_code == 400
    assert (
        "beds[0].sensors[1].segment: Value error, unknown segment 'right_elbo'" in r.json()["error"]
    )
    assert bus.calls == []
    beds[0]["sensors"][1].update(segment="right_hand", mount_deg=[0, 0, 0])
    r = client.post("/api/assignment", json={"beds": beds})
    assert r.json() == {"ok": True, "workers": 1}
    (_, sent), = bus.calls  # fmt: skip
    assert sent.bed("bed-1").sensors[1].segment == "right_hand" and sent.site == SITE
    r = client.post("/api/beds/bed-2/patient", json={"patient": "Jane Doe"})
    assert r.status_code == 400 and "beds[1].patient" in r.json()["error"]
    r = client.post("/api/beds/bed-2/patient", json={"patient": "p-042"})
    assert r.json()["ok"] and bus.calls[-1][1].bed("bed-2").patient == "p-042"
    bus.accept = False
    r = client.post("/api/beds/bed-2/patient", json={"patient": "p-043"})
    assert (r.status_code, r.json()["error"]) == (400, "refused by fusion")


def test_the_websocket_sends_the_clinic_at_its_rate(env) -> None:
    client, _, clock, state, _ = env
    login(client, "anna", "physio-pass-1")
    _feed(state, clock.t, flexion_rad=1.0, pronation_rad=0.0)
    with client.websocket_connect("/ws") as ws:
        import json

        frame = json.loads(ws.receive_text())
    assert frame["site"] == SITE and [b["id"] for b in frame["beds"]] == ["bed-1", "bed-2"]
    assert frame["beds"][0]["angles"][0]["deg"] == 57.3
    assert frame["t_ms"] > 1_700_000_000_000


def test_a_page_is_sent_what_it_shows_and_watches_while_open(env) -> None:
    """The overview gets every bed, a bed page its bed, the other pages none (the services
    still: the banner); the live data is watched while a page is connected."""
    import json

    client, bus, clock, state, _ = env
    login(client, "anna", "physio-pass-1")
    _feed(state, clock.t, flexion_rad=1.0, pronation_rad=0.0)

    def beds_once(ws, want: list[str]) -> list[str]:
        for _ in range(50):  # frames already on their way may be of the previous view
            got = [b["id"] for b in json.loads(ws.receive_text())["beds"]]
            if got == want:
                return got
        return got

    with client.websocket_connect("/ws") as ws:
        assert [b["id"] for b in json.loads(ws.receive_text())["beds"]] == ["bed-1", "bed-2"]
        assert bus.watchers == 1
        ws.send_text(json.dumps({"view": "bed", "bed": "bed-1"}))
        assert beds_once(ws, ["bed-1"]) == ["bed-1"]
        frame = json.loads(ws.receive_text())
        assert frame["beds"][0]["angles"][0]["deg"] == 57.3 and "services" in frame
        ws.send_text(json.dumps({"view": "none"}))
        assert beds_once(ws, []) == []
        ws.send_text(json.dumps({"view": "all"}))
        assert beds_once(ws, ["bed-1", "bed-2"]) == ["bed-1", "bed-2"]
        ws.send_text(json.dumps({"view": "bed", "bed": "bed-9"}))  # no such bed: none
        assert beds_once(ws, []) == []
        ws.send_text("not json")  # anything else: every bed, as before a page says
        assert beds_once(ws, ["bed-1", "bed-2"]) == ["bed-1", "bed-2"]
    console = client.app.state.console
    assert wait_until(lambda: bus.watchers == 0 and console.stats.clients == 0)
    assert set(console._frames) <= {None, "", "bed-1", "bed-2"}  # bounded by the clinic's beds


def wait_until(cond, timeout_s: float = 5.0) -> bool:
    import time

    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)
    return bool(cond())


def test_sessions_list_and_files_stay_inside_the_bed_directory(env) -> None:
    client, _, _, _, tmp = env
    login(client, "anna", "physio-pass-1")
    d = tmp / "data" / SITE / "bed-1"
    d.mkdir(parents=True)
    (d / "20261217T101500Z-abc123.mcap").write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)
    (tmp / "data" / SITE / "secret.mcap").write_bytes(b"no")
    got = client.get("/api/beds/bed-1/sessions").json()["sessions"]
    assert [(s["session"], s["started"], s["size_bytes"], s["report"]) for s in got] == [
        ("20261217T101500Z-abc123", "2026-12-17T10:15:00Z", 108, False)
    ]
    r = client.get("/files/bed-1/20261217T101500Z-abc123/recording.mcap")
    assert r.status_code == 200 and r.content.startswith(b"\x89MCAP0")
    assert client.get("/files/bed-1/..%2Fsecret/recording.mcap").status_code in (400, 404)
    assert client.get("/files/bed-1/nosuch/recording.mcap").status_code == 404
    assert client.get("/api/beds/..%2F..%2Fetc/sessions").status_code in (400, 404)
    # Not a real recording: the report says what it could read (real ones: the browser test).
    r = client.get("/files/bed-1/20261217T101500Z-abc123/report.html")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "20261217T101500Z-abc123" in r.text
    assert client.get("/api/beds/bed-1/sessions").json()["sessions"][0]["report"] is True


def test_the_bed_recording_now_is_the_one_whose_file_the_recorder_holds_locked(tmp_path) -> None:
    import fcntl

    rec = Recordings(data_dir=tmp_path, cache_dir=tmp_path / "cache", site=SITE)
    d = tmp_path / SITE / "bed-1"
    d.mkdir(parents=True)
    (d / "20261217T090000Z-aaaaaa.mcap").write_bytes(b"old")
    live = d / "20261217T100000Z-bbbbbb.mcap"
    live.write_bytes(b"live")
    assert rec.open_sessions(["bed-1", "bed-2"]) == {"bed-1": None, "bed-2": None}
    with open(live, "rb") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the recorder's writer does
        assert rec.open_sessions(["bed-1"]) == {"bed-1": "20261217T100000Z-bbbbbb"}
    assert rec.open_sessions(["bed-1"]) == {"bed-1": None}


def test_a_reprocessed_copy_is_listed_with_its_original_not_as_a_session(tmp_path) -> None:
    from recording.format import reprocessed_path

    rec = Recordings(data_dir=tmp_path, cache_dir=tmp_path / "cache", site=SITE)
    d = tmp_path / SITE / "bed-1"
    d.mkdir(parents=True)
    (d / "20261217T090000Z-aaaaaa.mcap").write_bytes(b"\x89MCAP0\r\n")
    (d / "20261217T100000Z-bbbbbb.mcap").write_bytes(b"\x89MCAP0\r\n")
    reprocessed_path(d / "20261217T090000Z-aaaaaa.mcap").write_bytes(b"\x89MCAP0\r\nxx")
    got = [(s["session"], s["reprocessed"]) for s in rec.list("bed-1")]
    assert got == [("20261217T100000Z-bbbbbb", False), ("20261217T090000Z-aaaaaa", True)]


def test_https_needs_both_certificate_and_key(tmp_path, monkeypatch) -> None:
    from runtime.settings import load_settings
    from schemas.errors import ConfigError
    from services.console.settings import ConsoleSettings

    with pytest.raises(ConfigError, match="HTTPS needs both cert and key"):
        load_settings(ConsoleSettings, cert=tmp_path / "c.pem")
    monkeypatch.delenv("KINESTREAM_CONSOLE_PORT", raising=False)  # tests/conftest.py sets it
    s = load_settings(ConsoleSettings, data_dir=tmp_path)
    assert (s.port, s.bind, s.users_file) == (8080, "127.0.0.1", tmp_path / "console-users.json")


def test_a_validated_session_shows_its_agreement_with_optical_capture(tmp_path) -> None:
    import json

    rec = Recordings(data_dir=tmp_path, cache_dir=tmp_path / "cache", site=SITE)
    d = tmp_path / SITE / "bed-1"
    d.mkdir(parents=True)
    for sid in ("20261217T090000Z-aaaaaa", "20261217T100000Z-bbbbbb"):
        (d / f"{sid}.mcap").write_bytes(b"\x89MCAP0\r\n")
    # What `kinestream validate` writes beside the recording (services/validate/app.py).
    (d / "20261217T090000Z-aaaaaa.validation.json").write_text(
        json.dumps(
            {"agreement": [
                {"column": "right_elbow_flexion_deg", "motion": "flexion", "n": 3000,
                 "rmse_deg": 0.52},
                {"column": "right_forearm_pronation_deg", "motion": "pronation", "n": 3000,
                 "rmse_deg": None},
            ]}
        )
    )  # fmt: skip
    (d / "20261217T100000Z-bbbbbb.validation.json").write_text("{not json")
    got = {s["session"]: s["validation"] for s in rec.list("bed-1")}
    assert got == {
        "20261217T090000Z-aaaaaa": [{"motion": "flexion", "rmse_deg": 0.52, "n": 3000}],
        "20261217T100000Z-bbbbbb": None,  # unreadable: shown as not validated
    }
