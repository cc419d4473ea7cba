"""`kinestream sessions`: list and filter the cloud catalogue (table, CSV or JSON)."""

from __future__ import annotations

import argparse
import sys

from runtime.settings import load_settings
from services.catalogue.settings import CatalogueSettings


def add_catalogue_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("catalogue (env KINESTREAM_CATALOGUE_*)")
    g.add_argument("--archive", dest="archive_dir", help="archive directory (default ./archive)")
    g.add_argument(
        "--catalogue",
        dest="url",
        help="database URL: sqlite:///FILE or postgresql://user:pass@host/db "
        "(default: <archive>/catalogue.sqlite)",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_catalogue_arguments(p)
    p.add_argument("--site", help="only this site")
    p.add_argument("--patient", help="only this patient pseudonym")
    p.add_argument("--bed", help="only this bed")
    p.add_argument("--since", help="sessions that started at or after (YYYY-MM-DD[THH:MM], UTC)")
    p.add_argument("--until", help="sessions that started before (YYYY-MM-DD[THH:MM], UTC)")
    p.add_argument("--format", choices=["table", "csv", "json"], default="table")
    p.add_argument(
        "--limit", type=int, default=1000, help="the newest N matching sessions (0: all)"
    )


def run(args: argparse.Namespace) -> int:
    from services.catalogue.db import Catalogue
    from services.catalogue.query import parse_time_ns, render

    settings = load_settings(CatalogueSettings, archive_dir=args.archive_dir, url=args.url)
    since = parse_time_ns(args.since) if args.since else None
    until = parse_time_ns(args.until) if args.until else None
    with Catalogue(settings.database_url(), create=False) as cat:
        found = cat.query(
            site=args.site,
            patient=args.patient,
            bed=args.bed,
            since_ns=since,
            until_ns=until,
            limit=args.limit or None,
            with_motions=True,
        )
    sys.stdout.write(render(found, args.format))
    sys.stdout.flush()
    if args.format == "table":
        more = " (the newest; --limit 0 for all)" if args.limit and len(found) == args.limit else ""
        print(f"{len(found)} session(s){more}", file=sys.stderr)
    return 0
