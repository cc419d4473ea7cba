"""`kinestream fusion`: orientation, session clock, calibration and segment orientations."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--site", help="site id (default: the clinic file's, else 'clinic')")
    p.add_argument("--instance", help="this process's id in health keys")
    p.add_argument(
        "--filter",
        dest="filter_mode",
        choices=["9d", "6d"],
        help="VQF with (9d) or without (6d) the magnetometer",
    )
    p.add_argument("--workers", type=int, help="fusion processes sharing the site")
    p.add_argument("--worker", type=int, help="this process's share, 0 .. workers-1")
    p.add_argument(
        "--auto-calibrate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="calibrate on the first still window of a session (default: the clinic file's)",
    )
    p.add_argument(
        "--resync-gap",
        dest="resync_gap_s",
        type=float,
        help="re-synchronise the filter after a gap longer than this, s",
    )


def run(args: argparse.Namespace) -> int:
    from services.fusion.service import main
    from services.fusion.settings import FusionSettings

    names = ("site", "instance", "workers", "worker", "auto_calibrate", "resync_gap_s")
    return run_service(args, FusionSettings, main, names=names, mode=args.filter_mode)
