"""`kinestream fusion`: orientation, session clock, calibration and segment orientations."""

from __future__ import annotations

import argparse

from runtime.cli import (
    add_common_arguments,
    flags,
    setup_logging,
    stop_on_signals,
    zenoh_settings,
)
from runtime.settings import load_settings
from runtime.transport import zenoh_config
from services.fusion.service import main
from services.fusion.settings import FusionSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--instance", help="this process's id in health keys (default 0)")
    p.add_argument(
        "--filter",
        dest="filter_mode",
        choices=["9d", "6d"],
        help="VQF with (9d, default) or without (6d) the magnetometer",
    )
    p.add_argument("--workers", type=int, help="fusion processes sharing the site (default 1)")
    p.add_argument("--worker", type=int, help="this process's share, 0 .. workers-1")
    p.add_argument(
        "--auto-calibrate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="calibrate on the first still 2 s of a session (default: clinic file)",
    )
    p.add_argument(
        "--resync-gap",
        dest="resync_gap_s",
        type=float,
        help="re-synchronise the filter after a gap longer than this, s (0.5)",
    )


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    settings = load_settings(
        FusionSettings,
        config=args.config,
        mode=args.filter_mode,
        **flags(args, "site", "instance", "workers", "worker", "auto_calibrate", "resync_gap_s"),
    )
    conf = zenoh_config(zenoh_settings(args))
    stop = stop_on_signals(grace_s=5.0)
    return main(conf, settings, stop=stop)
