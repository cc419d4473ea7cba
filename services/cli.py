"""`kinestream <command>`: one entry point, one subcommand per service and tool.

Each command lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`;
only the chosen one is imported, so `kinestream ingest` never loads rerun or matplotlib.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from schemas.errors import KinestreamError

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "ingest": ("services.ingest.app", "receive IMC1 UDP datagrams and publish typed batches"),
    "fusion": ("services.fusion.app", "orientation (VQF), session clock, calibration, segments"),
    "kinematics": ("services.kinematics.app", "joint angles and exercise analytics per bed"),
    "recorder": ("services.recorder.app", "record every bed session to MCAP"),
    "simulate": ("services.simulator.app", "simulate Imocap-GIS units doing the paper's protocol"),
    "run": ("services.supervisor.app", "run the whole pipeline for a clinic"),
    "demo": ("services.supervisor.demo", "run + simulated patients, then reports"),
    "calibrate": ("services.fusion.calibrate", "ask fusion to calibrate a bed now"),
    "assign": ("services.fusion.assign", "show or change the sensor assignment at run time"),
    "export": ("services.recorder.export", "MCAP session to CSV / OpenSim"),
    "replay": ("services.recorder.replay", "publish a recorded session back onto Zenoh"),
    "reprocess": (
        "services.supervisor.reprocess",
        "recompute a recorded session offline (offline VQF, whole-session calibration)",
    ),
    "recover": ("services.recorder.recover", "make a truncated MCAP file whole again"),
    "report": ("services.report.app", "PNG + HTML report of a session"),
    "validate": ("services.validate.app", "compare a session with an OptiTrack Motive export"),
    "view": ("services.viewer.app", "live view in rerun"),
    "status": ("services.status.app", "is every service of a site running? (exit 0 / 1)"),
    "console": ("services.console.app", "the clinic console: a web page for the beds"),
    "router": ("services.router", "a Zenoh router or anchor peer in Python (no zenohd needed)"),
    "archive": ("services.archive.app", "send the clinic's closed sessions to the cloud archive"),
    "cloud": (
        "services.catalogue.cloud_app",
        "cloud side: archive and catalogue every site's sessions",
    ),
    "sessions": ("services.catalogue.sessions_app", "list the cloud catalogue's sessions"),
    "progress": ("services.catalogue.progress", "a patient's ROM across sessions, sites"),
}


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="kinestream",
        description="Wearable IMU signals to clinical joint angles (Zenoh microservices).",
    )
    sub = p.add_subparsers(dest="command", metavar="<command>")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        _top_parser().parse_args(argv or ["--help"])
        return 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"kinestream {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except KinestreamError as err:
        print(f"kinestream {name}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
