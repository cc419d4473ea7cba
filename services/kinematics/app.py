"""`kinestream kinematics`: joint angles, functional calibration and exercise analytics per bed."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service

# Settings fields set by flags of the same name.
_FLAGS = (
    "site", "instance", "beds", "workers", "worker", "stale_ms", "max_wait_ms", "functional",
    "analytics_period_s", "idle_summary_s",
)  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    g = p.add_argument_group("kinematics (env KINESTREAM_KINEMATICS_*)")
    g.add_argument("--site", help="site id (default: the clinic file's)")
    g.add_argument("--instance", help="this process's id (health key)")
    g.add_argument("--bed", dest="beds", action="append", help="only this bed (repeatable)")
    g.add_argument("--workers", type=int, help="beds are shared by this many processes")
    g.add_argument("--worker", type=int, help="this process's share, 0 .. workers-1")
    g.add_argument("--stale-ms", type=float, help="a segment older than this is stale")
    g.add_argument("--max-wait-ms", type=float, help="wait for the other segment")
    g.add_argument(
        "--functional",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="functional calibration of the elbow frame",
    )
    g.add_argument("--analytics-period-s", type=float, help="live analytics period")
    g.add_argument("--idle-summary-s", type=float, help="idle time that ends a session")


def run(args: argparse.Namespace) -> int:
    from services.kinematics.service import main
    from services.kinematics.settings import KinematicsSettings

    return run_service(args, KinematicsSettings, main, names=_FLAGS)
