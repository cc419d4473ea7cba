"""`kinestream run --config clinic.toml --data DIR`: the product's main job."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path

from schemas.cliargs import add_common_arguments, setup_logging, zenoh_settings
from schemas.config import load_clinic_config
from services.supervisor.pipeline import Pipeline

log = logging.getLogger("kinestream.run")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--data", default="data", help="recording directory (default ./data)")
    p.add_argument(
        "--fusion-workers", type=int, default=1, help="fusion processes sharing the beds"
    )
    p.add_argument("--kinematics-workers", type=int, default=1, help="kinematics processes")


def install_stop_handlers() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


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
    stop = install_stop_handlers()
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
        log.info("stopped; recordings are under %s", Path(args.data) / clinic.site)
    return 0
