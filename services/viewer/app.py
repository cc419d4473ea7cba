"""`kinestream view [--bed ID] [--web] [--save FILE.rrd] [--duration S]`: live rerun view.

Spawns the native viewer where a display exists; `--web` serves rerun's web viewer (gRPC on
`--bind`, loopback by default); `--save` records to an .rrd file headless. Time in the viewer is
the session clock of the data (`session_time`), never the wall clock.
"""

from __future__ import annotations

import argparse
import os
import sys

from schemas.cliargs import (
    add_common_arguments,
    flags,
    setup_logging,
    stop_on_signals,
    zenoh_settings,
)
from schemas.config import load_clinic_config
from schemas.settings import load_settings
from schemas.transport import zenoh_config
from services.viewer.settings import ViewerSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument("--site", help="site id (default: from the clinic file)")
    p.add_argument("--bed", help="show only this bed")
    p.add_argument("--web", action="store_true", default=None, help="serve the web viewer")
    p.add_argument("--web-port", type=int, help="web viewer HTTP port (default 9090)")
    p.add_argument("--grpc-port", type=int, help="rerun gRPC port (default 9876)")
    p.add_argument("--bind", help="address the gRPC server listens on with --web (127.0.0.1)")
    p.add_argument("--save", metavar="FILE.rrd", help="record to an .rrd file")
    p.add_argument(
        "--spawn",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="start the native viewer (default: where a display exists and not --web/--save)",
    )
    p.add_argument(
        "--duration", dest="duration_s", type=float, help="stop after S seconds of running"
    )


def has_display() -> bool:
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _sinks(settings: ViewerSettings) -> tuple[list, list[str]]:
    """rerun sinks for the settings and lines telling the user where to look."""
    import rerun as rr

    sinks, info = [], []
    if settings.save is not None:
        settings.save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(settings.save)))
        info.append(f"recording to {settings.save}")
    spawn = settings.spawn
    if spawn is None:
        spawn = has_display() and not settings.web and settings.save is None
    url = f"rerun+http://127.0.0.1:{settings.grpc_port}/proxy"
    if settings.web or (not spawn and not sinks):
        sinks.append(rr.GrpcServerSink(bind_ip=settings.bind, port=settings.grpc_port))
        if settings.web:
            rr.serve_web_viewer(
                web_port=settings.web_port, open_browser=has_display(), connect_to=url
            )
            info.append(f"web viewer at http://127.0.0.1:{settings.web_port}/?url={url}")
        else:
            info.append(f"no display: connect a viewer with `rerun {url}` (or use --web/--save)")
    if spawn:
        rr.spawn(port=settings.grpc_port, connect=False)
        sinks.append(rr.GrpcSink(url))
        info.append("native viewer started")
    return sinks, info


def run(args: argparse.Namespace) -> int:
    import rerun as rr

    from services.viewer import service
    from services.viewer.scene import Scene

    setup_logging(args)
    settings = load_settings(
        ViewerSettings,
        config=args.config,
        **flags(args, "site", "bed", "web", "web_port", "grpc_port", "bind", "save", "spawn"),
        duration_s=args.duration_s,
    )
    patients, beds = {}, []
    if settings.config is not None:
        clinic = load_clinic_config(settings.config)
        patients = {b.id: b.patient for b in clinic.beds}
        beds = [b.id for b in clinic.beds if settings.bed in (None, b.id)]
    rec = rr.RecordingStream("kinestream", send_properties=False)
    sinks, info = _sinks(settings)
    rec.set_sinks(*sinks)
    scene = Scene(rec, patients=patients, single=settings.bed is not None)
    for b in beds:
        scene.bed(b)
    stop = stop_on_signals(grace_s=15.0)  # rerun flushes for up to 10 s after
    for line in info:
        print(f"view: {line}", flush=True)
    try:
        stats = service.main(zenoh_config(zenoh_settings(args)), settings, scene=scene, stop=stop)
    finally:
        rec.flush(timeout_sec=10.0)
        rec.disconnect()  # writes the .rrd footer
    print(
        f"view: {stats['shown']} samples shown ({stats['samples']} received, "
        f"{stats['errors']} undecodable), beds: {', '.join(scene.beds) or 'none'}",
        flush=True,
    )
    return 0
