"""`kinestream calibrate --bed ID`: ask fusion to calibrate a bed now (static pose, eq. 1-13).

A Zenoh query on `keys.bed_calibrate(site, bed)` carrying a `CalibrateRequest`; the fusion
worker owning the bed uses the newest still window if it ended within a second, else captures
the next `--duration` seconds, and answers with the `Calibration` (accepted or refused with the
reason). Exit code 0 if calibrated, 1 if refused or nobody answered.
"""

from __future__ import annotations

import argparse
import math

from runtime.cli import add_common_arguments, setup_logging, zenoh_settings
from runtime.settings import load_settings
from runtime.transport import ask, open_session
from schemas import keys
from schemas.messages import CalibrateRequest, Calibration, from_bytes
from services.fusion.settings import FusionSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--bed", required=True, help="bed id")
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--duration", type=float, default=2.0, help="still window to capture, s (2)")
    p.add_argument("--timeout", type=float, default=10.0, help="give up after this, s (10)")
    p.add_argument("--json", action="store_true", help="print the Calibration message as JSON")


def describe_calibration(msg: Calibration) -> str:
    """The result as a clinician-readable block."""
    if not msg.ok:
        return f"bed {msg.bed}: calibration refused: {msg.reason}"
    span = (msg.window_end_ns - msg.window_start_ns) * 1e-9
    lines = [
        f"bed {msg.bed}: calibrated ({msg.trigger}, {span:.1f} s window, reference {msg.reference})"
    ]
    for s in msg.sensors:
        lines.append(
            f"  {s.segment:<20} {s.unit}/{s.sensor}: mount corrected by {s.correction_deg:.1f}°"
            f" (gyro max {math.degrees(s.gyr_norm_max):.1f} °/s,"
            f" accel std {s.acc_std_max:.3f} m/s²)"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    site = load_settings(FusionSettings, config=args.config, site=args.site).site
    req = CalibrateRequest(duration_s=args.duration, timeout_s=args.timeout)
    ok = False
    with open_session(zenoh_settings(args)) as session:
        key = keys.bed_calibrate(site, args.bed)
        replies = ask(session, key, payload=req.to_bytes(), timeout_s=args.timeout)
        for reply in replies:
            if reply.ok is None:
                print(f"bed {args.bed}: error: {reply.err.payload.to_string()}")
                continue
            msg = from_bytes(Calibration, reply.ok.payload.to_bytes())
            ok = ok or msg.ok
            print(
                msg.model_dump_json(indent=2) if args.json else describe_calibration(msg),
                flush=True,
            )
    if not replies:
        print(
            f"bed {args.bed}: no fusion worker answered within {args.timeout:g} s "
            f"(site {site}; is `kinestream fusion` running and the bed assigned?)"
        )
    return 0 if ok else 1
