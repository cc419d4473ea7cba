"""`kinestream status [--site S] [--wait 2.5] [--json]`: every service of a site, at a glance.

Listens to the site's health reports (each process sends one a second) for `--wait` s and
prints one line per process, then what is wrong. Exit code 0 when ingest, fusion, kinematics
and the recorder all report and nothing is wrong; 1 otherwise (for monitoring scripts).
"""

from __future__ import annotations

import argparse
import json
import threading

from runtime.cli import add_common_arguments
from runtime.service import run_service
from runtime.settings import ServiceSettings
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
    def main(conf, settings: ServiceSettings, *, stop: threading.Event) -> int:
        return status(conf, settings.site, wait_s=args.wait, as_json=args.json, stop=stop)

    return run_service(args, ServiceSettings, main, names=("site",))


def status(conf, site: str, *, wait_s: float, as_json: bool, stop: threading.Event) -> int:
    """Listen `wait_s` (or until `stop`), print the site's processes and problems; exit code."""
    import zenoh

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

    with zenoh.open(conf) as session:
        session.declare_subscriber(keys.health_any(site), on_health)
        stop.wait(max(wait_s, 0.0))  # a Ctrl-C shows what came so far
    with lock:
        got = dict(reports)
    if as_json:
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
