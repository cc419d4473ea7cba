"""The clinic console under the operator role on a real router with mutual TLS (issue 13):
`kinestream console` with the operator's certificate (docs/zenoh/router-acl.example.json5)
reads the beds, calibrates, starts and stops a session and sets the assignment through the
router, and reports its health (seen by `kinestream status`); what the operator role may not
do (publish data, results, events, other services' health; answer fusion's queries) the router
refuses to the console's identity.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import httpx
import pytest
from websockets.sync.client import connect as ws_connect

from schemas import keys
from schemas.config import load_clinic_config
from schemas.messages import SessionCommand, SessionEvent, from_bytes
from tests.conftest import ROOT, free_port, kinestream, stop, wait_for
from tests.integration.test_access_control import (  # noqa: F401 - fixtures
    SITE,
    Inbox,
    client_file,
    connect,
    pki,
    router,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]
ADMIN, PASSWORD = "acl-admin", "acl-admin-pass-1"
B = "bed-1"


def _cli(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=90, env=env, check=False,
    )  # fmt: skip


class Live:
    """The console's websocket: the newest clinic snapshot, in a thread."""

    def __init__(self, url: str, cookie: str) -> None:
        self.frame: dict | None = None
        self.frames = 0
        self._cm = ws_connect(url, additional_headers={"Cookie": cookie})
        self._ws = self._cm.__enter__()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        try:
            for text in self._ws:
                self.frame = json.loads(text)
                self.frames += 1
        except Exception:  # closed at the end of the test
            return

    def bed(self, bed: str) -> dict | None:
        f = self.frame
        return next((b for b in f["beds"] if b["id"] == bed), None) if f else None

    def close(self) -> None:
        self._cm.__exit__(None, None, None)


@pytest.mark.timeout(240)
def test_the_console_works_under_the_operator_role_and_no_further(
    router,  # noqa: F811 - the fixture
    pki,  # noqa: F811
    tmp_path,
) -> None:
    udp = free_port(2)
    cfg, data = tmp_path / "clinic-a.toml", tmp_path / "data"
    sim = ["simulate", "--units", "1", "--arms", "right", "--port", str(udp), "--site", SITE]
    done = _cli(*sim, "--dry-run", "--write-config", str(cfg))
    assert done.returncode == 0, done.stderr
    clinic = load_clinic_config(cfg)

    def zargs(role: str) -> list[str]:
        conf = client_file(tmp_path, pki, role)
        return ["--mode", "client", "--connect", router, "--zenoh-config", str(conf)]

    env = {**os.environ, "KINESTREAM_CONSOLE_PASSWORD": PASSWORD}
    added = _cli("console", "--data", str(data), "--add-user", ADMIN, "--role", "admin", env=env)
    assert added.returncode == 0, added.stdout + added.stderr
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    procs = {
        "run": kinestream(
            ["run", "--config", str(cfg), "--data", str(data), "--no-console", *zargs("host")]
        ),
        "console": kinestream(
            [
                "console",
                "--config",
                str(cfg),
                "--data",
                str(data),
                "--port",
                str(port),
                *zargs("operator"),
            ]
        ),
    }
    # The console's identity on the bus, for what it must not be able to do; a witness that
    # reads the whole site.
    as_console = connect(router, client_file(tmp_path, pki, "operator"))
    witness = connect(router, client_file(tmp_path, pki, "reader"))
    # The reader's role reads only its site: the cloud's witnesses the other site's key too.
    far_witness = connect(router, client_file(tmp_path, pki, "cloud"))
    simulator = None
    try:
        site = Inbox(witness, keys.site_all(SITE))
        everywhere = Inbox(far_witness, "kinestream/**")

        def items() -> list[tuple[str, bytes]]:
            with site.lock:
                return list(site.got)

        # The console's identity answering fusion's queries (a forged calibration or a
        # forged assignment): the router never asks it.
        impostor_asked: list[str] = []
        impostors = [
            as_console.declare_queryable(
                key, lambda q: (impostor_asked.append(str(q.key_expr)), q.reply(q.key_expr, b"{}"))
            )
            for key in (
                keys.bed_leaf_any(SITE, "calibrate"),
                keys.assignment(SITE),
                keys.assignment_set(SITE),
            )
        ]

        def status(*extra: str) -> subprocess.CompletedProcess:
            return _cli("status", "--site", SITE, *extra, *zargs("reader"))

        # Every service and the console report; `kinestream status` shows the console's line.
        assert wait_for(lambda: status().returncode == 0, timeout=90, interval=0.5)
        assert wait_for(lambda: "console " in status().stdout, timeout=20, interval=0.5)
        simulator = kinestream([*sim, "--duration", "45", "--static-s", "15"])

        http = httpx.Client(base_url=base, headers={"Origin": base}, timeout=30)
        r = http.post("/api/login", json={"name": ADMIN, "password": PASSWORD})
        assert r.status_code == 200, r.text
        live = Live(f"ws://127.0.0.1:{port}/ws", f"ks_console={http.cookies['ks_console']}")

        # Read the bed: its sensors heard now, its angles.
        def heard() -> bool:
            b = live.bed(B)
            return bool(
                b and b["status"] == "ok" and b["angles"]
                and all(s["last_seen_s"] is not None and s["last_seen_s"] < 1 for s in b["sensors"])
            )  # fmt: skip

        assert wait_for(heard, timeout=40), live.bed(B)
        assert [s["segment"] for s in live.bed(B)["sensors"]] == [
            s.segment for s in clinic.bed(B).sensors
        ]

        # Calibrate in the pose: fusion's stillness check answers through the router, and
        # only fusion (the operator's own queryable is never asked).
        r = http.post(f"/api/beds/{B}/calibrate", json={"duration_s": 2})
        cal = r.json()
        assert r.status_code == 200 and cal["ok"] is True, cal
        assert {s["segment"] for s in cal["sensors"]} == {s.segment for s in clinic.bed(B).sensors}
        assert impostor_asked == []

        # Stop and start the session: the command goes out, the recorder answers with events.
        for action in ("stop", "start"):
            r = http.post(f"/api/beds/{B}/session", json={"action": action})
            assert r.status_code == 200, r.text

        def events() -> list[SessionEvent]:
            out = []
            for k, p in items():
                if k == keys.bed_event(SITE, B):
                    ev = from_bytes(SessionEvent, p)
                    if ev.kind in ("start", "stop"):
                        out.append(ev)
            return out

        assert wait_for(lambda: [e.kind for e in events()][-2:] == ["stop", "start"], timeout=20)
        commands = [
            from_bytes(SessionCommand, p).action
            for k, p in items()
            if k == keys.session_command(SITE, B)
        ]
        assert commands == ["stop", "start"]
        sid = events()[-1].session_id
        assert wait_for(lambda: (live.bed(B) or {}).get("session_id") == sid, timeout=10)
        assert live.bed(B)["recording"] is True

        # Set the assignment: the mount of the forearm sensor, through fusion's queryable.
        beds = json.loads(clinic.model_dump_json())["beds"]
        fore = next(s for s in beds[0]["sensors"] if s["segment"] == "right_forearm")
        fore["mount_deg"] = [0.0, 0.0, 0.0]
        r = http.post("/api/assignment", json={"beds": beds})
        assert r.status_code == 200 and r.json()["workers"] == 1, r.text
        got = _cli("assign", "--site", SITE, "--json", "--timeout", "5", *zargs("operator"))
        assert got.returncode == 0, got.stdout + got.stderr
        reply = json.loads(got.stdout[got.stdout.index("{") :])
        now = next(
            s for s in reply["config"]["beds"][0]["sensors"] if s["segment"] == "right_forearm"
        )
        assert now["mount_deg"] == [0.0, 0.0, 0.0]

        # The console's health as `kinestream status --json` shows it: one page connected,
        # live data heard, frames sent, no failed action, one router.
        seen = live.frames  # before the reports status will hear
        st = status("--json")
        health = [json.loads(line) for line in st.stdout.splitlines() if line.startswith("{")]
        (mine,) = [h for h in health if h["service"] == "console"]
        assert mine["clients"] == 1 and mine["zenoh_routers"] == 1, mine
        assert mine["live_rate_hz"] > 5 and mine["frames_sent"] >= seen > 10, mine
        assert mine["action_errors"] == 0 and mine["decode_errors"] == 0, mine

        # What the console's identity may not do: the router refuses it (nothing reaches the
        # witness), while its session commands still go through.
        forbidden = [
            keys.data(SITE, "segment", "console"),
            keys.data(SITE, "joint", "console"),
            keys.bed_calibration(SITE, B),
            keys.bed_event(SITE, B),
            keys.bed_analytics(SITE, B),
            keys.health(SITE, "fusion", "0"),
            keys.health(SITE, "recorder", "0"),
            keys.unit_status(SITE, "u-fake"),
            keys.session_command("clinic-b", B),
        ]
        for k in forbidden:
            as_console.put(k, b"forged by the operator role")
        # Then an allowed put from the same session: one link to the router, one priority,
        # so the router handles (and forwards) the puts in order; once it is at both
        # witnesses, any forbidden one let through is there before it.
        probe = SessionCommand(action="start", session_id="probe-1").to_bytes()
        as_console.put(keys.session_command(SITE, "bed-none"), probe)
        assert wait_for(lambda: probe in site.payloads() and probe in everywhere.payloads(), 10)
        assert b"forged by the operator role" not in site.payloads()
        assert b"forged by the operator role" not in everywhere.payloads()
        assert impostor_asked == []
        live.close()
        for q in impostors:
            q.undeclare()
    finally:
        if simulator is not None:
            stop(simulator, timeout=20)
        for name in ("console", "run"):
            out = stop(procs[name], timeout=60)
            print(f"--- {name} ---\n{out}")
        as_console.close()
        witness.close()
        far_witness.close()
    assert procs["run"].returncode == 0
    assert procs["console"].returncode == 0
