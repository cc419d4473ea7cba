"""`kinestream view [--bed ID] [--web] [--save FILE.rrd] [--duration S]`: live rerun view.

Spawns the native viewer where a display exists; `--web` serves rerun's web viewer and its gRPC
server on `--bind` (loopback by default: the view shows patients' movements); `--save` records to
an .rrd file headless. Time in the viewer is the session clock of the data (`session_time`),
never the wall clock. rerun's usage analytics are off in this process and every rerun it starts.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
from collections.abc import Mapping
from pathlib import Path

from runtime.cli import add_common_arguments
from runtime.service import run_service
from schemas.config import load_clinic_config
from services.viewer.settings import ViewerSettings


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common_arguments(p)
    p.add_argument(
        "--site", action="append",
        help="site id, repeatable: several sites in one view (default: from the clinic file)",
    )  # fmt: skip
    p.add_argument(
        "--all-sites", action="store_true", default=None,
        help="every site heard (the cloud's view across its clinics)",
    )  # fmt: skip
    p.add_argument("--bed", help="show only this bed")
    p.add_argument("--web", action="store_true", default=None, help="serve the web viewer")
    p.add_argument("--web-port", type=int, help="web viewer HTTP port")
    p.add_argument("--grpc-port", type=int, help="rerun gRPC port")
    p.add_argument(
        "--bind",
        help="address the web viewer and the gRPC server listen on (0.0.0.0: every network "
        "the host is on)",
    )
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


def rerun_environment(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """`env` (default: this process's) with rerun's usage analytics off. rerun-sdk 0.41 has no
    setting for them but this: its analytics are off wherever `CI` is set, unless
    `FORCE_RERUN_ANALYTICS` is (`rerun analytics disable` would rewrite the user's own rerun
    configuration instead)."""
    out = dict(os.environ if env is None else env)
    out.setdefault("CI", "1")  # any value, even empty, counts
    out.pop("FORCE_RERUN_ANALYTICS", None)
    return out


def analytics_off() -> None:
    """Turn rerun's analytics off in this process and in every rerun it starts (they inherit
    its environment); before rerun is first used."""
    os.environ.setdefault("CI", "1")
    os.environ.pop("FORCE_RERUN_ANALYTICS", None)


def rerun_command() -> list[str]:
    """The rerun binary shipped with rerun-sdk (not `python -m rerun_cli`, a wrapper that a
    signal would stop while the binary, and its open ports, lived on)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "rerun_cli"]


def _url_host(bind: str) -> str:
    """Where a browser on this host reaches a server bound to `bind`."""
    return "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind


def serve_web(settings: ViewerSettings) -> subprocess.Popen:
    """rerun's web viewer and gRPC server in a rerun process of their own, both bound to
    `settings.bind` (the SDK's in-process web server listens on every interface, with no way to
    choose). It opens a browser where a display exists."""
    args = [*rerun_command(), "--web-viewer" if has_display() else "--serve-web"]
    args += ["--bind", settings.bind, "--port", str(settings.grpc_port)]
    args += ["--web-viewer-port", str(settings.web_port)]
    return subprocess.Popen(
        args,
        env=rerun_environment(),
        stdout=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
        start_new_session=True,  # a Ctrl-C stops the view first, which then stops this
    )


def _sinks(settings: ViewerSettings) -> tuple[list, list[str], list[subprocess.Popen]]:
    """rerun sinks for the settings, lines telling the user where to look, and the rerun
    processes started for them (to stop at the end)."""
    import rerun as rr

    sinks, info, procs = [], [], []
    if settings.save is not None:
        settings.save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(settings.save)))
        info.append(f"recording to {settings.save}")
    spawn = settings.spawn
    if spawn is None:
        spawn = has_display() and not settings.web and settings.save is None
    host = _url_host(settings.bind)
    url = f"rerun+http://{host}:{settings.grpc_port}/proxy"
    if settings.web:
        procs.append(serve_web(settings))
        sinks.append(rr.GrpcSink(url))
        info.append(f"web viewer at http://{host}:{settings.web_port}/?url={url}")
    elif not spawn and not sinks:
        sinks.append(rr.GrpcServerSink(bind_ip=settings.bind, port=settings.grpc_port))
        info.append(f"no display: connect a viewer with `rerun {url}` (or use --web/--save)")
    if spawn:
        # The native viewer's own gRPC server, on `--bind` too (rr.spawn's listens everywhere).
        args = [*rerun_command(), "--bind", settings.bind]
        subprocess.Popen(
            [*args, "--port", str(settings.grpc_port)],
            env=rerun_environment(),
            stdout=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            start_new_session=True,  # the window stays open after `kinestream view` ends
        )
        sinks.append(rr.GrpcSink(url))
        info.append("native viewer started")
    return sinks, info, procs


def run(args: argparse.Namespace) -> int:
    analytics_off()
    flags = ("bed", "all_sites", "web", "web_port", "grpc_port", "bind", "save", "spawn")
    sites = args.site or []
    # The stop event is set up before any rerun process starts: a Ctrl-C from then on stops
    # them too (an interrupt while starting left a rerun server behind, holding the caller's
    # stdout). rerun flushes for up to 10 s after.
    return run_service(
        args, ViewerSettings, view, names=flags, grace_s=15.0, duration_s=args.duration_s,
        site=sites[0] if sites else None, sites=sites if len(sites) > 1 else None,
    )  # fmt: skip


def view(conf, settings: ViewerSettings, *, stop: threading.Event) -> int:
    """The rerun recording and its sinks around `service.main`, then the counts printed."""
    import rerun as rr

    from services.viewer import service
    from services.viewer.scene import Scene

    patients, beds = {}, []
    if settings.config is not None:
        clinic = load_clinic_config(settings.config)
        patients = {b.id: b.patient for b in clinic.beds}
        beds = [b.id for b in clinic.beds if settings.bed in (None, b.id)]
    rec = rr.RecordingStream("kinestream", send_properties=False)
    sinks, info, procs = _sinks(settings)
    stats = {"shown": 0, "samples": 0, "errors": 0}
    try:
        rec.set_sinks(*sinks)
        scene = Scene(rec, patients=patients, single=settings.bed is not None)
        for b in beds:
            scene.bed(b)
        for line in info:
            print(f"view: {line}", flush=True)
        stats = service.main(conf, settings, scene=scene, stop=stop)
    finally:
        try:
            rec.flush(timeout_sec=10.0)
        except RuntimeError as err:  # a viewer already gone: the .rrd sink still closes below
            print(f"view: {err}", file=sys.stderr)
        rec.disconnect()  # writes the .rrd footer
        for proc in procs:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    print(
        f"view: {stats['shown']} samples shown ({stats['samples']} received, "
        f"{stats['errors']} undecodable), beds: {', '.join(scene.beds) or 'none'}",
        flush=True,
    )
    return 0
