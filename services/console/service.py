"""The console until `stop`: the Zenoh edge (edge.py's `Bus`), the web server (web.py) in a
thread of its own, the recorder watch and the health report."""

from __future__ import annotations

import logging
import threading

import uvicorn
import zenoh

from schemas.config import load_clinic_config
from services.console.auth import Sessions, UserStore
from services.console.core import ClinicState
from services.console.edge import Bus, report_health, watch_recorder
from services.console.recordings import Recordings
from services.console.settings import ConsoleError, ConsoleSettings
from services.console.web import Console, create_app

log = logging.getLogger("kinestream.console")


def _server(console: Console, settings: ConsoleSettings) -> uvicorn.Server:
    return uvicorn.Server(
        uvicorn.Config(
            create_app(console),
            host=settings.bind,
            port=settings.port,
            ssl_certfile=str(settings.cert) if settings.cert else None,
            ssl_keyfile=str(settings.key) if settings.key else None,
            log_level="warning",
            ws="websockets-sansio",
            lifespan="off",
        )
    )


def main(conf: zenoh.Config, settings: ConsoleSettings, *, stop: threading.Event) -> int:
    """Serve the console until `stop` is set; 1 if the web server stopped on its own."""
    users = UserStore(settings.users_file)
    if not len(users):
        log.warning(
            "no console users in %s: add one with `kinestream console --add-user NAME --role "
            "admin`",
            settings.users_file,
        )
    config = load_clinic_config(settings.config) if settings.config else None
    state = ClinicState(site=settings.site, config=config, stale_s=settings.stale_s)
    with zenoh.open(conf) as session:
        bus = Bus(session, site=settings.site, state=state, linger_s=settings.live_linger_s)
        bus.start()
        console = Console(
            state=state,
            bus=bus,
            users=users,
            sessions=Sessions(idle_s=settings.session_idle_s, max_s=settings.session_max_s),
            recordings=Recordings(
                data_dir=settings.data_dir, cache_dir=settings.cache_dir, site=settings.site
            ),
            rate_hz=settings.rate_hz,
            secure=settings.cert is not None,
        )
        server = _server(console, settings)
        # uvicorn in a thread of its own (no signal handlers there): this process keeps the
        # project's stop-on-signal behaviour.
        thread = threading.Thread(target=server.run, name="http", daemon=True)
        thread.start()
        while not server.started and thread.is_alive() and not stop.wait(0.05):
            pass
        if not thread.is_alive():
            raise ConsoleError(f"cannot serve on {settings.bind}:{settings.port} (in use?)")
        threading.Thread(
            target=watch_recorder, args=(console, stop), name="recordings", daemon=True
        ).start()
        health = threading.Thread(
            target=report_health,
            args=(console, session, settings),
            kwargs={"stop": stop},
            name="health",
            daemon=True,
        )
        health.start()
        scheme = "https" if settings.cert else "http"
        port = server.servers[0].sockets[0].getsockname()[1] if server.servers else settings.port
        print(f"console for site {settings.site} at {scheme}://{settings.bind}:{port}/", flush=True)
        try:
            while not stop.wait(0.2):
                if not thread.is_alive():
                    log.error("the web server stopped")
                    return 1
        finally:
            server.should_exit = True
            thread.join(timeout=3.0)
            health.join(timeout=2.0)
            bus.close()
    return 0
