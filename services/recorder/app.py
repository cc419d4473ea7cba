"""`kinestream recorder`: record every bed session of a site to MCAP."""

from __future__ import annotations

import argparse

from runtime.cli import add_common_arguments
from runtime.service import run_service
from services.recorder.settings import RecorderSettings

# Settings fields set by flags of the same name.
_FLAGS = (
    "site", "data_dir", "beds", "idle_timeout_s", "chunk_period_s", "compression",
    "viewer_channels", "imu_viewer_decimation",
)  # fmt: skip


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    g = p.add_argument_group("recorder (env KINESTREAM_RECORDER_*)")
    g.add_argument("--site", help="site id (default: from the clinic file)")
    g.add_argument("--data-dir", dest="data_dir", help="directory for <site>/<bed>/<id>.mcap")
    g.add_argument("--bed", dest="beds", action="append", help="record only this bed (repeatable)")
    g.add_argument("--idle-timeout", dest="idle_timeout_s", type=float, help="seconds")
    g.add_argument("--chunk-period", dest="chunk_period_s", type=float, help="seconds (<= 1)")
    g.add_argument("--compression", choices=["zstd", "lz4", "none"])
    g.add_argument(
        "--no-viewer-channels",
        dest="viewer_channels",
        action="store_const",
        const=False,
        help="do not write the Foxglove/rerun viewer channels",
    )
    g.add_argument("--imu-viewer-decimation", dest="imu_viewer_decimation", type=int)


def run(args: argparse.Namespace) -> int:
    from services.recorder.service import main

    # Closing files takes well under a second; the grace covers a large last chunk on a slow disk.
    return run_service(args, RecorderSettings, main, names=_FLAGS, grace_s=20.0)
