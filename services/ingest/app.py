"""`kinestream ingest`: receive IMC1 UDP datagrams and publish typed batches on Zenoh."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--host", help="address to bind (0.0.0.0: unicast and broadcast)")
    p.add_argument("--port", type=int, help="UDP port (0 = any free port)")
    p.add_argument("--site", help="site id (default: the clinic file's)")
    p.add_argument("--instance", help="this process's id in health keys")


def run(args: argparse.Namespace) -> int:
    from services.ingest.service import main
    from services.ingest.settings import IngestSettings

    return run_service(args, IngestSettings, main, names=("host", "port", "site", "instance"))
