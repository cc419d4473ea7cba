"""`kinestream status [--site S] [--wait 2.5] [--json]`: every service of a site, at a glance.

Listens to the site's health reports (each process sends one a second) for `--wait` s and
prints one line per process, then what is wrong. Exit code 0 when ingest, fusion, kinematics
and the recorder all report and nothing is wrong; 1 otherwise (for monitoring scripts).
"""

from __future__ import annotations

import argparse
import json
import threading
import time

from runtime.cli import add_common_arguments, setup_logging, zenoh_settings
from runtime.settings import ServiceSettings, load_settings
from runtime.transport import open_session
from schemas import keys
from schemas.errors import KinestreamError
from schemas.messages import Message, from_bytes
from services.status.core import SERVICES, site_status


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--wait", type=float, default=2.5, help="listen this long, s (default 2.5)")
    p.add_argument("--json", action="store_true", help="print the reports as JSON lines")


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    site = load_settings(ServiceSettings, config=args.config, site=args.site).site
    reports: dict[tuple[str, str], Message] = {}
    lock = threading.Lock()

    def on_health(sample) -> None:
        try:
            parts = keys.parse(str(sample.key_expr))
            cls = SERVICES[parts["service"]]
            h = from_bytes(cls, sample.payload.to_bytes())
        except (KinestreamError, KeyError, ValueError):
            return  # a service this tool does not know, or a bad report
        with lock:
            reports[(parts["service"], parts["instance"])] = h

    with open_session(zenoh_settings(args)) as session:
        session.declare_subscriber(keys.health_any(site), on_health)
        time.sleep(max(args.wait, 0.0))
    with lock:
        got = dict(reports)
    if args.json:
        for (service, _), h in sorted(got.items()):
            print(json.dumps({"service": service, **json.loads(h.to_bytes())}))
    st = site_status(got)
    print(f"site {site}:")
    for line in st.lines:
        print("  " + line)
    for w in st.warnings:
        print(f"warning: {w}")
    for p in st.problems:
        print(f"problem: {p}")
    print("ok" if not st.problems else f"{len(st.problems)} problem(s)")
    return 0 if not st.problems else 1
