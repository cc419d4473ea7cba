"""`kinestream run --config clinic.toml --data DIR`: the product's main job."""

from __future__ import annotations

import argparse
import faulthandler
import logging
from pathlib import Path

from schemas.cliargs import add_common_arguments, setup_logging, stop_on_signals, zenoh_settings
from schemas.config import load_clinic_config
from services.supervisor.pipeline import STOP_GRACE_S, Pipeline

log = logging.getLogger("kinestream.run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--data", default="data", help="recording directory (default ./data)")
    p.add_argument(
        "--fusion-workers", type=int, default=1, help="fusion processes sharing the beds"
    )
    p.add_argument("--kinematics-workers", type=int, default=1, help="kinematics processes")


def run(args: argparse.Namespace) -> int:
    setup_logging(args)
    if not args.config:
        raise SystemExit("kinestream run: --config clinic.toml is required")
    clinic = load_clinic_config(args.config)  # fail early, naming the field
    pipeline = Pipeline(
        config=Path(args.config),
        data=Path(args.data),
        zenoh=zenoh_settings(args),
        fusion_workers=args.fusion_workers,
        kinematics_workers=args.kinematics_workers,
        log_level=args.log_level,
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
