"""Soak: `kinestream run` for minutes under a steady clinic load; memory and counters over time.

    python benchmarks/soak.py [--minutes 5] [--units 8] [--rate 60] [--every 15]

A simulated clinic file (`--units` units, one bed each, two sensors per unit), `kinestream run`
on a free loopback anchor, and `kinestream simulate` sending for `--minutes` in real time (the
paper's protocol, then the static pose). Every `--every` s: each service's resident memory
(VmRSS from /proc) and its health counters from Zenoh. Printed: memory per service at the
first sample after one minute (the baseline: buffers filled, caches warm) and at the end, the
growth and its ratio to the baseline; then ingest's received/lost against what the simulator
sent, fusion's samples in/out and the recorder's messages and decode errors. Loopback only.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _local import ROOT, cli, free_port, start

sys.path.insert(0, str(ROOT))

from runtime.transport import ZenohSettings, open_session
from schemas import keys

SITE = "soak"


def _children(pid: int) -> dict[int, str]:
    """pid -> service name of `kinestream run`'s children."""
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    kids = {}
    for p in map(int, out.split()):
        try:
            argv = Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        i = argv.index(b"services.cli") if b"services.cli" in argv else -1
        kids[p] = argv[i + 1].decode() if 0 <= i < len(argv) - 1 else "?"
    return kids


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


class Health:
    """The latest health message of every service instance of the site."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.latest: dict[str, dict] = {}
        self.sub = session.declare_subscriber(keys.health_any(SITE), self._on)

    def _on(self, sample) -> None:
        parts = keys.parse(str(sample.key_expr))
        with self.lock:
            self.latest[parts["service"]] = json.loads(sample.payload.to_bytes())

    def get(self, service: str) -> dict:
        with self.lock:
            return dict(self.latest.get(service, {}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=5.0, help="load duration (default 5)")
    p.add_argument("--units", type=int, default=8, help="units, one bed each (default 8)")
    p.add_argument("--rate", type=int, default=60, choices=[30, 60, 120], help="Hz (60)")
    p.add_argument("--every", type=float, default=15.0, help="sampling period, s (15)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="kinestream-soak-") as tmp:
        d = Path(tmp)
        udp = free_port(socket.SOCK_DGRAM)
        cfg = d / "clinic.toml"
        cli("simulate", "--dry-run", "--units", str(a.units), "--port", str(udp),
             "--write-config", str(cfg), "--site", SITE)  # fmt: skip
        anchor = f"tcp/127.0.0.1:{free_port()}"
        run = start(["run", "--config", str(cfg), "--data", str(d / "data"), "--connect", anchor,
                     "--log-level", "WARNING"], d / "run.log")  # fmt: skip
        time.sleep(3.0)  # the anchor is up
        watch = open_session(ZenohSettings(connect=[anchor]))
        health = Health(watch)
        summary = d / "sim.json"
        sim = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "simulate", "--units", str(a.units),
             "--port", str(udp), "--rate", str(a.rate), "--duration", str(a.minutes * 60),
             "--summary-json", str(summary), "--status-every", "0"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        t0 = time.monotonic()
        samples: list[tuple[float, dict[str, float]]] = []
        print(f"soak: {a.units} units at {a.rate} Hz for {a.minutes:g} min; RSS MB per service")
        while sim.poll() is None:
            time.sleep(a.every)
            kids = _children(run.pid)
            rss = {name: _rss_mb(pid) for pid, name in kids.items()}
            rss["run"] = _rss_mb(run.pid)
            samples.append((time.monotonic() - t0, rss))
            line = "  ".join(f"{k} {v:6.1f}" for k, v in sorted(rss.items()))
            print(f"{samples[-1][0]:6.0f} s  {line}", flush=True)
        time.sleep(3.0)  # the last samples through, one more health round
        ingest, fusion = health.get("ingest"), health.get("fusion")
        kin, rec = health.get("kinematics"), health.get("recorder")
        watch.close()
        run.send_signal(signal.SIGINT)
        run.wait(timeout=120)
        sent = json.loads(summary.read_text()) if summary.exists() else {}
        files = sorted((d / "data").rglob("*.mcap"))
        size_mb = sum(f.stat().st_size for f in files) / 1e6
        log = (d / "run.log").read_text()
    base = next((s for s in samples if s[0] >= 60.0), samples[0])
    end = samples[-1]
    print(f"\nmemory, baseline at {base[0]:.0f} s and end at {end[0]:.0f} s:")
    print(f"{'service':<12} {'base MB':>8} {'end MB':>8} {'growth':>8} {'ratio':>6}")
    for name in sorted(end[1]):
        b, e = base[1].get(name, float("nan")), end[1][name]
        print(f"{name:<12} {b:8.1f} {e:8.1f} {e - b:8.1f} {e / b:6.3f}")
    if "Traceback" in log or "most recent call first" in log:
        print("the services' log has tracebacks:\n" + log[-4000:])
    lost = sum(s.get("lost", 0) for s in ingest.get("sensors", []))
    received = sum(s.get("received", 0) for s in ingest.get("sensors", []))
    print("\ncounters at the end:")
    print(f"  simulator sent {sent.get('records', '?')} records in {sent.get('datagrams', '?')} "
          f"datagrams")  # fmt: skip
    print(f"  ingest received {received} samples, lost {lost}, rejected {ingest.get('rejected')}")
    f = fusion.get
    print(f"  fusion samples in {f('samples_in')}, out {f('samples_out')}, "
          f"late dropped {f('late_dropped')}, resyncs {f('resyncs')}")  # fmt: skip
    print(f"  kinematics angles out {kin.get('angles_out')}, stale skipped "
          f"{kin.get('stale_skipped')}")  # fmt: skip
    print(f"  recorder received {rec.get('received')} messages (bundles and JSON), decode errors "
          f"{rec.get('decode_errors')}, write errors {rec.get('write_errors')}; "
          f"{len(files)} file(s), {size_mb:.1f} MB; run exit {run.returncode}")  # fmt: skip


if __name__ == "__main__":
    main()
