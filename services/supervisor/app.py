"""`kinestream run --config clinic.toml --data DIR`: the product's main job."""

from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import logging
from pathlib import Path

from runtime.cli import add_common_arguments, setup_logging, stop_on_signals, zenoh_settings
from schemas.config import load_clinic_config
from schemas.errors import KinestreamError
from services.supervisor.pipeline import STOP_GRACE_S, Pipeline, Workers

log = logging.getLogger("kinestream.run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--data", default="data", help="recording directory (default: %(default)s)")
    p.add_argument(
        "--workers",
        default="1",
        help="processes per stage: a number, or auto (by the host's cores)",
    )
    for stage in ("ingest", "fusion", "kinematics", "recorder"):
        p.add_argument(
            f"--{stage}-workers", type=int, default=None, help=f"{stage} processes (over --workers)"
        )
    p.add_argument("--console-port", type=int, help="the clinic console's port")
    p.add_argument("--no-console", action="store_true", help="do not run the clinic console")
    p.add_argument(
        "--standby",
        action="store_true",
        help="keep a warm spare of each service (services/supervisor/standby.py): a killed one "
        "is replaced without a Python start",
    )
    p.add_argument(
        "--archive", action=argparse.BooleanOptionalAction, default=None,
        help="also send closed sessions to the cloud archive (kinestream archive; without the "
        "flag: the archive's own setting, KINESTREAM_ARCHIVE_ENABLED or [archive] enabled)",
    )  # fmt: skip


def workers_of(args: argparse.Namespace) -> Workers:
    """--workers (N or auto), then any --<stage>-workers."""
    if args.workers == "auto":
        base = Workers.auto()
    else:
        try:
            n = int(args.workers)
        except ValueError:
            raise KinestreamError(
                f"--workers must be a number or auto, not {args.workers!r}"
            ) from None
        if n < 1:
            raise KinestreamError("--workers must be at least 1")
        base = Workers(ingest=n, fusion=n, kinematics=n, recorder=n)
    picked = {}
    for stage in ("ingest", "fusion", "kinematics", "recorder"):
        v = getattr(args, f"{stage}_workers")
        if v is not None:
            if v < 1:
                raise KinestreamError(f"--{stage}-workers must be at least 1")
            picked[stage] = v
    return dataclasses.replace(base, **picked)


def archive_enabled(args: argparse.Namespace) -> bool:
    """--archive / --no-archive, else the archive's own setting (KINESTREAM_ARCHIVE_ENABLED,
    then the clinic file's [archive] enabled)."""
    if args.archive is not None:
        return bool(args.archive)
    from runtime.settings import load_settings
    from services.archive.settings import ArchiveSettings

    return load_settings(ArchiveSettings, config=getattr(args, "config", None)).enabled


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    if not args.config:
        raise SystemExit("kinestream run: --config clinic.toml is required")
    clinic = load_clinic_config(args.config)  # fail early, naming the field
    pipeline = Pipeline(
        config=Path(args.config),
        data=Path(args.data),
        zenoh=zenoh_settings(args),
        workers=workers_of(args),
        console=not args.no_console,
        console_port=args.console_port,
        archive=archive_enabled(args),
        log_level=args.log_level,
        standby=args.standby,
    )
    stop = stop_on_signals(grace_s=STOP_GRACE_S)
    pipeline.start()
    log.info(
        "site %s: %d bed(s); recording to %s; Ctrl-C stops",
        clinic.site,
        len(clinic.beds),
        args.data,
    )
    try:
        while not stop.wait(0.1):
            pipeline.poll()
    finally:
        pipeline.stop()
        faulthandler.cancel_dump_traceback_later()
        log.info("stopped; recordings are under %s", Path(args.data) / clinic.site)
    return 0
