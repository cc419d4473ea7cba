"""`kinestream router`: a Zenoh router (or anchor peer) in a Python process.

Tests and the embedded default need no zenohd: `kinestream run` hosts an anchor peer on
tcp/127.0.0.1:7447 for the services to meet at; this command does the same standalone, or runs
a real router for a multi-host clinic (`--mode router --listen tcp/0.0.0.0:7447`).
"""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments, setup_logging, stop_on_signals, zenoh_settings
from runtime.transport import DEFAULT_ANCHOR, open_session


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, config=False)


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    if args.listen is None:
        args.listen = [DEFAULT_ANCHOR]
    if args.connect is None:
        args.connect = []
    if args.mode is None:
        args.mode = "router"
    settings = zenoh_settings(args)
    stop = stop_on_signals(grace_s=5.0)
    with open_session(settings) as session:
        print(
            f"zenoh {settings.mode} {session.info.zid()} listening on {settings.listen}", flush=True
        )
        stop.wait()
    return 0
