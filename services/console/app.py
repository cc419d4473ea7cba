"""`kinestream console [--port 8080] [--bind 127.0.0.1]`: the clinic console, a web page for
the people at the beds (overview of every bed, bed page, sensor assignment, sessions).

Users: `kinestream console --add-user NAME --role admin|physiotherapist` (password from
KINESTREAM_CONSOLE_PASSWORD or asked for), `--remove-user NAME`, `--list-users`. HTTPS with
`--cert FILE.pem --key FILE.key`; loopback by default.
"""

from __future__ import annotations

import argparse
import getpass
import os
import threading

from runtime.cli import add_common_arguments
from runtime.service import run_service
from services.console.auth import ROLES, UserStore
from services.console.settings import ConsoleSettings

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


def run(args: argparse.Namespace) -> int:
    def main(conf, settings: ConsoleSettings, *, stop: threading.Event) -> int:
        done = _users(args, settings)  # the user commands need no Zenoh
        if done is not None:
            return done
        from services.console.service import main as serve

        return serve(conf, settings, stop=stop)

    return run_service(args, ConsoleSettings, main, names=_FLAGS, grace_s=5.0)
