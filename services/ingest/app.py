"""`kinestream ingest`: receive IMC1 UDP datagrams and publish typed batches on Zenoh."""

from __future__ import annotations

import argparse

from runtime.cli import (
    add_common_arguments,
    flags,
    setup_logging,
    stop_on_signals,
    zenoh_settings,
)
from runtime.settings import load_settings
from runtime.transport import zenoh_config
from services.ingest.service import main
from services.ingest.settings import IngestSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--host", help="address to bind (default 0.0.0.0: unicast and broadcast)")
    p.add_argument("--port", type=int, help="UDP port (default 7700; 0 = any free port)")
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--instance", help="this process's id in health keys (default 0)")


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    settings = load_settings(
        IngestSettings, config=args.config, **flags(args, "host", "port", "site", "instance")
    )
    conf = zenoh_config(zenoh_settings(args))
    stop = stop_on_signals(grace_s=5.0)
    return main(conf, settings, stop=stop)
