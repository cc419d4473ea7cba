"""`kinestream archive`: the clinic's sender of closed session files to the cloud archive."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service
from services.archive.settings import ArchiveSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    g = p.add_argument_group("archive (env KINESTREAM_ARCHIVE_*)")
    g.add_argument("--site", help="site id (default: from the clinic file)")
    g.add_argument("--data-dir", dest="data_dir", help="the recorder's data directory")
    g.add_argument("--instance", help="this sender's id (default 0)")
    g.add_argument("--scan-every", dest="scan_every_s", type=float, help="seconds")
    g.add_argument(
        "--settle", dest="settle_s", type=float, help="seconds before a torn file is recovered"
    )
    g.add_argument("--offer-every", dest="offer_every_s", type=float, help="seconds")
    g.add_argument(
        "--retention-days", dest="retention_days", type=float,
        help="delete a file this many days after the cloud confirmed it (default 0: never)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from services.archive.sender import main

    names = ("site", "data_dir", "instance", "scan_every_s", "settle_s", "offer_every_s",
             "retention_days")  # fmt: skip
    return run_service(args, ArchiveSettings, main, names=names, grace_s=10.0)
