"""`kinestream replay FILE.mcap [--speed 1|N|max] [--from raw|orientation] [--site NAME]`.

Publishes the recorded batches back onto Zenoh, bytes unchanged, with their original timing
divided by the speed, so the running services recompute everything (another filter setting,
another calibration) and a recorder records the result. Publishers block rather than drop
(congestion control BLOCK), so `--speed max` loses nothing.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from recording.reader import open_recording
from runtime.cli import add_common_arguments, setup_logging, zenoh_settings
from runtime.transport import open_session as open_zenoh
from schemas.errors import KinestreamError
from services.recorder.replay_core import (
    SOURCES,
    parse_speed,
    progress_bar,
    retarget,
    schedule,
    selects,
    to_wire_all,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p, config=False)
    p.add_argument("file", help="a recorded session (.mcap)")
    p.add_argument("--speed", default="1", help="1 = real time, N = N times faster, max")
    p.add_argument(
        "--from",
        dest="source",
        choices=SOURCES,
        default="raw",
        help="raw: ingest streams (fusion recomputes); orientation: segments",
    )
    p.add_argument("--site", help="publish under this site instead of the recorded one")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--wait",
        dest="wait_s",
        type=float,
        default=3.0,
        help="seconds to wait for a subscriber before starting (default 3)",
    )


def run(args: argparse.Namespace, *, stop: threading.Event | None = None) -> int:
    import zenoh

    setup_logging(args)
    try:
        speed = parse_speed(args.speed)
    except ValueError as err:
        raise KinestreamError(str(err)) from None
    rs = open_recording(args.file)
    source = args.source
    recs = [r for r in rs.records(topic=lambda t: selects(t, source))]
    if not recs:
        raise KinestreamError(f"{args.file}: nothing to replay from {source}")
    try:
        targets = [retarget(r.topic, args.site) for r in recs]
    except ValueError as err:
        raise KinestreamError(f"--site {args.site!r}: {err}") from None
    try:
        wire = to_wire_all(
            targets, [r.data for r in recs], [r.publish_time or r.log_time for r in recs]
        )
    except KinestreamError as err:
        raise KinestreamError(f"{args.file}: {err}") from None
    offsets = schedule([m.time_ns for m in wire], speed=speed)
    span = float(offsets[-1]) if len(offsets) else 0.0
    show = not args.no_progress
    stop = stop or threading.Event()
    sent = sent_bytes = 0
    with open_zenoh(zenoh_settings(args)) as session:
        pubs = {
            key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for key in dict.fromkeys(m.key for m in wire)
        }
        # A new peer needs a moment to learn who subscribes; wait (a little) for someone.
        deadline = time.monotonic() + args.wait_s
        while time.monotonic() < deadline and not any(
            p.matching_status.matching for p in pubs.values()
        ):
            time.sleep(0.02)
        time.sleep(0.1)
        t_start = time.monotonic()
        last_draw = 0.0
        for m, off in zip(wire, offsets.tolist(), strict=True):
            if stop.is_set():
                break
            pub, data = pubs[m.key], m.payload
            wait = off - (time.monotonic() - t_start)
            if wait > 0:
                time.sleep(wait)
            pub.put(data)
            sent += 1
            sent_bytes += len(data)
            now = time.monotonic()
            if show and now - last_draw > 0.2:
                last_draw = now
                bar = progress_bar(sent, len(wire), elapsed_s=now - t_start, span_s=span)
                print("\r" + bar, end="", file=sys.stderr, flush=True)
        elapsed = time.monotonic() - t_start
        if show:
            bar = progress_bar(sent, len(wire), elapsed_s=elapsed, span_s=span)
            print("\r" + bar, file=sys.stderr, flush=True)
        time.sleep(0.2)  # let the last puts leave before the session closes
    print(
        f"replayed {sent} messages ({sent_bytes} bytes) from {source} in {elapsed:.2f} s",
        flush=True,
    )
    return 0
