"""`kinestream demo`: `run` plus two simulated patients doing the paper's protocol, then the
recordings, CSV exports, reports and a validation against the simulated optical reference.

Loopback only: the anchor and the UDP port are free ports on 127.0.0.1, so a demo never
disturbs a real `kinestream run` on the same machine.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from runtime.cli import stop_on_signals
from runtime.transport import ZenohSettings, open_session
from schemas import batches, bundles, keys
from schemas.config import load_clinic_config
from schemas.errors import KinestreamError
from schemas.joints import split_joint_id
from schemas.messages import Analytics, SessionCommand, from_bytes
from services.supervisor.pipeline import STOP_GRACE_S, Pipeline

log = logging.getLogger("kinestream.demo")
SERVICES = ("ingest", "fusion", "kinematics")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo-out", help="where config, recordings, reports go")
    p.add_argument("--seed", type=int, default=7, help="simulator seed")
    p.add_argument("--duration", type=float, help="cut the protocol short, s (default: whole)")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument(
        "--cloud", action="store_true",
        help="also archive the sessions on loopback: the clinic's sender, kinestream cloud "
        "and its catalogue (SQLite, under OUT/cloud)",
    )  # fmt: skip


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kinestream(
    *args: str, check: bool = True, quiet: bool = False, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    out = subprocess.PIPE if quiet else None
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], check=check, stdout=out, text=True, env=env
    )


class Progress:
    """Latest angles and repetition counts per bed, from the live Zenoh streams."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.angles: dict[str, dict[str, float]] = {}
        self.reps: dict[str, dict[str, int]] = {}
        self.health: set[str] = set()

    def on_sample(self, sample) -> None:
        try:
            self._on_sample(str(sample.key_expr), sample.payload.to_bytes())
        except (KinestreamError, ValueError) as err:  # what the demo cannot show, it skips
            log.debug("demo progress: %s", err)

    def _on_sample(self, key: str, payload: bytes) -> None:
        parts = keys.parse(key)
        with self.lock:
            if parts["scope"] == "health":
                self.health.add(parts["service"])
            elif parts["scope"] == "data" and parts["stage"] == "joint":
                for s in bundles.decode_streams(payload):
                    if s.kind is not batches.JOINT:
                        continue
                    side, joint = split_joint_id(s.name)
                    last = np.degrees(s.samples["angles"][-1])
                    # Batch angles are in the joint's motion order.
                    for k, col in enumerate(joint.columns(side)):
                        self.angles.setdefault(s.owner, {})[col] = float(last[k])
            elif parts.get("leaf") == "analytics":
                msg = from_bytes(Analytics, payload)
                for m in msg.motions:
                    for ex, n in m.counts.items():
                        self.reps.setdefault(parts["bed"], {})[ex] = max(
                            n, self.reps.get(parts["bed"], {}).get(ex, 0)
                        )

    def line(self) -> str:
        with self.lock:
            out = []
            for bed in sorted(self.angles):
                a = self.angles[bed]
                vals = ", ".join(
                    f"{k.split('_', 1)[1][:-4]} {v:6.1f}°" for k, v in sorted(a.items())
                )
                reps = self.reps.get(bed, {})
                r = "/".join(
                    str(reps.get(e, 0)) for e in ("flexion_90", "flexion_max", "pronation")
                )
                out.append(f"{bed}: {vals}  reps {r}")
            return " | ".join(out) or "waiting for joint angles..."


def _start_cloud(out: Path, anchor: str, site: str, log_level: str) -> list[subprocess.Popen]:
    """`kinestream cloud` on loopback, archiving into OUT/cloud (docs/cloud.md). It meets the
    clinic's services at their anchor, as a peer: a deployment puts the clinic's router, the
    WAN and the cloud's router between them (docs/deployment.md)."""
    return [subprocess.Popen(
        [sys.executable, "-m", "services.cli", "cloud", "--archive", str(out / "cloud"),
         "--connect", anchor, "--poll-every", "1", "--site", site, "--log-level", log_level],
        stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
    )]  # fmt: skip


def _wait_archived(out: Path, pipeline: Pipeline, stop: threading.Event, *, beds: int) -> None:
    """Until every closed session file has the cloud's receipt (its .archived sidecar)."""
    print("      the cloud archives and catalogues the sessions...", flush=True)
    deadline = time.monotonic() + 120
    while not stop.is_set() and time.monotonic() < deadline:
        pipeline.poll()
        files = list((out / "data").rglob("*.mcap"))
        done = [f for f in files if f.with_name(f.name + ".archived").exists()]
        if len(files) >= beds and len(done) == len(files):
            print(f"      {len(done)} session(s) archived, confirmed to the clinic", flush=True)
            return
        time.sleep(0.2)
    print("      the cloud has not confirmed every session (see OUT/cloud)", flush=True)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING))
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    udp, anchor = _free_port(socket.SOCK_DGRAM), f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    cfg = out / "clinic.toml"
    sim = ["simulate", "--units", "2", "--arms", "alternate", "--seed", str(args.seed)]
    sim += ["--port", str(udp), "--site", "demo"]
    if args.duration:
        sim += ["--duration", str(args.duration)]
    print(f"[1/5] writing the clinic configuration for 2 simulated patients: {cfg}", flush=True)
    _kinestream(*sim, "--write-config", str(cfg), "--dry-run", quiet=True)
    clinic = load_clinic_config(cfg)

    print(f"[2/5] starting ingest, fusion, kinematics and recorder (Zenoh peers via {anchor})")
    # The clinic console on a free loopback port, with a one-time password for this demo.
    console_port, password = _free_port(socket.SOCK_STREAM), secrets.token_urlsafe(12)
    _kinestream(
        "console", "--data", str(out / "data"), "--add-user", "demo", "--role", "admin",
        quiet=True, env={**os.environ, "KINESTREAM_CONSOLE_PASSWORD": password},
    )  # fmt: skip
    if args.cloud:  # the sender looks for closed files every second (default 5 s)
        os.environ.setdefault("KINESTREAM_ARCHIVE_SCAN_EVERY_S", "1")
    pipeline = Pipeline(
        config=cfg,
        data=out / "data",
        zenoh=ZenohSettings(connect=[anchor]),
        console_port=console_port,
        archive=args.cloud,
        host_anchor=True,
        log_level=args.log_level,  # the services' INFO lines would drown the progress
    )
    stop = stop_on_signals(grace_s=STOP_GRACE_S)
    pipeline.start()
    cloud = _start_cloud(out, anchor, clinic.site, args.log_level) if args.cloud else []
    progress = Progress()
    watcher = open_session(ZenohSettings(connect=[anchor]))
    try:
        watcher.declare_subscriber(keys.site_all(clinic.site), progress.on_sample)
        deadline = time.monotonic() + 30
        while not set(SERVICES) <= progress.health and time.monotonic() < deadline:
            pipeline.poll()
            time.sleep(0.1)
        print(f"      services up: {', '.join(sorted(progress.health))}", flush=True)
        print(
            f"      clinic console: http://127.0.0.1:{console_port}/ (user demo, password "
            f"{password})",
            flush=True,
        )

        print("[3/5] two patients do the paper's Table 4 protocol (static pose, 5 + 5 flexions,")
        print("      5 pronation-supination cycles); live angles:", flush=True)
        sim_proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *sim, "--truth", str(out / "truth.npz"),
             "--motive", str(out / "optitrack.csv")],
            stdout=subprocess.DEVNULL,
        )  # fmt: skip
        last = 0.0
        while sim_proc.poll() is None and not stop.is_set():
            pipeline.poll()
            if time.monotonic() - last > 2.0:
                print("      " + progress.line(), flush=True)
                last = time.monotonic()
            time.sleep(0.1)
        if sim_proc.poll() is None:
            sim_proc.terminate()
        time.sleep(1.0)  # let the last samples through
        for bed in clinic.beds:
            watcher.put(
                keys.session_command(clinic.site, bed.id), SessionCommand(action="stop").to_bytes()
            )
        time.sleep(1.5)
        if cloud:
            _wait_archived(out, pipeline, stop, beds=len(clinic.beds))
    finally:
        watcher.close()
        for proc in cloud:
            proc.terminate()  # SIGTERM: each stops as on Ctrl-C
        for proc in cloud:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
        pipeline.stop()
        faulthandler.cancel_dump_traceback_later()  # the exports and reports take their time

    files = sorted((out / "data").rglob("*.mcap"))
    print(f"[4/5] {len(files)} recording(s); exporting CSV and writing reports", flush=True)
    for f in files:
        bed = f.parent.name
        _kinestream(
            "export", str(f), "--csv", str(out / "exports" / f"{bed}.csv"), check=False, quiet=True
        )
        _kinestream("report", str(f), "--out", str(out / "reports" / bed), check=False, quiet=True)
    print("[5/5] validation of bed-1 against the simulated optical reference (paper Table 5):")
    bed1 = [f for f in files if f.parent.name == clinic.beds[0].id]
    if bed1:
        unit = clinic.beds[0].sensors[0].unit
        _kinestream(
            "validate", str(bed1[-1]), "--reference", str(out / "optitrack.csv"),
            "--arm", f"{unit}:upper_arm", "--forearm", f"{unit}:forearm",
            "--side", clinic.beds[0].sensors[0].segment.split("_")[0],
            "--out", str(out / "validation"), check=False,
        )  # fmt: skip
    print("\nDone. Recordings:", out / "data")
    for f in files:
        print("   ", f)
    print("CSV exports:", out / "exports")
    print("Reports (PNG + HTML):", out / "reports")
    print("Validation plots:", out / "validation")
    print("Open a recording in Foxglove, or in rerun: rerun", files[0] if files else "<file.mcap>")
    if args.cloud:
        print("Cloud archive and catalogue:", out / "cloud", flush=True)
        _kinestream("sessions", "--archive", str(out / "cloud"), check=False)
    return 0 if files else 1
