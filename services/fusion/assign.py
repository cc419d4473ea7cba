"""`kinestream assign [--set clinic.toml]`: show or replace the sensor assignment at run time.

A Zenoh query reaching every fusion worker of the site: on `keys.assignment(site)` (read-only)
each answers with its current configuration; `--set` asks `keys.assignment_set(site)` with a
`ClinicConfig` payload, which each applies (no restart), answering with an `AssignmentReply`
(only the operator role may ask that key: docs/zenoh/router-acl.example.json5). Exit code 0 if
at least one worker answered and all accepted.
"""

from __future__ import annotations

import argparse
import time

from runtime.cli import add_common_arguments, setup_logging, zenoh_settings
from runtime.settings import load_settings
from runtime.transport import ask, open_session
from schemas import keys
from schemas.config import ClinicConfig, load_clinic_config
from schemas.messages import AssignmentReply, from_bytes
from services.fusion.settings import FusionSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument(
        "--set",
        dest="set_path",
        metavar="CLINIC.toml",
        help="replace the assignment with this clinic file's beds",
    )
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--timeout", type=float, default=5.0, help="wait for answers this long, s")
    p.add_argument("--json", action="store_true", help="print the replies as JSON")


def describe_assignment(config: ClinicConfig) -> str:
    lines = [f"site {config.site}, auto_calibrate {str(config.auto_calibrate).lower()}"]
    for b in config.beds:
        lines.append(f"  {b.id} (patient {b.patient})")
        for s in b.sensors:
            m = ", ".join(f"{v:g}" for v in s.mount_deg)
            lines.append(f"    {s.unit}/{s.sensor} -> {s.segment} mount [{m}]")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    payload = None
    if args.set_path:
        new = load_clinic_config(args.set_path)
        site = args.site or new.site
        payload = new.model_dump_json().encode()
        key = keys.assignment_set(site)
    else:
        site = load_settings(FusionSettings, config=args.config, site=args.site).site
        key = keys.assignment(site)
    replies: list[AssignmentReply] = []
    with open_session(zenoh_settings(args)) as session:
        # Let the new peer learn every worker's queryable (each answers) before asking.
        wait_s = min(0.5, args.timeout / 4)
        time.sleep(wait_s)
        for reply in ask(
            session, key, payload=payload, timeout_s=args.timeout - wait_s, every=True
        ):
            if reply.ok is None:
                print(f"error: {reply.err.payload.to_string()}")
                continue
            replies.append(from_bytes(AssignmentReply, reply.ok.payload.to_bytes()))
    if not replies:
        print(f"no fusion worker answered within {args.timeout:g} s (site {site})")
        return 1
    for i, r in enumerate(replies):
        if args.json:
            print(r.model_dump_json(indent=2))
            continue
        head = f"worker reply {i + 1}/{len(replies)}: " + ("ok" if r.ok else f"refused: {r.reason}")
        print(head)
        if r.config is not None:
            print(describe_assignment(r.config))
    return 0 if all(r.ok for r in replies) else 1
