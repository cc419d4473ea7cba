"""`kinestream cloud`: the cloud receiver: archive every site's closed sessions, catalogue them."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service
from services.catalogue.settings import CloudSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, config=False)
    g = p.add_argument_group("cloud (env KINESTREAM_CLOUD_*)")
    g.add_argument("--archive", dest="archive_dir", help="archive directory (default ./archive)")
    g.add_argument("--catalogue", dest="catalogue_url", help="sqlite:///FILE or postgresql://...")
    g.add_argument("--site", dest="sites", action="append", help="only this site (repeatable)")
    g.add_argument("--instance", help="this receiver's name in receipts (default cloud)")
    g.add_argument("--poll-every", dest="poll_every_s", type=float, help="seconds")
    g.add_argument("--chunk-bytes", dest="chunk_bytes", type=int, help="bytes per query")
    g.add_argument("--query-timeout", dest="query_timeout_s", type=float, help="seconds")
    g.add_argument("--workers", type=int, help="files transferred at once")


def run(args: argparse.Namespace) -> int:
    from services.catalogue.receiver import main

    names = ("archive_dir", "catalogue_url", "sites", "instance", "poll_every_s", "chunk_bytes",
             "query_timeout_s", "workers")  # fmt: skip
    return run_service(args, CloudSettings, main, names=names, grace_s=20.0)
