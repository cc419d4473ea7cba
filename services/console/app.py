"""`kinestream console [--port 8080] [--bind 127.0.0.1]`: the clinic console, a web page for
the people at the beds (overview of every bed, bed page, sensor assignment, sessions).

Users: `kinestream console --add-user NAME --role admin|physiotherapist` (password from
KINESTREAM_CONSOLE_PASSWORD or asked for), `--remove-user NAME`, `--list-users`. HTTPS with
`--cert FILE.pem --key FILE.key`; loopback by default.
"""

from __future__ import annotations

import argparse
import getpass
import logging
import os
import threading

from runtime.cli import add_common_arguments
from runtime.service import run_service
from schemas.config import load_clinic_config
from services.console.auth import ROLES, UserStore
from services.console.settings import ConsoleError, ConsoleSettings

log = logging.getLogger("kinestream.console")
# Settings fields set by flags of the same name.
_FLAGS = ("site", "instance", "port", "bind", "data_dir", "users", "cert", "key", "rate_hz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--instance", help="this process's id in health keys (default 0)")
    p.add_argument("--port", type=int, help="HTTP(S) port (default 8080)")
    p.add_argument("--bind", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--data", dest="data_dir", help="the recorder's directory (default ./data)")
    p.add_argument("--users", help="user store file (default <data>/console-users.json)")
    p.add_argument("--cert", help="HTTPS certificate (PEM)")
    p.add_argument("--key", help="HTTPS private key (PEM)")
    p.add_argument("--rate", dest="rate_hz", type=float, help="live frames per second (15)")
    g = p.add_argument_group("users (then exit)")
    g.add_argument("--add-user", metavar="NAME", help="add or change a user")
    g.add_argument("--role", choices=ROLES, default="physiotherapist", help="with --add-user")
    g.add_argument("--remove-user", metavar="NAME")
    g.add_argument("--list-users", action="store_true")


def _users(args: argparse.Namespace, settings: ConsoleSettings) -> int | None:
    """The user commands; None if none was asked for."""
    store = UserStore(settings.users_file)
    if args.add_user:
        password = os.environ.get("KINESTREAM_CONSOLE_PASSWORD") or getpass.getpass(
            f"password for {args.add_user}: "
        )
        store.add(args.add_user, password, role=args.role)
        print(f"user {args.add_user} ({args.role}) saved in {store.path}")
        return 0
    if args.remove_user:
        store.remove(args.remove_user)
        print(f"user {args.remove_user} removed from {store.path}")
        return 0
    if args.list_users:
        for name in store.names():
            print(name)
        return 0
    return None


def _watch_recorder(console, stop: threading.Event) -> None:
    """Which bed is recording, from the recorder's open files, every 2 s."""
    while True:
        try:
            console.state.on_open_sessions(console.recordings.open_sessions(console.state.beds()))
        except OSError as err:
            log.warning("cannot read the recordings: %s", err)
        if stop.wait(2.0):
            return


def _report_health(console, session, *, site: str, instance: str, stop, period_s: float) -> None:
    """The console's health once a period, like every service's (`kinestream status`)."""
    import time

    from runtime.transport import declare_publisher
    from schemas import keys

    pub = declare_publisher(session, keys.health(site, "console", instance))
    try:
        while not stop.wait(period_s):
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


def run(args: argparse.Namespace) -> int:
    def main(conf, settings: ConsoleSettings, *, stop: threading.Event) -> int:
        done = _users(args, settings)  # the user commands need no Zenoh
        return done if done is not None else serve(conf, settings, stop=stop)

    return run_service(args, ConsoleSettings, main, names=_FLAGS, grace_s=5.0)


def serve(conf, settings: ConsoleSettings, *, stop: threading.Event) -> int:
    """The console until `stop`: the Zenoh edge, the web server in a thread, the recorder
    watch and the health report."""
    import uvicorn
    import zenoh

    from services.console.auth import Sessions
    from services.console.core import ClinicState
    from services.console.recordings import Recordings
    from services.console.service import Bus
    from services.console.web import Console, create_app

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
        bus = Bus(session, site=settings.site, state=state)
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
        server = uvicorn.Server(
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
        # uvicorn in a thread of its own (no signal handlers there): this process keeps the
        # project's stop-on-signal behaviour.
        thread = threading.Thread(target=server.run, name="http", daemon=True)
        thread.start()
        while not server.started and thread.is_alive() and not stop.wait(0.05):
            pass
        if not thread.is_alive():
            raise ConsoleError(f"cannot serve on {settings.bind}:{settings.port} (in use?)")
        threading.Thread(
            target=_watch_recorder, args=(console, stop), name="recordings", daemon=True
        ).start()
        health = threading.Thread(
            target=_report_health,
            args=(console, session),
            kwargs={
                "site": settings.site,
                "instance": settings.instance,
                "stop": stop,
                "period_s": settings.health_interval_s,
            },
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
