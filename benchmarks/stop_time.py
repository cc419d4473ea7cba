"""How long `kinestream run` takes to stop on SIGINT after a recorded session, all services.

    python benchmarks/stop_time.py [--runs 5] [--duration 8]

Each run: a simulated clinic file (one unit, right arm), `kinestream run` on a free loopback
anchor, `kinestream simulate` for --duration s in real time, then SIGINT to `run` and the time
until it has exited (every child stopped, every file closed). Baseline in the same run: the
same SIGINT to a lone `kinestream ingest` (one process, one Zenoh session). Printed per run:
both times, their ratio, whether any child needed its grace (a traceback in the log) or the
supervisor's SIGKILL; then the median and the worst. Loopback only.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from _local import cli, free_port, start


def _stop(proc: subprocess.Popen) -> float:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=120)
    return time.monotonic() - t0


def one_run(d: Path, duration: float) -> tuple[float, float, str]:
    udp = free_port(socket.SOCK_DGRAM)
    cfg = d / "clinic.toml"
    cli("simulate", "--dry-run", "--units", "1", "--arms", "right", "--port", str(udp),
         "--write-config", str(cfg), "--site", "bench-stop")  # fmt: skip
    # Baseline: one ingest process, alone on its own anchor.
    env = dict(os.environ, KINESTREAM_ZENOH_CONNECT=f"tcp/127.0.0.1:{free_port()}",
               KINESTREAM_ZENOH_LISTEN="tcp/127.0.0.1:0")  # fmt: skip
    ingest = start(["ingest", "--config", str(cfg), "--port", str(free_port(2))],
                   d / "ingest.log", env=env)  # fmt: skip
    time.sleep(2.0)
    t_ingest = _stop(ingest)
    anchor = f"tcp/127.0.0.1:{free_port()}"
    run = start(["run", "--config", str(cfg), "--data", str(d / "data"), "--connect", anchor],
                d / "run.log")  # fmt: skip
    cli("simulate", "--units", "1", "--arms", "right", "--port", str(udp), "--seed", "5",
         "--duration", str(duration))  # fmt: skip
    t_run = _stop(run)
    log = (d / "run.log").read_text()
    notes = []
    if "most recent call first" in log:
        notes.append("a child needed its grace")
    if "did not stop" in log:
        notes.append("a child was killed")
    if run.returncode != 0:
        notes.append(f"exit {run.returncode}")
    return t_run, t_ingest, ", ".join(notes)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", type=int, default=5, help="runs (default 5)")
    p.add_argument("--duration", type=float, default=8.0, help="simulated session, s (8)")
    args = p.parse_args()
    print(f"stop time of `kinestream run` after a {args.duration:g} s session; s")
    print(f"{'run':>4} {'run stop':>9} {'ingest stop':>12} {'ratio':>6}  notes")
    times = []
    for i in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="kinestream-stop-") as tmp:
            t_run, t_ingest, notes = one_run(Path(tmp), args.duration)
        times.append(t_run)
        ratio = t_run / t_ingest if t_ingest > 0 else float("nan")
        print(f"{i:>4} {t_run:>9.2f} {t_ingest:>12.2f} {ratio:>6.1f}  {notes}", flush=True)
    print(f"median {statistics.median(times):.2f} s, worst {max(times):.2f} s")


if __name__ == "__main__":
    main()
