"""The console's web server (Starlette): login, the live websocket, the operator actions and the
sessions' files. The Zenoh side is the `bus` (services.console.edge.Bus, or a stand-in in
tests): `calibrate(bed, duration_s=, timeout_s=)`, `command(bed, action)`,
`assignment(config=None, timeout_s=)`.

Safety: every page and call but the login needs a live login cookie (HttpOnly, SameSite=Strict,
Secure over HTTPS); state-changing calls are JSON POSTs from the console's own origin (a form on
another site can do neither), checked against the user's role.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlsplit

import anyio
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route, WebSocketRoute
from starlette.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from schemas import keys
from schemas.errors import ConfigError
from schemas.joints import SEGMENTS
from services.console.auth import ROLE_LABELS, Sessions, Throttle, User, UserStore
from services.console.core import (
    MOUNT_PRESETS,
    ClinicState,
    ConsoleStats,
    readable,
    segment_label,
    with_beds,
    with_patient,
)
from services.console.recordings import Recordings, RecordingUnavailable

STATIC = Path(__file__).parent / "static"
COOKIE = "ks_console"
WS_UNAUTHORISED = 4401  # websocket close code: log in again
_PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


class Console:
    """Everything the routes share."""

    def __init__(
        self,
        *,
        state: ClinicState,
        bus,
        users: UserStore,
        sessions: Sessions,
        recordings: Recordings,
        rate_hz: float = 15.0,
        secure: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.state, self.bus, self.users, self.sessions = state, bus, users, sessions
        self.recordings, self.rate_hz, self.secure, self.clock = recordings, rate_hz, secure, clock
        self.throttle = Throttle()
        self.stats = ConsoleStats(start_s=clock())
        self._frames: dict[str | None, tuple[float, str]] = {}  # view -> (made at, JSON)

    def user(self, conn: Request | WebSocket) -> User | None:
        return self.sessions.get(conn.cookies.get(COOKIE), now_s=self.clock())

    def watch(self) -> None:
        """A page shows live data (the bus follows it while one does)."""
        if hasattr(self.bus, "watch"):
            self.bus.watch()

    def unwatch(self) -> None:
        if hasattr(self.bus, "unwatch"):
            self.bus.unwatch()

    def view(self, message: str) -> str | None:
        """What a page asks to be sent (`{"view": "all"}`, `{"view": "bed", "bed": ID}` or
        `{"view": "none"}`): None for every bed, a bed id, or "" for no bed (unknown beds too:
        the frames made are bounded by the clinic's beds)."""
        try:
            data = json.loads(message)
        except ValueError:
            return None
        if not isinstance(data, dict) or data.get("view", "all") == "all":
            return None
        bed = data.get("bed")
        if data.get("view") == "bed" and isinstance(bed, str) and bed in self.state.beds():
            return bed
        return ""

    def frame(self, view: str | None = None) -> str:
        """The clinic snapshot as JSON (every bed, one bed or none: `view`), made once per frame
        period for every client of that view."""
        now = self.clock()
        t, text = self._frames.get(view, (-1.0, ""))
        if now - t >= 0.5 / self.rate_hz:
            beds = None if view is None else (view,) if view else ()
            snap = self.state.snapshot(now_s=now, beds=beds)
            snap["t_ms"] = time.time_ns() // 1_000_000
            text = json.dumps(snap, separators=(",", ":"))
            self._frames[view] = (now, text)
            self.stats.add("frames_built")
        return text


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _same_origin(request: Request) -> bool:
    origin = request.headers.get("origin")
    return origin is None or urlsplit(origin).netloc == request.headers.get("host")


def create_app(console: Console) -> Starlette:
    c = console

    def guard(action: str | None = None, *, json_post: bool = False):
        """Route decorator: a live login (and the role's permission for `action`)."""

        def wrap(handler):
            async def endpoint(request: Request) -> Response:
                user = c.user(request)
                if user is None:
                    if request.url.path.startswith("/api/"):
                        return _error(401, "not logged in (or the login expired)")
                    return RedirectResponse("/login", status_code=303)
                if json_post and (
                    request.headers.get("content-type", "").split(";")[0] != "application/json"
                    or not _same_origin(request)
                ):
                    return _error(403, "JSON requests from the console only")
                if action is not None and not user.may(action):
                    return _error(403, f"a {ROLE_LABELS[user.role]} may not do that")
                return await handler(request, user)

            return endpoint

        return wrap

    async def body(request: Request) -> dict:
        try:
            data = await request.json()
        except ValueError:
            return {}
        return data if isinstance(data, dict) else {}

    def page(name: str) -> Response:
        return FileResponse(STATIC / name, headers=_PAGE_HEADERS)

    # --- login ---
    async def login_page(request: Request) -> Response:
        return page("login.html")

    async def login(request: Request) -> Response:
        if not _same_origin(request):
            return _error(403, "JSON requests from the console only")
        data = await body(request)
        name, password = str(data.get("name", "")), str(data.get("password", ""))
        now = c.clock()
        if not len(c.users):
            return _error(503, "no users yet: add one with `kinestream console --add-user NAME`")
        if c.throttle.blocked(name, now_s=now):
            return _error(429, "too many failed attempts: wait a minute")
        user = await anyio.to_thread.run_sync(c.users.check, name, password)
        if user is None:
            c.throttle.failed(name, now_s=now)
            await asyncio.sleep(0.5)
            return _error(401, "wrong user name or password")
        c.throttle.succeeded(name)
        token = c.sessions.create(user, now_s=now)
        resp = JSONResponse({"name": user.name, "role": user.role})
        resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", secure=c.secure, path="/")
        return resp

    async def logout(request: Request) -> Response:
        c.sessions.drop(request.cookies.get(COOKIE))
        resp = JSONResponse({"ok": True})
        resp.delete_cookie(COOKIE, path="/")
        return resp

    @guard()
    async def index(request: Request, user: User) -> Response:
        return page("index.html")

    @guard()
    async def me(request: Request, user: User) -> Response:
        perms = sorted(a for a in ("calibrate", "session", "patient", "assign") if user.may(a))
        return JSONResponse(
            {"name": user.name, "role": ROLE_LABELS[user.role], "may": perms, "site": c.state.site}
        )

    # --- live ---
    async def ws(websocket: WebSocket) -> None:
        if c.user(websocket) is None:
            await websocket.close(code=WS_UNAUTHORISED)
            return
        await websocket.accept()
        period = 1.0 / c.rate_hz
        checked = c.clock()
        c.stats.add("clients")
        view: list[str | None] = [None]  # what the page shows (it says so on each route)

        async def listen() -> None:
            try:
                while True:
                    view[0] = c.view(await websocket.receive_text())
            except (WebSocketDisconnect, RuntimeError, OSError, KeyError):  # it went away
                return

        listener = None
        try:
            c.watch()
            listener = asyncio.create_task(listen())
            # Live data just followed again: the first frame once it is current (a pass or
            # two of fusion's, at most stale_s), not the state from before nobody watched.
            for _ in range(int(c.state.stale_s / 0.02) + 1):
                if c.state.live_ready(now_s=c.clock()):
                    break
                await asyncio.sleep(0.02)
            while not listener.done():
                t0 = c.clock()
                if t0 - checked > 1.0:  # a login that expires ends its live view too
                    if c.user(websocket) is None:
                        await websocket.close(code=WS_UNAUTHORISED)
                        return
                    checked = t0
                # Always the newest state: a slow client skips frames, never falls behind.
                await websocket.send_text(c.frame(view[0]))
                spent = c.clock() - t0
                c.stats.add("frames_sent")
                if spent > period:
                    c.stats.add("frames_late")
                await asyncio.sleep(max(0.0, period - spent))
        except (WebSocketDisconnect, RuntimeError, OSError):  # the client went away
            return
        finally:
            if listener is not None:
                listener.cancel()
            c.unwatch()
            c.stats.add("clients", -1)

    # --- bed actions ---
    def known_bed(bed: str) -> bool:
        return bed in c.state.beds()

    @guard("calibrate", json_post=True)
    async def calibrate(request: Request, user: User) -> Response:
        bed = request.path_params["bed"]
        if not known_bed(bed):
            return _error(404, f"no bed {bed}")
        data = await body(request)
        try:
            duration = min(max(float(data.get("duration_s", 2.0)), 0.5), 30.0)
        except (TypeError, ValueError):
            return _error(400, "duration_s: a number of seconds")
        result = await anyio.to_thread.run_sync(
            lambda: c.bus.calibrate(bed, duration_s=duration, timeout_s=duration + 8.0)
        )
        if result.get("unanswered"):
            c.stats.add("action_errors")
        result["reason"] = readable(result.get("reason"))
        return JSONResponse(result)

    @guard("session", json_post=True)
    async def session_cmd(request: Request, user: User) -> Response:
        bed = request.path_params["bed"]
        action = (await body(request)).get("action")
        if not known_bed(bed):
            return _error(404, f"no bed {bed}")
        if action not in ("start", "stop"):
            return _error(400, "action: start or stop")
        await anyio.to_thread.run_sync(c.bus.command, bed, action)
        return JSONResponse({"ok": True, "action": action})

    async def _apply(config) -> Response:
        replies = await anyio.to_thread.run_sync(lambda: c.bus.assignment(config, timeout_s=5.0))
        if not replies:
            c.stats.add("action_errors")
            return _error(504, "no fusion worker answered (is fusion running?)")
        refused = [r.reason for r in replies if not r.ok]
        if refused:
            return _error(400, "; ".join(str(r) for r in refused))
        return JSONResponse({"ok": True, "workers": len(replies)})

    @guard("patient", json_post=True)
    async def patient(request: Request, user: User) -> Response:
        bed = request.path_params["bed"]
        config = c.state.config
        if config is None:
            return _error(503, "the assignment in force is not known yet (is fusion running?)")
        try:
            new = with_patient(config, bed=bed, patient=str((await body(request)).get("patient")))
        except KeyError:
            return _error(404, f"no bed {bed}")
        except ConfigError as err:
            return _error(400, str(err))
        return await _apply(new)

    # --- assignment ---
    @guard()
    async def assignment(request: Request, user: User) -> Response:
        config = c.state.config
        return JSONResponse(
            {
                "config": None if config is None else config.model_dump(mode="json"),
                "segments": [{"name": s, "label": segment_label(s)} for s in SEGMENTS],
                "presets": list(MOUNT_PRESETS),
                "units": c.state.snapshot(now_s=c.clock(), beds=())["units"],
                "editable": user.may("assign"),
            }
        )

    @guard("assign", json_post=True)
    async def set_assignment(request: Request, user: User) -> Response:
        config = c.state.config
        if config is None:
            return _error(503, "the assignment in force is not known yet (is fusion running?)")
        beds = (await body(request)).get("beds")
        if not isinstance(beds, list):
            return _error(400, "beds: a list of beds")
        try:
            new = with_beds(config, beds=beds)
        except ConfigError as err:
            return _error(400, str(err))
        return await _apply(new)

    # --- sessions ---
    @guard()
    async def sessions_list(request: Request, user: User) -> Response:
        bed = request.path_params["bed"]
        try:
            keys.check_id(bed, what="bed")
        except ValueError as err:
            return _error(400, str(err))
        items = await anyio.to_thread.run_sync(c.recordings.list, bed)
        return JSONResponse({"bed": bed, "sessions": items})

    @guard("reports")
    async def session_file(request: Request, user: User) -> Response:
        bed, sid, what = (request.path_params[k] for k in ("bed", "session", "what"))
        try:
            if what == "recording.mcap":
                path = c.recordings.file(bed, sid)
                return FileResponse(path, filename=f"{bed}-{sid}.mcap")
            if what in ("report.html", "report.png"):
                png, html = await c.recordings.report(bed, sid)
                return FileResponse(html if what == "report.html" else png)
            if what == "export.csv":
                return FileResponse(await c.recordings.csv(bed, sid), filename=f"{bed}-{sid}.csv")
            if what in ("export.mot", "export.sto"):
                ext = what.split(".")[1]
                path = await c.recordings.opensim(bed, sid, ext)
                return FileResponse(path, filename=f"{bed}-{sid}.{ext}")
        except ValueError as err:
            return _error(400, str(err))
        except RecordingUnavailable as err:
            return _error(404, str(err))
        return _error(404, f"nothing called {what}")

    routes = [
        Route("/", index),
        Route("/favicon.ico", lambda request: Response(status_code=204)),
        Route("/login", login_page),
        Route("/api/login", login, methods=["POST"]),
        Route("/api/logout", logout, methods=["POST"]),
        Route("/api/me", me),
        Route("/api/beds/{bed}/calibrate", calibrate, methods=["POST"]),
        Route("/api/beds/{bed}/session", session_cmd, methods=["POST"]),
        Route("/api/beds/{bed}/patient", patient, methods=["POST"]),
        Route("/api/beds/{bed}/sessions", sessions_list),
        Route("/api/assignment", assignment),
        Route("/api/assignment", set_assignment, methods=["POST"]),
        Route("/files/{bed}/{session}/{what}", session_file),
        WebSocketRoute("/ws", ws),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(routes=routes)
    app.state.console = c
    return app
