"""`kinestream status [--site S ...|--all-sites] [--wait 2.5] [--json]`: every service of a
site, at a glance.

Listens to the site's health reports (each process sends one a second) for `--wait` s and
prints one line per process, then what is wrong. Exit code 0 when ingest, fusion, kinematics
and the recorder all report and nothing is wrong; 1 otherwise (for monitoring scripts). On the
cloud, `--site` repeated or `--all-sites` reads every clinic across the WAN (and the cloud's
own receiver, under its site `cloud`), each site judged on its own.
"""

from __future__ import annotations

import argparse
import json
import threading

from runtime.cli import add_common_arguments
from runtime.service import run_service
from runtime.settings import ServiceSettings
from schemas.messages import Message
from services.status.core import decode_health, health_selectors, sites_status


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument(
        "--site", action="append",
        help="site id, repeatable (default: the clinic file's)",
    )  # fmt: skip
    p.add_argument(
        "--all-sites", action="store_true",
        help="every site heard (the cloud: kinestream/*/health/**)",
    )  # fmt: skip
    p.add_argument(
        "--wait", type=float, default=2.5, help="listen this long, s (default %(default)s)"
    )
    p.add_argument("--json", action="store_true", help="print the reports as JSON lines")


def run(args: argparse.Namespace) -> int:
    sites = args.site or []

    def main(conf, settings: ServiceSettings, *, stop: threading.Event) -> int:
        asked = [] if args.all_sites and not args.site else (sites or [settings.site])
        return status(
            conf, asked, all_sites=args.all_sites, wait_s=args.wait, as_json=args.json, stop=stop
        )

    return run_service(args, ServiceSettings, main, site=sites[0] if sites else None)


def status(
    conf,
    sites: list[str],
    *,
    all_sites: bool = False,
    wait_s: float,
    as_json: bool,
    stop: threading.Event,
) -> int:
    """Listen `wait_s` (or until `stop`), print each site's processes and problems; exit code
    (0: every site fine)."""
    import zenoh

    reports: dict[str, dict[tuple[str, str], Message]] = {}
    lock = threading.Lock()

    def on_health(sample) -> None:
        got = decode_health(str(sample.key_expr), sample.payload.to_bytes())
        if got is None:
            return  # a service this tool does not know, or a bad report
        site, service, instance, h = got
        with lock:
            if all_sites or site in sites:
                reports.setdefault(site, {})[(service, instance)] = h

    with zenoh.open(conf) as session:
        for selector in health_selectors(sites, all_sites=all_sites):
            session.declare_subscriber(selector, on_health)
        stop.wait(max(wait_s, 0.0))  # a Ctrl-C shows what came so far
    with lock:
        got = {s: dict(r) for s, r in reports.items()}
    if as_json:
        for _, rs in sorted(got.items()):
            for (service, _), h in sorted(rs.items()):
                print(json.dumps({"service": service, **json.loads(h.to_bytes())}))
    judged = sites_status(got, sites=sites, all_sites=all_sites)
    many = len(judged) > 1
    n = 0
    for site, st in judged:
        print(f"site {site}:")
        for line in st.lines:
            print("  " + line)
        who = f"{site}: " if many else ""
        for w in st.warnings:
            print(f"warning: {who}{w}")
        for p in st.problems:
            print(f"problem: {who}{p}")
        n += len(st.problems)
    print("ok" if not n else f"{n} problem(s)")
    return 0 if not n else 1
